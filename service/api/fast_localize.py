"""A pure-ASGI shortcut for the hottest request: ``POST /localize`` (or ``/sites/{site}/localize``) with ONE query.

Measured under ``wrk`` (``python -m bench.service_rest``), FastAPI's routing
and handler layers cost more per request than the whole localize work (the
REST target, 0.70 of a bare FastAPI route, fails without this), so the
one-query case is routed here, below the body limit and the request metrics
and above the router.  It computes nothing of its own: the answer is the
engine's ``localize_json`` (the one :class:`~service.localize.Localizer` path),
exactly as the route would send it:

* only requests with a ``Content-Length`` take it (the
  :class:`~service.api.middleware.BodyLimit` layer outside this one has
  already refused one over the limit); a chunked body goes to the route,
  whose exception handling turns the streamed limit into a 413;
* :func:`answer_one` reads it as a ``LocalizeQuery`` and answers with the
  site's ``engine.localize_json`` — the same bytes and headers the route sends
  (``tests/api/test_localize_fast.py`` holds the two to it);
* anything else — a batch, a body only the route's lenient decoder accepts,
  invalid input, no model yet — goes to the app with the body replayed, so
  every error is the route's own and is counted once;
* ``scope["route"]`` names the route's template, so
  :class:`~service.api.middleware.RequestMetrics` counts it under that route.

The route stays the one documented in OpenAPI and answers batches and errors.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service import wire
from service.core.errors import BearlocError


@dataclass(frozen=True)
class _RouteTemplate:
    """What :class:`~service.api.middleware.RequestMetrics` reads from ``scope["route"]``."""

    path: str


_LOCALIZE = _RouteTemplate("/localize")
_SITE_LOCALIZE = _RouteTemplate("/sites/{site}/localize")


def answer_one(runtime: Any, path: str, raw: bytes) -> bytes:
    """The JSON answer to a body holding ONE strict-JSON ``LocalizeQuery`` posted to ``path``, as the route answers
    it.  Raises for everything else (a batch, a body only the route's lenient decoder accepts, invalid input, an
    unknown site, no model); the caller then hands the request to the app, whose route answers it."""
    if wire.may_be_batch(raw):
        raise ValueError("a batch: answered by the route")
    site = None if path == "/localize" else path.split("/")[2]
    (answer,) = runtime.sites.get(site).localize_json([wire.LocalizeQuery.model_validate_json(raw)])
    if isinstance(answer, BearlocError):
        raise answer
    return answer


class LocalizeFastPath:
    """Answer a one-query ``POST /localize`` without the routing stack; hand everything else to ``app``."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if not _one_shot_localize(scope):
            await self.app(scope, receive, send)
            return
        chunks: list[bytes] = []
        message = await receive()
        while True:
            if message["type"] != "http.request":  # the client went away: let the app see it
                await self.app(scope, _replay(None, message, receive), send)
                return
            chunks.append(message.get("body", b""))
            if not message.get("more_body", False):
                break
            message = await receive()
        raw = chunks[0] if len(chunks) == 1 else b"".join(chunks)
        path = scope["path"]
        try:
            payload = answer_one(scope["app"].state.runtime, path, raw)
        except Exception:  # the route answers it, errors worded and counted as ever
            await self.app(scope, _replay(raw, None, receive), send)
            return
        scope["route"] = _LOCALIZE if path == "/localize" else _SITE_LOCALIZE
        headers = [(b"content-length", str(len(payload)).encode()), (b"content-type", b"application/json")]
        await send({"type": "http.response.start", "status": 200, "headers": headers})
        await send({"type": "http.response.body", "body": payload})


def _one_shot_localize(scope: Scope) -> bool:
    """Whether ``scope`` is an HTTP ``POST /localize`` or ``POST /sites/{site}/localize`` whose body length is
    announced."""
    if scope["type"] != "http" or scope["method"] != "POST":
        return False
    path = scope["path"]
    if path != "/localize" and not (path.startswith("/sites/") and path.endswith("/localize") and path.count("/") == 3):
        return False
    return any(name == b"content-length" for name, _ in scope["headers"])


def _replay(body: bytes | None, pending: Message | None, receive: Receive) -> Receive:
    """A ``receive`` that gives the already read ``body`` as one request message, then ``pending``, then ``receive``."""
    queue: list[Message] = [{"type": "http.request", "body": body, "more_body": False}] if body is not None else []
    if pending is not None:
        queue.append(pending)

    async def replayed() -> Message:
        if queue:
            return queue.pop(0)
        return await receive()

    return replayed
