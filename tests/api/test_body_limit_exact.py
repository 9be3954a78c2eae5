"""The body limit holds at exactly ``api.max_body_bytes`` (issue 19).

With limit ``L``: a body of ``L`` bytes is served, ``L + 1`` is refused with 413,
whether the size is announced in ``Content-Length`` or only counted while
streaming (chunked).  A ``Content-Length`` over the limit is answered from the
header alone, before any body byte is read: a check from the header at twice
the limit (caught before only by the slow reliability suite) fails here.
"""

from __future__ import annotations

import asyncio
import json
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from service.api.middleware import BodyLimit
from tests.api.servers import ThreadServer, settings_for, survey

LIMIT = 2048
OBS = survey(1)[0]


def _body(size: int) -> bytes:
    """A valid observation batch padded with JSON whitespace to exactly ``size`` bytes."""
    raw = json.dumps({"observations": [OBS]}).encode()
    assert len(raw) < size
    return raw + b" " * (size - len(raw))


@pytest.fixture(scope="module")
def limited(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ThreadServer]:
    db: Path = tmp_path_factory.mktemp("limit") / "db.sqlite"
    with ThreadServer(settings_for(db, api={"max_body_bytes": LIMIT})) as srv:
        assert srv.runtime.settings.api.max_body_bytes == LIMIT
        yield srv


def _post(srv: ThreadServer, body: bytes, *, chunked: bool = False) -> httpx.Response:
    content: Any = iter([body[: len(body) // 2], body[len(body) // 2 :]]) if chunked else body
    with httpx.Client(base_url=srv.base_url, timeout=30) as c:
        return c.post("/observations", content=content, headers={"content-type": "application/json"})


@pytest.mark.parametrize("chunked", [False, True], ids=["content-length", "chunked"])
def test_a_body_of_exactly_the_limit_is_served_and_one_byte_more_is_refused(
    limited: ThreadServer, chunked: bool
) -> None:
    ok = _post(limited, _body(LIMIT), chunked=chunked)
    assert ok.status_code == 202, ok.text
    over = _post(limited, _body(LIMIT + 1), chunked=chunked)
    assert over.status_code == 413, over.text
    assert over.json()["detail"][0]["type"] == "payload_too_large"


def _announce(srv: ThreadServer, length: int, wait_s: float) -> bytes:
    """Send only the head of a POST announcing ``length`` body bytes; what comes back in ``wait_s`` (b"" if nothing)."""
    with socket.create_connection(("127.0.0.1", srv.port), timeout=30) as sock:
        sock.sendall(
            b"POST /observations HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            + f"Content-Length: {length}\r\n\r\n".encode()
        )
        sock.settimeout(wait_s)
        try:
            return sock.recv(4096)
        except TimeoutError:
            return b""


def test_one_byte_over_in_content_length_is_refused_before_the_body_is_sent(limited: ThreadServer) -> None:
    assert _announce(limited, LIMIT + 1, wait_s=10.0).startswith(b"HTTP/1.1 413")
    assert _announce(limited, LIMIT, wait_s=0.5) == b""  # at the limit the server waits for the body


# -- the middleware alone: which requests reach the app -------------------------------------------------------


def _through(content_length: int | None, chunks: list[bytes]) -> tuple[bool, list[dict[str, Any]]]:
    """Run one request through ``BodyLimit(LIMIT)``: (did the app start reading, messages sent back)."""
    reached = False
    sent: list[dict[str, Any]] = []
    pending = [{"type": "http.request", "body": c, "more_body": i < len(chunks) - 1} for i, c in enumerate(chunks)]

    async def app(scope: Any, receive: Any, send: Any) -> None:
        nonlocal reached
        reached = True
        while (await receive()).get("more_body"):
            pass
        await send({"type": "http.response.start", "status": 204, "headers": []})
        await send({"type": "http.response.body", "body": b""})

    async def receive() -> dict[str, Any]:
        return pending.pop(0)

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    headers = [] if content_length is None else [(b"content-length", str(content_length).encode())]
    scope = {"type": "http", "method": "POST", "path": "/", "headers": headers}
    try:
        asyncio.run(BodyLimit(app, LIMIT)(scope, receive, send))
    except Exception as exc:  # the streaming check raises HTTPException(413) for the app's error handler
        assert getattr(exc, "status_code", None) == 413, exc
        sent.append({"type": "http.response.start", "status": 413})
    return reached, sent


def test_the_middleware_refuses_from_the_header_exactly_over_the_limit() -> None:
    reached, sent = _through(LIMIT + 1, [b"x" * (LIMIT + 1)])
    assert not reached  # refused from Content-Length, the app never ran
    assert sent[0]["status"] == 413
    assert json.loads(sent[1]["body"])["detail"][0]["type"] == "payload_too_large"
    reached, sent = _through(LIMIT, [b"x" * LIMIT])
    assert reached and sent[0]["status"] == 204


def test_the_middleware_counts_streamed_bytes_exactly() -> None:
    assert _through(None, [b"x" * (LIMIT // 2), b"x" * (LIMIT - LIMIT // 2)])[1][0]["status"] == 204
    assert _through(None, [b"x" * (LIMIT // 2), b"x" * (LIMIT - LIMIT // 2 + 1)])[1][0]["status"] == 413
    # a Content-Length that lies low does not get more bytes past the count
    assert _through(10, [b"x" * (LIMIT + 1)])[1][0]["status"] == 413
