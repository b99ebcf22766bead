"""OpenAPI of routes that answer finished JSON bytes (the result reads of
:mod:`cellctl.service.read_pool`, rendered in a worker process)."""

from __future__ import annotations

from typing import Any

#: OpenAPI for a route answering with a JSON object it renders itself.
JSON_OBJECT_200: dict[int | str, dict[str, Any]] = {
    200: {"content": {"application/json": {"schema": {"type": "object"}}}}
}
