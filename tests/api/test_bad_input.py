"""Bad input gets 422 (or 404/409/413) naming the field at fault, on a real server."""

from __future__ import annotations

import httpx
import pytest

from service.core.world import paper_world
from tests.api.servers import ThreadServer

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


DEEP = b'{"bearings": ' + b"[" * 5000 + b"]" * 5000 + b"}"  # nested past json.loads' recursion limit


@pytest.mark.parametrize(
    ("path", "body"),
    [
        ("/localize", DEEP),
        ("/localize", b'{"queries": ' + b"[" * 5000 + b"]" * 5000 + b"}"),
        ("/observations", b'{"observations": ' + b"[" * 5000 + b"]" * 5000 + b"}"),
        ("/distance", b'{"a": ' + b"[" * 5000 + b"]" * 5000 + b"}"),
        ("/models/train", DEEP),
        ("/localize", b'{"queries": [{"bearings": [' + b"1" * 5000 + b", 1, 1, 1]}]}"),  # past the 4300-digit limit
    ],
)
def test_json_nested_too_deep_or_with_a_huge_integer_is_422(client: httpx.Client, path: str, body: bytes) -> None:
    r = client.post(path, content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"][0] == "body"


@pytest.mark.parametrize(
    ("path", "raw", "loc"),
    [
        ("/localize", '{"bearings": [0.1, 0.2, 0.3, 0.4], "robot_id": "\\ud800"}', ["body", "robot_id"]),
        ("/localize", '{"bearings": [0.1, 0.2, 0.3, 0.4], "metric": "\\udfff"}', ["body", "metric"]),
        ("/localize", '{"bearings": [0.1, 0.2, 0.3, 0.4], "\\ud800": 1}', ["body"]),  # a key pydantic cannot name
        ("/observations", '{"observations": [{"robot_id": "\\ud800", "bearings": [0.1]}]}', None),
        ("/distance", '{"a": [0.1], "b": [0.1], "unit": "\\ud800"}', ["body", "unit"]),
    ],
)
def test_a_lone_surrogate_in_a_string_is_422_naming_the_field(
    tclient: httpx.Client, path: str, raw: str, loc: list[object] | None
) -> None:
    """JSON may escape a lone UTF-16 surrogate; the 422 that echoes it is still a valid (ASCII-escaped) body."""
    r = tclient.post(path, content=raw.encode(), headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    assert r.content.isascii()
    if loc is not None:
        assert loc in _locs(r), r.text


def test_a_robot_called_like_a_batch_key_sends_single_items(client: httpx.Client) -> None:
    for robot in ("queries", "observations"):
        r = client.post("/observations", json={"robot_id": robot, "bearings": GOOD, "cell": 8})
        assert r.status_code == 202, r.text
    assert {o["robot_id"] for o in client.get("/observations").json()["observations"]} == {"queries", "observations"}


def test_a_localize_query_from_a_robot_called_queries_is_answered(tclient: httpx.Client) -> None:
    r = tclient.post("/localize", json={"bearings": GOOD, "robot_id": "queries"})
    assert r.status_code == 200, r.text
    assert r.json()["robot_id"] == "queries"


def test_labels_must_be_in_the_room_and_agree(client: httpx.Client) -> None:
    """A position outside the room would be clipped to an edge cell, and a cell that does not contain the
    position contradicts it: both are refused rather than learned as a wrong label."""
    cases = [
        ({"robot_id": "r1", "bearings": GOOD, "position": {"x": 100.0, "y": 1.0}}, ["body", "position"], None),
        ({"robot_id": "r1", "bearings": GOOD, "position": {"x": -0.5, "y": 1.0}}, ["body", "position"], None),
        (
            {"robot_id": "r1", "bearings": GOOD, "cell": 1, "position": {"x": 2.5, "y": 4.5}},
            ["body", "cell"],
            "label_mismatch",
        ),
        (
            {"observations": [{"robot_id": "r1", "bearings": GOOD, "position": {"x": 1.5, "y": 9.0}}]},
            ["body", "observations", 0, "position"],
            None,
        ),
    ]
    for body, loc, kind in cases:
        r = client.post("/observations", json=body)
        assert r.status_code == 422, (body, r.text)
        assert loc in _locs(r), (body, r.text)
        if kind is not None:
            assert r.json()["detail"][0]["type"] == kind
    assert client.get("/observations").json()["observations"] == []
    on_the_line = {"robot_id": "r1", "bearings": GOOD, "cell": 4, "position": {"x": 1.0, "y": 1.0}}  # cells 1, 2, 4, 5
    assert client.post("/observations", json=on_the_line).status_code == 202
    (stored,) = client.get("/observations").json()["observations"]
    assert stored["cell"] == 4


def test_train_activate_must_be_a_json_boolean(tclient: httpx.Client) -> None:
    for value in ("yes", 1):
        r = tclient.post("/models/train", json={"activate": value})
        assert r.status_code == 422, r.text
        assert ["body", "activate"] in _locs(r)


def test_starlette_refusals_have_the_one_error_shape(client: httpx.Client) -> None:
    r = client.get("/localize")
    assert r.status_code == 405
    assert r.json()["detail"] == [{"loc": ["path"], "msg": "Method Not Allowed", "type": "method_not_allowed"}]
    assert "POST" in r.headers["allow"]
    r = client.get("/no/such/route")
    assert r.status_code == 404
    assert r.json()["detail"][0]["type"] == "not_found"


def test_a_bug_answers_500_in_the_one_shape_without_internals(
    server: ThreadServer, client: httpx.Client, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken() -> object:
        raise RuntimeError("secret internals")

    monkeypatch.setattr(server.runtime.engine, "list_models", broken)
    r = client.get("/models")
    assert r.status_code == 500
    assert r.json() == {"detail": [{"loc": ["body"], "msg": "internal error", "type": "internal_error"}]}
