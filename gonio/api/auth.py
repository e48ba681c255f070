"""Bearer-token auth for the mutating endpoints.

One shared token per service: a lab's rig is driven by a few people and
scripts, not by accounts.  Read-only GETs stay open so a dashboard or
``curl`` can watch a run without the secret; anything that changes state
(POST, PUT, PATCH, DELETE) needs ``Authorization: Bearer TOKEN``.

Where the token comes from (:func:`resolve_token`): the ``token`` argument,
else ``$GONIO_TOKEN``, else the file next to the store (``DB.token``, mode
0600), which is created with a fresh :func:`secrets.token_urlsafe` the first
time -- so a restarted service keeps the token its users already have.

The check is an ASGI middleware rather than a route dependency so that it
runs before FastAPI reads the body: an unauthenticated client learns
nothing from body validation errors.  Missing or malformed credentials:
401 with ``WWW-Authenticate: Bearer``; a wrong token: 403.  The comparison
is :func:`secrets.compare_digest` (no timing leak of the token's prefix).
On a GET it only notes whether the right token came (:func:`is_authorized`):
a GET answers everyone, but the store's path and the simulators' pids only
to a token holder.
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path

from fastapi import Request
from fastapi.security import HTTPBearer

#: Environment variable holding the token.
TOKEN_ENV = "GONIO_TOKEN"
#: Methods that need the token.
MUTATING = frozenset({"POST", "PUT", "PATCH", "DELETE"})

#: Declared on the mutating routes so OpenAPI shows the scheme (the middleware enforces it).
bearer_scheme = HTTPBearer(auto_error=False, scheme_name="bearer",
                           description="the service's token: $GONIO_TOKEN or the file DB.token next to the store")


def token_path(db_path) -> Path:
    """The token file of a store: ``gonio.sqlite`` -> ``gonio.sqlite.token``."""
    db_path = Path(db_path)
    return db_path.with_name(db_path.name + ".token")


def resolve_token(db_path, token=None) -> tuple[str, str, bool]:
    """``(token, where it came from, generated now)`` for the store at ``db_path``.

    A token file that is empty is replaced by a new token; one that others
    can read is narrowed to 0600 (it is a password).
    """
    if token:
        return str(token), "argument", False
    value = os.environ.get(TOKEN_ENV, "").strip()
    if value:
        return value, f"${TOKEN_ENV}", False
    path = token_path(db_path)
    try:
        existing = path.read_text(encoding="utf-8").strip()
    except FileNotFoundError:
        existing = ""
    if existing:
        if path.stat().st_mode & 0o077:
            os.chmod(path, 0o600)
        return existing, str(path), False
    new = secrets.token_urlsafe(32)
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(new + "\n")
    return new, str(path), True


#: Key of the request state where the middleware notes whether the request carried the token.
AUTHORIZED = "gonio_authorized"


def is_authorized(request: Request) -> bool:
    """Whether ``request`` carried this service's token (noted by :class:`BearerTokenMiddleware`)."""
    return bool(request.scope.get("state", {}).get(AUTHORIZED, False))


class BearerTokenMiddleware:
    """Refuse mutating requests without the right ``Authorization: Bearer`` header (module docstring)."""

    def __init__(self, app, token: str):
        if not token:
            raise ValueError("the service needs a non-empty token")
        self.app = app
        self._token = token.encode("utf-8")

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        header = None
        for name, value in scope.get("headers", ()):
            if name == b"authorization":
                header = value
                break
        problem = self._problem(header)
        if scope["method"] not in MUTATING or problem is None:
            scope.setdefault("state", {})[AUTHORIZED] = problem is None
            await self.app(scope, receive, send)
            return
        status, detail, challenge = problem
        body = json.dumps({"detail": detail}).encode("utf-8")
        headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
        if challenge:
            headers.append((b"www-authenticate", challenge))
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": body})

    def _problem(self, header):
        if header is None:
            return 401, ("this endpoint changes the service: send 'Authorization: Bearer TOKEN' (the token is "
                         f"${TOKEN_ENV} or the file next to the store, DB.token)"), b"Bearer"
        scheme, _, credentials = header.partition(b" ")
        credentials = credentials.strip()
        if scheme.lower() != b"bearer" or not credentials:
            return 401, "the Authorization header must be 'Bearer TOKEN'", b'Bearer error="invalid_request"'
        if not secrets.compare_digest(credentials, self._token):
            return 403, "the bearer token is not this service's token", None
        return None


__all__ = ["AUTHORIZED", "BearerTokenMiddleware", "MUTATING", "TOKEN_ENV", "bearer_scheme", "is_authorized",
           "resolve_token", "token_path"]
