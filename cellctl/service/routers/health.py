"""``GET /api/v1/health``: liveness (always open, no database or hardware call)."""

from __future__ import annotations

from fastapi import APIRouter

router = APIRouter(tags=["status"])


@router.get("/health")
async def health() -> dict[str, str]:
    """``{"status": "ok"}`` while the process serves requests."""
    return {"status": "ok"}
