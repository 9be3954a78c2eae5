"""Pure-ASGI middlewares (cheaper than ``BaseHTTPMiddleware`` on the hot /localize path).

* :class:`BodyLimit` answers 413 for bodies over ``max_bytes``: at once when
  ``Content-Length`` says so, and while streaming for chunked bodies.  It also
  answers the hot ``POST /localize`` of one query itself (see
  :meth:`BodyLimit._localize_fast`), handing anything else to the app.
* :class:`RequestMetrics` times every HTTP request and records it by route
  *template* (``/models/{version}/report``, never the raw path, so labels stay
  few), method and status.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import Any

from fastapi import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api.routes.localize import answer_one
from service.telemetry import Telemetry


def _too_large(max_bytes: int) -> bytes:
    msg = f"request body is larger than {max_bytes} bytes"
    return json.dumps({"detail": [{"loc": ["body"], "msg": msg, "type": "payload_too_large"}]}).encode()


@dataclass(frozen=True)
class _RouteTemplate:
    """What :class:`RequestMetrics` reads from ``scope["route"]`` for a request answered without the router."""

    path: str


_LOCALIZE = _RouteTemplate("/localize")
_JSON_HEADERS = b"application/json"


class BodyLimit:
    """Refuse request bodies larger than ``max_bytes`` with 413; answer one-query ``POST /localize`` directly."""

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
        if length is not None and scope["path"] == "/localize" and scope["method"] == "POST":
            await self._localize_fast(scope, receive, send)
            return
        await self._limited(scope, receive, send)

    async def _localize_fast(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Answer a one-query ``POST /localize`` without FastAPI's routing and handler layers.

        The body (its ``Content-Length`` already within the limit) is read, then
        :func:`~service.api.routes.localize.answer_one` does what the route does
        for one query: validate it with ``LocalizeQuery.model_validate_json`` and
        serialise ``engine.localize_json``, the same bytes and headers as the
        route's ``Response``.  On any failure (a batch, invalid input, no model...)
        the request, body replayed, goes to the app, so every error is the route's
        own.  ``scope["route"]`` names the ``/localize`` template for the metrics.
        """
        chunks: list[bytes] = []
        message = await receive()
        while True:
            if message["type"] != "http.request":  # the client went away: let the app see it
                await self._limited(scope, _replay([], message, receive), send)
                return
            chunks.append(message.get("body", b""))
            if not message.get("more_body", False):
                break
            message = await receive()
        raw = chunks[0] if len(chunks) == 1 else b"".join(chunks)
        try:
            payload = answer_one(scope["app"].state.runtime.engine, raw)
        except Exception:  # the route answers it, errors worded as ever
            await self._limited(scope, _replay([raw], None, receive), send)
            return
        scope["route"] = _LOCALIZE
        await send(
            {
                "type": "http.response.start",
                "status": 200,
                "headers": [(b"content-length", str(len(payload)).encode()), (b"content-type", _JSON_HEADERS)],
            }
        )
        await send({"type": "http.response.body", "body": payload})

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


def _replay(bodies: list[bytes], pending: Message | None, receive: Receive) -> Receive:
    """A ``receive`` giving the already read ``bodies`` as one request message, then ``pending``, then ``receive``.

    ``bodies`` empty: only ``pending`` (a non-request message already received) is replayed.
    """
    queue: list[Message] = [{"type": "http.request", "body": b"".join(bodies), "more_body": False}] if bodies else []
    if pending is not None:
        queue.append(pending)

    async def replayed() -> Message:
        if queue:
            return queue.pop(0)
        return await receive()

    return replayed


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
            template = getattr(route, "path", None) or "unmatched"
            self.telemetry.observe_request(template, scope["method"], status, time.perf_counter() - started)
