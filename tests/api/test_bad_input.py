"""Bad input gets 422 (or 404/409/413) naming the field at fault, on a real server."""

from __future__ import annotations

import httpx
import pytest

from service.core.world import paper_world

GOOD = list(map(float, paper_world().bearings((1.5, 2.5))))


def _locs(r: httpx.Response) -> list[list[object]]:
    return [d["loc"] for d in r.json()["detail"]]


@pytest.mark.parametrize(
    ("body", "loc"),
    [
        ({"bearings": GOOD[:3]}, ["body", "bearings"]),  # wrong length (the model has 4 landmarks)
        ({"bearings": ["north", *GOOD[1:]]}, ["body", "bearings", 0]),  # not a number
        ({"bearings": [0.1] * 65}, ["body", "bearings"]),  # too many landmarks
        ({"bearings": [*GOOD[:3], 9.0]}, ["body", "bearings"]),  # out of range for radians
        ({"bearings": GOOD, "metric": "cosine"}, ["body", "metric"]),  # unknown metric
        ({"bearings": GOOD, "unit": "grad"}, ["body", "unit"]),
        ({"bearings": [None, None, None, None]}, ["body", "bearings"]),  # nothing seen
        ({"queries": [{"bearings": GOOD}, {"bearings": GOOD[:2]}]}, ["body", "queries", 1, "bearings"]),
        ({"bearings": GOOD, "colour": "red"}, ["body", "colour"]),  # unknown field
    ],
)
def test_localize_422_names_the_field(tclient: httpx.Client, body: dict[str, object], loc: list[object]) -> None:
    r = tclient.post("/localize", json=body)
    assert r.status_code == 422, r.text
    assert loc in _locs(r), r.text


def test_nan_literal_is_refused_naming_the_bearing(tclient: httpx.Client) -> None:
    raw = '{"bearings": [NaN, 0.1, 0.2, 0.3]}'
    r = tclient.post("/localize", content=raw, headers={"content-type": "application/json"})
    assert r.status_code == 422
    assert ["body", "bearings", 0] in _locs(r)


def test_broken_json_is_422(tclient: httpx.Client) -> None:
    r = tclient.post("/localize", content=b"{bearings: ", headers={"content-type": "application/json"})
    assert r.status_code == 422
    assert r.json()["detail"][0]["type"] == "json_invalid"


def test_bad_observations_422_and_nothing_stored(client: httpx.Client) -> None:
    good = {"robot_id": "r1", "bearings": GOOD}
    cases = [
        ({"robot_id": "r 1", "bearings": GOOD}, ["body", "robot_id"]),
        ({"robot_id": "r1", "bearings": GOOD, "cell": 99}, ["body", "cell"]),
        ({"robot_id": "r1", "bearings": GOOD, "cell": 0}, ["body", "cell"]),
        ({"robot_id": "r1", "bearings": GOOD[:2]}, ["body", "bearings"]),
        ({"observations": [good, {"robot_id": "r1", "bearings": GOOD[:2]}]}, ["body", "observations", 1, "bearings"]),
        (
            {"observations": [good, {"robot_id": "r1", "bearings": [1e9, 0, 0, 0]}]},
            ["body", "observations", 1, "bearings"],
        ),
        ({"observations": []}, ["body", "observations"]),
    ]
    for body, loc in cases:
        r = client.post("/observations", json=body)
        assert r.status_code == 422, (body, r.text)
        assert loc in _locs(r), (body, r.text)
    assert client.get("/observations").json()["observations"] == []  # a refused batch stores nothing
    metrics = client.get("/metrics").text
    assert 'bearloc_bad_samples_dropped_total{reason="validation",source="rest"}' in metrics
    assert 'bearloc_bad_samples_dropped_total{reason="invalid",source="rest"}' in metrics


def test_unknown_version_is_404_and_bad_version_422(tclient: httpx.Client) -> None:
    r = tclient.post("/models/999/activate")
    assert r.status_code == 404
    assert _locs(r) == [["path", "version"]]
    assert tclient.get("/models/999/report").status_code == 404
    assert tclient.delete("/models/999").status_code == 404
    r = tclient.post("/models/latest/activate")
    assert r.status_code == 422
    assert ["path", "version"] in _locs(r)


def test_bad_query_parameters_are_422(client: httpx.Client) -> None:
    assert ["query", "limit"] in _locs(client.get("/observations", params={"limit": 0}))
    assert ["query", "robot"] in _locs(client.get("/observations", params={"robot": "a/b"}))


def test_distance_before_a_graph_is_409(client: httpx.Client) -> None:
    r = client.post("/distance", json={"a": GOOD, "b": GOOD})
    assert r.status_code == 409
    assert "graph" in r.json()["detail"][0]["msg"]


def test_huge_body_is_413(client: httpx.Client) -> None:
    big = b'{"observations": [' + b'{"robot_id": "r", "bearings": [0.1, 0.2, 0.3, 0.4]},' * 30000 + b"]}"
    assert len(big) > 1 << 20
    r = client.post("/observations", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413
    assert r.json()["detail"][0]["type"] == "payload_too_large"

    # chunked (no Content-Length): refused while streaming
    def chunks():  # type: ignore[no-untyped-def]
        for i in range(0, len(big), 65536):
            yield big[i : i + 65536]

    r = client.post("/localize", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413
    assert client.get("/observations").json()["observations"] == []


@pytest.mark.parametrize(
    ("body", "loc"),
    [
        ({"bearings": [False, 0.1, 0.2, 0.3]}, ["body", "bearings", 0]),
        ({"bearings": ["1.5", 0.1, 0.2, 0.3]}, ["body", "bearings", 0]),
    ],
)
def test_non_numbers_are_not_coerced_into_bearings(
    tclient: httpx.Client, body: dict[str, object], loc: list[object]
) -> None:
    """JSON booleans and numeric strings are refused (lax parsing would turn them into 0.0 / 1.5)."""
    r = tclient.post("/localize", json=body)
    assert r.status_code == 422, r.text
    assert any(d["loc"] == loc for d in r.json()["detail"]), r.text


def test_boolean_cell_is_refused(client: httpx.Client) -> None:
    """A survey observation's cell must be an integer, not ``true``."""
    obs = {"robot_id": "r1", "bearings": [0.1, 0.2, 0.3, 0.4], "cell": True}
    r = client.post("/observations", json=obs)
    assert r.status_code == 422, r.text
    assert any(d["loc"][-1] == "cell" for d in r.json()["detail"]), r.text
