"""``GET /api/v1/events``: server-sent events (status changes, step progress, results)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import StreamingResponse

from cellctl.service.auth import Reader
from cellctl.service.routers.deps import Controller, Hub

router = APIRouter(tags=["status"])


@router.get("/events", response_class=StreamingResponse)
async def events(_: Reader, controller: Controller, hub: Hub) -> StreamingResponse:
    """An SSE stream: first a ``status`` and a ``links`` event, then ``status``, ``step``,
    ``cycle``, ``result``, ``heartbeat`` (once a second), ``links`` (on change), ``alarm`` and
    the calibration router's events (JSON data), a comment line as keep-alive."""
    return StreamingResponse(
        hub.stream(controller.status, lambda: [("links", controller.links())]),
        media_type="text/event-stream",
        headers={"X-Accel-Buffering": "no"},
    )
