"""Bearer-key protection: on, mutating routes need the key (401 otherwise); off, nothing is needed; reads stay open."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.api.servers import ThreadServer, settings_for, survey

KEY = "s3cret-key-for-tests"
OBS = survey(1)[0]


@pytest.fixture
def keyed(tmp_path: Path) -> Iterator[ThreadServer]:
    with ThreadServer(settings_for(tmp_path / "db.sqlite", api_key=KEY)) as srv:
        yield srv


def _mutations(c: httpx.Client, headers: dict[str, str]) -> list[httpx.Response]:
    return [
        c.post("/observations", json=OBS, headers=headers),
        c.post("/models/train", json={}, headers=headers),
        c.post("/models/1/activate", headers=headers),
        c.post("/models/rollback", headers=headers),
        c.delete("/models/1", headers=headers),
    ]


def test_key_required_for_mutations(keyed: ThreadServer, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    with httpx.Client(base_url=keyed.base_url) as c:
        for headers in (
            {},
            {"Authorization": "Bearer wrong"},
            {"Authorization": KEY},
            {"Authorization": f"Basic {KEY}"},
        ):
            for r in _mutations(c, headers):
                assert r.status_code == 401, (r.request.url, headers, r.text)
                assert r.headers["www-authenticate"] == "Bearer"
                assert KEY not in r.text
        assert c.get("/observations").json()["observations"] == []
        ok = c.post("/observations", json=OBS, headers={"Authorization": f"Bearer {KEY}"})
        assert ok.status_code == 202
        # reads stay open
        for path in ("/observations", "/models", "/world", "/robots", "/healthz", "/readyz", "/metrics"):
            assert c.get(path).status_code == 200, path
        assert c.post("/localize", json={"bearings": OBS["bearings"]}).status_code == 409  # open, just no model
    assert KEY not in caplog.text


def test_no_key_configured_means_open(client: httpx.Client) -> None:
    assert client.post("/observations", json=OBS).status_code == 202
    assert client.post("/observations", json=OBS, headers={"Authorization": "Bearer anything"}).status_code == 202
