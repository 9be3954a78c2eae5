"""Fixtures of the REST tests: a real uvicorn server on a free loopback port, with or without a trained model."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.api.servers import ThreadServer, settings_for, survey, walk


@pytest.fixture
def server(tmp_path: Path) -> Iterator[ThreadServer]:
    """A fresh service (empty store, no model) on a free port."""
    with ThreadServer(settings_for(tmp_path / "bearloc.db")) as srv:
        yield srv


@pytest.fixture
def client(server: ThreadServer) -> Iterator[httpx.Client]:
    """An httpx client bound to :func:`server`."""
    with httpx.Client(base_url=server.base_url, timeout=30.0) as c:
        yield c


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ThreadServer]:
    """One service per test module with survey data and a random walk stored and a model (cells + graph) trained."""
    db = tmp_path_factory.mktemp("trained") / "bearloc.db"
    with ThreadServer(settings_for(db)) as srv, httpx.Client(base_url=srv.base_url, timeout=60.0) as c:
        assert c.post("/observations", json={"observations": survey(30)}).status_code == 202
        assert c.post("/observations", json={"observations": walk(300)}).status_code == 202
        r = c.post("/models/train", json={})
        assert r.status_code == 200, r.text
        yield srv


@pytest.fixture
def tclient(trained: ThreadServer) -> Iterator[httpx.Client]:
    """An httpx client bound to the module's trained server."""
    with httpx.Client(base_url=trained.base_url, timeout=30.0) as c:
        yield c
