"""``/`` (the page), ``/console/*`` (its assets) and ``/console/config.json`` (what the page needs to
know before login). No token is needed for these: they hold no patient or robot data, and the page
itself asks for the token."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

STATIC_DIR = Path(__file__).parent / "static"
#: Assets are small and versioned with the server; a reload picks up a new release.
_NO_CACHE = {"Cache-Control": "no-cache"}

router = APIRouter(tags=["console"], include_in_schema=False)


@router.get("/")
async def index() -> FileResponse:
    return FileResponse(STATIC_DIR / "index.html", media_type="text/html", headers=_NO_CACHE)


@router.get("/console/config.json")
async def config(request: Request) -> dict[str, Any]:
    settings = request.app.state.settings
    return {"default_robot_id": settings.execution.default_robot_id, "auth_enabled": settings.auth.enabled,
            "version": request.app.version}


def mount_console(app: FastAPI) -> None:
    """Add the page and its assets to ``app`` (after the API routers, so they never shadow an endpoint)."""
    app.include_router(router)
    app.mount("/console", StaticFiles(directory=STATIC_DIR), name="console")
