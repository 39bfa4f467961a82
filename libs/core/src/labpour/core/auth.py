"""Bearer-token auth for mutating endpoints.

Tokens come from the service's settings (``LABPOUR_<SERVICE>_AUTH_TOKENS``). With none configured
the service runs open (a warning is logged at start-up) so local development needs no secrets.
The policy is one function, :func:`request_authorized`: the routers' dependency applies it, and so
does anything that answers a request before the routers (``labpour.core.conditional``).
"""

from __future__ import annotations

import hmac
from collections.abc import Sequence

from fastapi import Request
from fastapi.security.utils import get_authorization_scheme_param

from labpour.core.problems import ProblemError

MUTATING_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})


def token_is_valid(presented: str, accepted: Sequence[str]) -> bool:
    return any(hmac.compare_digest(presented.encode(), token.encode()) for token in accepted)


def bearer_token(authorization: str | None) -> str | None:
    """The token of an ``Authorization: Bearer <token>`` header (the scheme in any case), else None."""
    scheme, credentials = get_authorization_scheme_param(authorization)
    if not (authorization and scheme and credentials) or scheme.lower() != "bearer":
        return None
    return credentials


def request_authorized(method: str, authorization: str | None, accepted: Sequence[str]) -> bool:
    """The kit's policy: reads pass; writes need one of the ``accepted`` tokens (when any are configured)."""
    if method not in MUTATING_METHODS or not accepted:
        return True
    token = bearer_token(authorization)
    return token is not None and token_is_valid(token, accepted)


async def require_token_for_mutations(request: Request) -> None:
    """Router-level dependency: :func:`request_authorized`, else 401."""
    accepted: list[str] = request.app.state.settings.auth_tokens
    if not request_authorized(request.method, request.headers.get("Authorization"), accepted):
        raise ProblemError(
            401,
            "A valid bearer token is required for this request",
            field="header.Authorization",
            headers={"WWW-Authenticate": 'Bearer realm="labpour"'},
        )
