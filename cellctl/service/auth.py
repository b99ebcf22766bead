"""Bearer-token authentication with ordered roles ``plc < operator < engineer``.

``plc`` triggers cycles, resets and reads; ``operator`` may also cancel (and acknowledge alarms);
``engineer`` may also calibrate and configure. Tokens are compared with
:func:`hmac.compare_digest` against every configured entry (no early exit, so the time taken
does not tell which entry came close); token values never reach a log line or a response.
"""

from __future__ import annotations

import hmac
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from cellctl.service.settings import TokenEntry


class Role(IntEnum):
    """Roles in ascending order of rights."""

    plc = 1
    operator = 2
    engineer = 3


@dataclass(frozen=True)
class Principal:
    """Who made a request: the token entry's name and role (``anonymous`` for open reads)."""

    name: str
    role: Role | None


ANONYMOUS = Principal("anonymous", None)


class TokenTable:
    """The configured tokens, looked up in constant time per entry."""

    def __init__(self, entries: Sequence[TokenEntry]):
        self._entries = [
            (e.token.get_secret_value().encode("utf-8"), Principal(e.name, Role[e.role]))
            for e in entries
        ]

    def identify(self, token: str) -> Principal | None:
        """The principal holding ``token``, or None."""
        given = token.encode("utf-8")
        found: Principal | None = None
        for secret, principal in self._entries:
            if hmac.compare_digest(given, secret) and found is None:
                found = principal
        return found


_bearer = HTTPBearer(auto_error=False, description="Bearer token (roles plc, operator, engineer)")
Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]


def _unauthorized(detail: str) -> HTTPException:
    return HTTPException(
        status.HTTP_401_UNAUTHORIZED, detail=detail, headers={"WWW-Authenticate": "Bearer"}
    )


def require_role(minimum: Role, *, read: bool = False) -> Callable[..., Awaitable[Principal]]:
    """A dependency admitting tokens of role ``minimum`` or above (401 without a valid token,
    403 with a weaker role). ``read``: admit anyone when the settings open reads."""

    async def dependency(request: Request, credentials: Credentials) -> Principal:
        if read and request.app.state.settings.open_reads:
            return ANONYMOUS
        if credentials is None or credentials.scheme.lower() != "bearer":
            raise _unauthorized("a bearer token is required")
        table: TokenTable = request.app.state.tokens
        principal = table.identify(credentials.credentials)
        if principal is None or principal.role is None:
            raise _unauthorized("invalid token")
        if principal.role < minimum:
            raise HTTPException(
                status.HTTP_403_FORBIDDEN,
                detail=f"role {principal.role.name} may not do this; needs {minimum.name} or above",
            )
        return principal

    return dependency


Reader = Annotated[Principal, Depends(require_role(Role.plc, read=True))]
Plc = Annotated[Principal, Depends(require_role(Role.plc))]
Operator = Annotated[Principal, Depends(require_role(Role.operator))]
Engineer = Annotated[Principal, Depends(require_role(Role.engineer))]
