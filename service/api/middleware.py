"""Pure-ASGI middlewares (cheaper than ``BaseHTTPMiddleware`` on the hot /localize path).

* :class:`BodyLimit` answers 413 for bodies over ``max_bytes``: at once when
  ``Content-Length`` says so, and while streaming for chunked bodies.
* :class:`RequestMetrics` times every HTTP request and records it by route
  *template* (``/models/{version}/report``, never the raw path, so labels stay
  few), method and status.
"""

from __future__ import annotations

import json
import time
from typing import Any

from fastapi import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.telemetry import Telemetry


def _too_large(max_bytes: int) -> bytes:
    msg = f"request body is larger than {max_bytes} bytes"
    body = {"detail": [{"loc": ["body"], "msg": msg, "type": "payload_too_large"}]}
    return json.dumps(body, separators=(",", ":")).encode()  # compact, like every other error body


class BodyLimit:
    """Refuse request bodies larger than ``max_bytes`` with 413."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length: int | None = None
        for name, value in scope["headers"]:
            if name == b"content-length":
                try:
                    length = int(value)
                except ValueError:
                    length = None
                if length is not None and length > self.max_bytes:
                    await self._refuse(send)
                    return
        await self._limited(scope, receive, send)

    async def _limited(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Hand the request to the app, counting streamed body bytes against the limit (413 once over)."""
        seen = 0

        async def limited_receive() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    raise HTTPException(status_code=413, detail=json.loads(_too_large(self.max_bytes))["detail"])
            return message

        await self.app(scope, limited_receive, send)

    async def _refuse(self, send: Send) -> None:
        """Answer 413 with the JSON body of :func:`_too_large`."""
        body = _too_large(self.max_bytes)
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())],
            }
        )
        await send({"type": "http.response.body", "body": body})


#: FastAPI's documentation routes: plain Starlette routes, which do not name themselves in ``scope["route"]``
DOC_PATHS = frozenset({"/docs", "/docs/oauth2-redirect", "/redoc", "/openapi.json"})


#: the scope key naming the route template of a request answered without routing (forwarded to another replica)
ROUTE_TEMPLATE = "bearloc.route_template"


class RequestMetrics:
    """Count and time every HTTP request by route template, method and status."""

    def __init__(self, app: ASGIApp, telemetry: Telemetry) -> None:
        self.app = app
        self.telemetry = telemetry

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = 500

        async def recording_send(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, recording_send)
        finally:
            route: Any = scope.get("route")
            template = (
                getattr(route, "path", None)
                or scope.get(ROUTE_TEMPLATE)  # a request forwarded to its site's owner (service.api.forwarding)
                or (scope["path"] if scope["path"] in DOC_PATHS else "unmatched")
            )
            self.telemetry.observe_request(template, scope["method"], status, time.perf_counter() - started)
