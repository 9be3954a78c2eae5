"""Replica mode: REST requests for a site this replica does not own go to its owner over zenoh.

:class:`Forwarding` (an ASGI middleware, installed only in replica mode) finds
the site of a request: ``/sites/{site}/...`` (and ``DELETE /sites/{site}``), or
the default site for its routes without the prefix (``/localize``,
``/models``...).  ``GET /sites``, ``GET /sites/{site}``, ``/healthz``,
``/readyz``, ``/metrics``, the dashboard page and its event streams are answered
locally (a stream of a site owned elsewhere relays the owner's state documents,
``GET /sites/{site}/dashboard/state`` sent through :func:`owner_get`).

When another replica owns the site, the request (method, path, query string,
headers in a JSON attachment; the raw body as payload) is a zenoh ``get`` on
``P/sites/{site}/rest``; the owner replays it through its own app
(:func:`replayer`: in process, ``httpx.ASGITransport`` on its event loop) and
the answer (status, headers, body) is returned unchanged.  A site with no live
owner after about a second is 503 naming it (``loc: ["path", "site"]``; and the
database's reason when this replica cannot reach it: the owners fenced
themselves off).  The caller's ``Authorization`` / ``X-API-Key`` headers travel
with the request, so the owner checks the key itself.
"""

from __future__ import annotations

import asyncio
import json
import logging
import re
from collections.abc import Callable
from typing import TYPE_CHECKING

import httpx
import zenoh
from anyio import to_thread
from starlette.routing import compile_path
from starlette.types import ASGIApp, Receive, Scope, Send

from service import wire
from service.api.errors import ErrorResponse, detail
from service.api.middleware import ROUTE_TEMPLATE
from service.zenoh_replies import send

if TYPE_CHECKING:
    from service.bootstrap import Runtime
    from service.cluster import Cluster

log = logging.getLogger("bearloc.cluster")

#: how long a request waits for a site with no live owner to get one before its 503, seconds
OWNER_WAIT_S = 1.0
#: the header that marks a request a replica forwarded (an owner that lost the site answers 503, never forwards on)
FORWARDED = "x-bearloc-forwarded"
#: headers not carried either way (the transport's own)
_HOP = frozenset(
    {"host", "content-length", "connection", "keep-alive", "transfer-encoding", "upgrade", "date", "server"}
)


class Forwarding:
    """Send the requests of sites owned elsewhere to their owners (see the module docstring)."""

    def __init__(
        self,
        app: ASGIApp,
        runtime: Runtime,
        default_roots: frozenset[str],
        templates: Callable[[], list[str]] = list,
    ) -> None:
        self.app = app
        self.runtime = runtime
        self.default_roots = default_roots  # first path segments of the default site's routes
        self._templates = templates  # the app's route templates (its OpenAPI paths), read on first use
        self._compiled: list[tuple[re.Pattern[str], str]] | None = None

    def template_of(self, path: str) -> str | None:
        """The route template a path matches (``/sites/{site}/localize``), to count a forwarded request under it as
        when it is answered here; ``None`` when none does."""
        if self._compiled is None:
            self._compiled = [(compile_path(t)[0], t) for t in self._templates()]
        for pattern, template in self._compiled:
            if pattern.match(path):
                return template
        return None

    def site_of(self, path: str, method: str) -> str | None:
        """The site a request acts on, or ``None`` for a request answered here whatever the owners."""
        parts = path.split("/")
        if len(parts) >= 3 and parts[1] == "sites":
            if len(parts) == 3:
                return parts[2] if method == "DELETE" else None
            return None if parts[-1] == "events" else parts[2]
        if len(parts) >= 2 and parts[1] in self.default_roots:
            return self.runtime.settings.default_site
        return None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        sites, cluster = self.runtime.sites, self.runtime.cluster
        site = self.site_of(scope["path"], scope["method"]) if scope["type"] == "http" else None
        if site is None or cluster is None or sites.owns(site) or sites.document(site) is None:
            await self.app(scope, receive, send)  # here, or an unknown site's 404
            return
        scope[ROUTE_TEMPLATE] = self.template_of(scope["path"])  # counted under it, as when answered here
        headers = [(k.decode("latin-1"), v.decode("latin-1")) for k, v in scope["headers"]]
        forwarded = any(k.lower() == FORWARDED for k, _ in headers)
        owner = None if forwarded else await to_thread.run_sync(cluster.wait_owner, site, OWNER_WAIT_S)
        answer = None
        if owner is not None:
            body = await _body(receive)
            request = forwarded_request(
                cluster,
                scope["method"],
                scope.get("raw_path", scope["path"].encode()).decode("latin-1"),
                scope["query_string"].decode("latin-1"),
                [(k, v) for k, v in headers if k.lower() not in _HOP],
            )
            answer = await to_thread.run_sync(cluster.forward, site, request, body)
        if answer is None:
            await _no_owner(site, cluster, scope, receive, send)
            return
        status, out_headers, content = answer
        raw = [(k.encode("latin-1"), v.encode("latin-1")) for k, v in out_headers if k.lower() not in _HOP]
        raw.append((b"content-length", str(len(content)).encode()))
        await send({"type": "http.response.start", "status": status, "headers": raw})
        await send({"type": "http.response.body", "body": content})


