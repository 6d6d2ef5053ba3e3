"""Bearer tokens with roles, checked at the HTTP edge.

Tokens are stored only as SHA-256 digests (a leaked configuration does not leak a credential) and
compared in constant time. Roles are ordered: an operator can do everything a viewer can.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import dataclass

from server.settings import AuthSettings, Role, TokenSpec

ROLE_RANK: dict[str, int] = {"viewer": 1, "operator": 2}
#: Who a request is when authentication is switched off (development only; logged at start-up).
ANONYMOUS_OPERATOR = "anonymous"


class AuthError(Exception):
    """A refused credential: ``status`` is 401 (who are you?) or 403 (not allowed)."""

    def __init__(self, status: int, reason: str) -> None:
        super().__init__(reason)
        self.status = status
        self.reason = reason


@dataclass(frozen=True)
class Principal:
    """Who made a request: the token's configured name and role."""

    name: str
    role: Role

    def allows(self, needed: Role) -> bool:
        return ROLE_RANK[self.role] >= ROLE_RANK[needed]


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def new_token(name: str, role: Role) -> tuple[str, TokenSpec]:
    """A fresh random token and the spec configuration keeps of it."""
    token = "usp_" + secrets.token_urlsafe(32)
    return token, TokenSpec(name=name, role=role, sha256=hash_token(token))


class Authenticator:
    def __init__(self, settings: AuthSettings) -> None:
        self.enabled = settings.enabled
        self._by_digest = {spec.sha256: spec for spec in settings.tokens}

    def identify(self, authorization: str | None) -> Principal:
        """The principal behind an ``Authorization`` header, or an :class:`AuthError` saying why not."""
        if not self.enabled:
            return Principal(ANONYMOUS_OPERATOR, "operator")
        if not authorization:
            raise AuthError(401, "missing bearer token (send 'Authorization: Bearer <token>')")
        scheme, _, token = authorization.partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            raise AuthError(401, "the Authorization header must be 'Bearer <token>'")
        if not self._by_digest:
            raise AuthError(401, "no tokens are configured on this server (USPILOT_AUTH__TOKENS)")
        digest = hash_token(token.strip())
        match = None
        for known, spec in self._by_digest.items():  # every digest compared: timing says nothing
            if hmac.compare_digest(known, digest):
                match = spec
        if match is None:
            raise AuthError(401, "unknown bearer token")
        return Principal(match.name, match.role)

    def authorize(self, authorization: str | None, needed: Role) -> Principal:
        principal = self.identify(authorization)
        check_role(principal, needed, "this endpoint")
        return principal


#: The role each live control needs. Stopping, pausing and easing off are the safe direction and
#: open to any authenticated user (a patient's "that hurts" through a viewer front-end included);
#: resuming motion or pressing harder needs an operator.
CONTROL_ROLE: dict[str, Role] = {"estop": "viewer", "interrupt": "viewer", "decrease_force": "viewer",
                                 "continue": "operator", "increase_force": "operator"}


def check_role(principal: Principal, needed: Role, what: str) -> None:
    if not principal.allows(needed):
        raise AuthError(403, f"{what} needs the {needed} role; token {principal.name!r} is a {principal.role}")


def check_control_role(principal: Principal, action: str) -> None:
    check_role(principal, CONTROL_ROLE.get(action, "operator"), action)
