"""Dependencies: the shared services live on ``app.state``, built once by the lifespan."""

from __future__ import annotations

from fastapi import HTTPException, Request, status

from server.services import RequestTextError, Services, check_request_text


def get_services(request: Request) -> Services:
    return request.app.state.services


def valid_text(text: str) -> str:
    """Strip and bound the request text, mapping refusals onto 422 (empty) and 413 (too long)."""
    try:
        return check_request_text(text)
    except RequestTextError as exc:
        code = status.HTTP_413_CONTENT_TOO_LARGE if exc.too_long else status.HTTP_422_UNPROCESSABLE_CONTENT
        raise HTTPException(status_code=code, detail=str(exc)) from exc
