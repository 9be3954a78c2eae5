"""One trained service for the client tests (module scope: training once keeps the tests quick)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from client.http import HttpClient
from tests.e2e.harness import ServiceThread, survey_observations


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceThread]:
    """A service with a model trained on 20 labelled observations per cell, with a geodesic graph."""
    db: Path = tmp_path_factory.mktemp("client") / "bearloc.db"
    with ServiceThread(db, graph={"enabled": True, "min_observations": 100, "max_observations": 400}) as svc:
        with HttpClient(svc.url) as http:
            http.observe(survey_observations(20))
            http.train()
        yield svc


@pytest.fixture()
def fresh(tmp_path: Path) -> Iterator[ServiceThread]:
    """A service with no model at all."""
    with ServiceThread(tmp_path / "bearloc.db") as svc:
        yield svc
