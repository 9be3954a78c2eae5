"""Bearer-key protection of the mutating routes (reads stay open).

When ``settings.api_key`` is set, a mutating request must carry
``Authorization: Bearer <key>``; anything else is 401.  The comparison is
constant-time (``hmac.compare_digest``) and the key is never logged or echoed.
"""

from __future__ import annotations

import hmac

from fastapi import HTTPException, Request, status


def require_api_key(request: Request) -> None:
    """FastAPI dependency: refuse the request with 401 unless it presents the configured key."""
    secret = request.app.state.runtime.settings.api_key
    if secret is None:
        return
    header = request.headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    expected = secret.get_secret_value().encode()
    if scheme.lower() != "bearer" or not hmac.compare_digest(token.strip().encode(), expected):
        raise HTTPException(
            status_code=status.HTTP_401_UNAUTHORIZED,
            detail=[{"loc": ["header", "authorization"], "msg": "missing or wrong bearer key", "type": "unauthorized"}],
            headers={"WWW-Authenticate": "Bearer"},
        )
