"""Dependencies: the shared services live on ``app.state``, built once by the lifespan; the guards
(bearer tokens with roles) run before any handler body."""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Annotated

from fastapi import Depends, HTTPException, Query, Request, Security, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from server.observability.audit import AuditLog
from server.observability.metrics import Metrics
from server.security.auth import AuthError, Principal
from server.services import RequestTextError, Services, check_request_text
from server.settings import Role

#: Declares the scheme in the OpenAPI document; the check itself is :func:`require`.
bearer_scheme = HTTPBearer(auto_error=False, description="A token from `uspilot auth token`; roles: viewer, operator")


def get_services(request: Request) -> Services:
    return request.app.state.services


def get_audit(request: Request) -> AuditLog:
    return request.app.state.audit


def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics


async def authorize(request: Request, role: Role, authorization: str | None = None) -> Principal:
    """The caller's principal if it holds ``role``; else 401/403 with the reason (and an audit entry)."""
    header = authorization if authorization is not None else request.headers.get("authorization")
    try:
        principal = request.app.state.auth.authorize(header, role)
    except AuthError as exc:
        request.app.state.metrics.auth_refusals.labels(status=str(exc.status)).inc()
        await request.app.state.audit.record("refused", None, path=request.url.path, status=exc.status,
                                             reason=exc.reason)
        raise HTTPException(exc.status, detail=exc.reason, headers={"WWW-Authenticate": "Bearer"}) from exc
    request.state.principal = principal
    return principal


def require(role: Role) -> Callable[..., Awaitable[Principal]]:
    async def dependency(request: Request,
                         _credentials: HTTPAuthorizationCredentials | None = Security(bearer_scheme)) -> Principal:
        return await authorize(request, role)

    return dependency


async def viewer_or_query_token(
    request: Request,
    _credentials: HTTPAuthorizationCredentials | None = Security(bearer_scheme),
    access_token: Annotated[str | None, Query(max_length=256, description="For browsers' EventSource, which "
                                              "cannot send headers: the bearer token as a query parameter")] = None,
) -> Principal:
    header = request.headers.get("authorization")
    if not header and access_token:
        header = f"Bearer {access_token}"
    return await authorize(request, "viewer", header)


#: Who an e-stop without a valid token is (``auth.anonymous_estop``).
ANONYMOUS_STOPPER = "anonymous-estop"


async def stopper(request: Request,
                  _credentials: HTTPAuthorizationCredentials | None = Security(bearer_scheme)) -> Principal | None:
    """The caller of an e-stop: a valid token of any role, else None where ``auth.anonymous_estop`` lets
    a stop through without one (the route then checks that the robot is known); else 401 as usual."""
    try:
        return request.app.state.auth.identify(request.headers.get("authorization"))
    except AuthError:
        if not request.app.state.settings.auth.anonymous_estop:
            return await authorize(request, "viewer")
        return None


ServicesDep = Annotated[Services, Depends(get_services)]
AuditDep = Annotated[AuditLog, Depends(get_audit)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
ViewerDep = Annotated[Principal, Depends(require("viewer"))]
OperatorDep = Annotated[Principal, Depends(require("operator"))]
StreamViewerDep = Annotated[Principal, Depends(viewer_or_query_token)]
StopperDep = Annotated[Principal | None, Depends(stopper)]


def valid_text(text: str) -> str:
    """Strip and bound the request text, mapping refusals onto 422 (empty) and 413 (too long)."""
    try:
        return check_request_text(text)
    except RequestTextError as exc:
        code = status.HTTP_413_CONTENT_TOO_LARGE if exc.too_long else status.HTTP_422_UNPROCESSABLE_CONTENT
        raise HTTPException(status_code=code, detail=str(exc)) from exc
