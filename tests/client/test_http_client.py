"""HttpClient against a real service (uvicorn on loopback, SQLite in tmp_path)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from client.errors import InvalidInputError, NotReadyError, TransportError, UnauthorizedError
from client.http import HttpClient
from service import wire
from service.core.world import paper_world
from tests.e2e.harness import ServiceThread, free_port, survey_observations


def centre_bearings(cell: int) -> list[float | None]:
    world = paper_world()
    return [float(v) for v in world.bearings(world.cell_centres()[cell - 1])]


def test_world_models_and_localize_a_cell_centre(trained: ServiceThread) -> None:
    with HttpClient(trained.url) as http:
        world = http.world()
        assert (world.rows, world.cols, len(world.landmarks)) == (5, 3, 4)
        models = http.models()
        assert models.active == 1 and models.models[0].active
        assert set(models.models[0].accuracy) <= set(wire.ALL_MEASURES)
        for cell in (1, 8, 15):
            est = http.localize(centre_bearings(cell), metric="naive_bayes")
            assert isinstance(est, wire.Estimate)
            assert est.cell == cell and est.metric == "naive_bayes" and est.model_version == 1
            assert sum(est.probabilities) == pytest.approx(1.0)


def test_degrees_unseen_landmarks_and_batches(trained: ServiceThread) -> None:
    b = centre_bearings(11)
    deg = [float(np.rad2deg(v)) for v in b if v is not None]
    with HttpClient(trained.url) as http:
        assert http.localize(deg, unit="deg").cell == 11
        assert http.localize([b[0], None, b[2], b[3]]).cell == 11
        batch = http.localize_batch([wire.LocalizeQuery(bearings=centre_bearings(c)) for c in (2, 14)])
        assert [e.cell for e in batch] == [2, 14]


def test_refusals_carry_the_servers_reason_and_field(trained: ServiceThread, fresh: ServiceThread) -> None:
    with HttpClient(trained.url) as http:
        with pytest.raises(InvalidInputError) as wrong_length:
            http.localize([0.1, 0.2])
        assert wrong_length.value.status == 422
        assert wrong_length.value.field == "bearings"
        assert "4" in wrong_length.value.reason
    with HttpClient(fresh.url) as http, pytest.raises(NotReadyError) as not_ready:
        http.localize(centre_bearings(1))
    assert not_ready.value.status == 409 and "model" in not_ready.value.reason


def test_distance_over_the_graph(trained: ServiceThread) -> None:
    with HttpClient(trained.url) as http:
        near = http.distance(centre_bearings(1), centre_bearings(2))
        far = http.distance(centre_bearings(1), centre_bearings(15))
    assert isinstance(near, wire.DistanceAnswer)
    assert 0 < near.distance < far.distance
    assert len(far.path) >= 2


def test_observe_and_api_key(tmp_path: Path) -> None:
    with ServiceThread(tmp_path / "k.db", api_key="s3cret") as svc:
        obs = survey_observations(1, robot_id="keyed")
        with HttpClient(svc.url) as anonymous, pytest.raises(UnauthorizedError):
            anonymous.observe(obs)
        with HttpClient(svc.url, api_key="s3cret") as http:
            assert http.observe(obs).accepted == len(obs)
            assert http.observe(obs[0]).accepted == 1
            robots = {r.robot_id: r for r in http.robots().robots}
            assert robots["keyed"].n_observations == len(obs) + 1


def test_unreachable_service_is_a_transport_error() -> None:
    with HttpClient(f"http://127.0.0.1:{free_port()}", timeout=2) as http, pytest.raises(TransportError):
        http.models()


@pytest.mark.parametrize(
    ("call", "field"),
    [
        (lambda c: c.localize([float("inf"), 0.1, 0.2, 0.3]), "bearings.0"),
        (lambda c: c.localize([None, None, None, None]), "bearings"),
        (lambda c: c.localize([0.1, 0.2, 0.3, 0.4], robot_id="no spaces"), "robot_id"),
        (lambda c: c.localize_batch([]), "queries"),
        (lambda c: c.distance([400.0, 0, 0, 0], [0.0, 0, 0, 0], unit="deg"), "a"),
        (lambda c: c.observe([]), "observations"),
    ],
)
def test_input_refused_before_sending_is_the_clients_own_422(call: object, field: str) -> None:
    """Checked against the wire models here, as the service would: the same error type as the service's 422,
    one line and the field named, and nothing sent (no service listens on that port)."""
    with HttpClient(f"http://127.0.0.1:{free_port()}") as http, pytest.raises(InvalidInputError) as err:
        call(http)  # type: ignore[operator]
    assert (err.value.status, err.value.field) == (422, field)
    assert "\n" not in str(err.value)
