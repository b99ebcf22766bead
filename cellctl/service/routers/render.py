"""JSON answers rendered in a worker thread.

A page of results (20 cycles with their features is ~60 KB) costs milliseconds to turn into
JSON; done in the event loop (FastAPI's ``jsonable_encoder`` and ``JSONResponse``) it delays
every ``/api/v1/status`` poll queued behind it, and the PLC's status p99 is held under 5 ms.
So routers that return large bodies fetch AND serialise in one worker thread and hand the loop
finished bytes.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from typing import Any

from fastapi import Response

#: OpenAPI for a route answering with a JSON object rendered by :func:`json_in_thread`.
JSON_OBJECT_200: dict[int | str, dict[str, Any]] = {
    200: {"content": {"application/json": {"schema": {"type": "object"}}}}
}


def _render(produce: Callable[[], Any]) -> bytes:
    # The same encoding as Starlette's JSONResponse: strict JSON (no NaN), compact, UTF-8.
    return json.dumps(produce(), ensure_ascii=False, allow_nan=False, separators=(",", ":")).encode(
        "utf-8"
    )


async def json_in_thread(produce: Callable[[], Any], status_code: int = 200) -> Response:
    """Call ``produce`` (blocking: database reads, record conversion) in a worker thread and
    answer its JSON-serialisable result."""
    body = await asyncio.to_thread(_render, produce)
    return Response(body, status_code=status_code, media_type="application/json")
