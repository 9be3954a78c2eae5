"""Security of the front doors: bearer key on mutations (constant-time), no secret in any log or answer,
request size limits before authentication.

The zenoh side (user/password, access control) is ``test_zenoh_acl.py``.
"""

from __future__ import annotations

import hmac
import json
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from service.settings import Settings
from tests.api.servers import ProcessServer, ThreadServer, free_port, settings_for, survey, wait_healthy

API_KEY = "k3y-0f-the-service-do-not-log"
ZENOH_PASSWORD = "zenoh-pa55-do-not-log"
OBS = survey(1)[0]


class LoggedProcessServer(ProcessServer):
    """The tests/api ProcessServer with its stdout+stderr going to a file (to be searched for secrets)."""

    def __init__(self, db: Path, log: Path, env: dict[str, str]) -> None:
        super().__init__(db, env=env)
        self.log = log

    def start(self) -> LoggedProcessServer:
        cmd = [sys.executable, "-m", "service", "--host", "127.0.0.1", "--port", str(self.port), "--db", str(self.db)]
        with self.log.open("wb") as out:
            self.proc = subprocess.Popen(cmd, env=self.env, stdout=out, stderr=subprocess.STDOUT)
        wait_healthy(self.base_url, proc=self.proc)
        return self


@pytest.fixture
def keyed(tmp_path: Path) -> Iterator[ThreadServer]:
    with ThreadServer(settings_for(tmp_path / "bearloc.db", api_key=API_KEY)) as srv:
        yield srv


def test_secrets_appear_in_no_log_line_and_no_answer(tmp_path: Path) -> None:
    users = tmp_path / "zenoh-users.txt"
    users.write_text(f"robot:{ZENOH_PASSWORD}\n")
    env = {
        "BEARLOC_API_KEY": API_KEY,
        "BEARLOC_LOG_LEVEL": "debug",
        "BEARLOC_ZENOH__ENABLED": "true",
        "BEARLOC_ZENOH__LISTEN": json.dumps([f"tcp/127.0.0.1:{free_port()}"]),
        "BEARLOC_ZENOH__USERNAME": "bearloc-service",
        "BEARLOC_ZENOH__PASSWORD": ZENOH_PASSWORD,
        "BEARLOC_ZENOH__AUTH_DICTIONARY_FILE": str(users),
        "RUST_LOG": "debug",  # zenoh's own logging too, in case anything turns it on
    }
    srv = LoggedProcessServer(tmp_path / "bearloc.db", tmp_path / "service.log", env).start()
    bodies: list[str] = []
    try:
        with httpx.Client(base_url=srv.base_url, timeout=30) as c:
            for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": f"Bearer {API_KEY}x"}):
                r = c.post("/observations", json=OBS, headers=headers)
                assert r.status_code == 401
                bodies.append(r.text + json.dumps(dict(r.headers)))
            good = {"Authorization": f"Bearer {API_KEY}"}
            assert c.post("/observations", json={"observations": survey(12)}, headers=good).status_code == 202
            assert c.post("/models/train", json={}, headers=good).status_code == 200
            for path in ("/metrics", "/openapi.json", "/readyz", "/models", "/robots", "/world"):
                bodies.append(c.get(path).text)
            bodies.append(c.post("/observations", content=b"{broken", headers=good).text)
    finally:
        srv.stop()
    log = srv.log.read_text(errors="replace")
    assert '"password": "***"' in log, log[-2000:]  # the node did log its zenoh config, redacted
    for secret in (API_KEY, ZENOH_PASSWORD):
        assert secret not in log, f"secret found in the service log:\n{log[-2000:]}"
        for body in bodies:
            assert secret not in body


def test_settings_never_show_secrets_in_repr_or_dump() -> None:
    s = Settings(api_key=API_KEY, zenoh={"username": "u", "password": ZENOH_PASSWORD})  # type: ignore[arg-type]
    for text in (repr(s), str(s), s.model_dump_json(), json.dumps(s.model_dump(mode="json"))):
        assert API_KEY not in text and ZENOH_PASSWORD not in text


def test_key_is_compared_in_constant_time(keyed: ThreadServer, monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[bytes, bytes]] = []
    real = hmac.compare_digest

    def spy(a: bytes, b: bytes) -> bool:
        calls.append((a, b))
        return real(a, b)

    monkeypatch.setattr(hmac, "compare_digest", spy)
    with httpx.Client(base_url=keyed.base_url, timeout=30) as c:
        assert (
            c.post("/models/train", json={}, headers={"Authorization": "Bearer nearly-" + API_KEY}).status_code == 401
        )
        assert c.post("/observations", json=OBS, headers={"Authorization": f"Bearer {API_KEY}"}).status_code == 202
    assert calls == [(b"nearly-" + API_KEY.encode(), API_KEY.encode()), (API_KEY.encode(), API_KEY.encode())]


@pytest.mark.parametrize(
    ("method", "path"),
    [("POST", "/observations"), ("POST", "/models/train"), ("POST", "/models/rollback"), ("DELETE", "/models/1")],
)
def test_every_mutating_route_refuses_without_the_key(keyed: ThreadServer, method: str, path: str) -> None:
    with httpx.Client(base_url=keyed.base_url, timeout=30) as c:
        r = c.request(method, path, json={} if method == "POST" else None)
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        assert c.get("/models").json()["models"] == []  # nothing changed
        assert c.get("/observations").json()["observations"] == []


def test_an_oversized_body_is_refused_before_authentication_and_before_it_is_read(keyed: ThreadServer) -> None:
    limit = keyed.runtime.settings.api.max_body_bytes
    huge = b"[" + b"0," * limit + b"0]"
    with httpx.Client(base_url=keyed.base_url, timeout=30) as c:
        r = c.post("/observations", content=huge, headers={"content-type": "application/json"})
        assert r.status_code == 413 and r.json()["detail"][0]["type"] == "payload_too_large"
        assert c.get("/observations").json()["observations"] == []
    # announced too large: answered 413 from the header alone, while the body was never sent
    with socket.create_connection(("127.0.0.1", keyed.port), timeout=30) as sock:
        sock.sendall(
            b"POST /models/train HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            + f"Content-Length: {limit + 1}\r\n\r\n".encode()
        )
        assert sock.recv(4096).startswith(b"HTTP/1.1 413")