def forwarded_request(cluster: Cluster, method: str, path: str, query: str, headers: list[tuple[str, str]]) -> bytes:
    """The JSON header of a forwarded request (what :func:`replayer` reads), marked as forwarded by this replica."""
    marked = [[k, v] for k, v in headers] + [[FORWARDED, cluster.replica_id]]
    return json.dumps({"method": method, "path": path, "query": query, "headers": marked}).encode()


def owner_get(cluster: Cluster, site: str, path: str) -> tuple[int, bytes] | None:
    """``GET path`` answered by ``site``'s owner: ``(status, body)``, or ``None`` when the site has no live owner
    within :data:`OWNER_WAIT_S` or it did not answer.  Blocking (run it in a worker thread)."""
    if cluster.wait_owner(site, OWNER_WAIT_S) is None:
        return None
    answer = cluster.forward(site, forwarded_request(cluster, "GET", path, "", []), b"")
    return None if answer is None else (answer[0], answer[2])


async def _body(receive: Receive) -> bytes:
    chunks = []
    while True:
        message = await receive()
        chunks.append(message.get("body", b""))
        if not message.get("more_body", False):
            return b"".join(chunks)


async def _no_owner(site: str, cluster: Cluster, scope: Scope, receive: Receive, send: Send) -> None:
    """503 naming the site (and the replica its lease last named)."""
    last = cluster.lease_owner(site)
    msg = f"site {site!r} has no live owner right now" + (f" (its lease names replica {last!r})" if last else "")
    if cluster.database_error is not None:  # the owners fenced themselves off: say why
        msg += f"; replica {cluster.replica_id!r} cannot reach the database: {cluster.database_error}"
    response = ErrorResponse(detail(["path", "site"], msg, "no_owner"), status_code=503, headers={"Retry-After": "1"})
    await response(scope, receive, send)


def replayer(app: ASGIApp, loop: asyncio.AbstractEventLoop) -> Callable[[zenoh.Query, zenoh.KeyExpr], None]:
    """The owner's side: ``rest(query, reply_key)`` answers a forwarded request through ``app`` on ``loop`` (from
    any thread; it returns at once) with the app's status and headers (JSON attachment) and body (payload)."""
    client = httpx.AsyncClient(
        transport=httpx.ASGITransport(app=app, raise_app_exceptions=False), base_url="http://owner"
    )

    async def replay(query: zenoh.Query, reply_key: zenoh.KeyExpr) -> None:
        try:
            att = query.attachment
            request = json.loads(att.to_bytes()) if att is not None else None
            if not isinstance(request, dict):
                send(query, wire.ErrorReply(error="not a forwarded REST request", status=400), query.key_expr)
                return
            url = request["path"] + (f"?{request['query']}" if request["query"] else "")
            body = query.payload.to_bytes() if query.payload is not None else b""
            headers = [(str(k), str(v)) for k, v in request["headers"]]
            answer = await client.request(request["method"], url, content=body, headers=headers)
            meta = {"status": answer.status_code, "headers": [[k, v] for k, v in answer.headers.multi_items()]}
            query.reply(reply_key, answer.content, attachment=json.dumps(meta).encode())
        except Exception:
            log.exception("cluster: replaying a forwarded request failed")
            send(query, wire.ErrorReply(error="internal error", status=500), query.key_expr)
            return
        try:
            query.drop()
        except Exception as e:
            log.debug("cluster: finalising a forwarded request: %s", e)

    def rest(query: zenoh.Query, reply_key: zenoh.KeyExpr) -> None:
        asyncio.run_coroutine_threadsafe(replay(query, reply_key), loop)

    return rest
