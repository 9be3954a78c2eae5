"""Decoding zenoh payloads into wire models: same rules as the REST door, every failure a reason."""

from __future__ import annotations

import json

import pytest
from pydantic import ValidationError

from service import wire
from service.zenoh_node import RejectedInputError, WorldShape, decode_observations, from_validation_error, read_localize

SHAPE = WorldShape(n_landmarks=4, n_cells=15)
KEY = wire.observation_key("r1")
B = [0.1, -0.2, 0.3, None]


def _slow_path(body: bytes) -> wire.LocalizeQuery:
    """What json.loads + model_validate says (the path batches take)."""
    try:
        return wire.LocalizeQuery.model_validate(json.loads(body))
    except ValidationError as e:
        raise from_validation_error(e) from None


@pytest.mark.parametrize(
    "body",
    [
        json.dumps({"bearings": B}),
        json.dumps({"bearings": B, "unit": "deg", "metric": "mahalanobis", "robot_id": "a.b-c_1"}),
        json.dumps({"bearings": [7.0, 0, 0, 0]}),
        json.dumps({"bearings": [None, None]}),
        json.dumps({"bearings": B, "extra": 1}),
        json.dumps({"bearings": B, "robot_id": "no spaces"}),
        json.dumps([1, 2]),
        '{"bearings": [Infinity, 0, 0, 0]}',
    ],
)
def test_the_fast_localize_path_agrees_with_the_general_one(body: str) -> None:
    try:
        expected: wire.LocalizeQuery | tuple[str | None, str] = _slow_path(body.encode())
    except RejectedInputError as r:
        expected = (r.field, r.reason)
    try:
        got: wire.LocalizeQuery | wire.LocalizeBatch | tuple[str | None, str] = read_localize(body.encode())
    except RejectedInputError as r:
        got = (r.field, r.reason)
    assert got == expected


def test_read_localize_tells_batches_from_single_queries() -> None:
    batch = read_localize(json.dumps({"queries": [{"bearings": B}, {"bearings": B, "metric": "euclidean"}]}).encode())
    assert isinstance(batch, wire.LocalizeBatch) and len(batch.queries) == 2
    with pytest.raises(RejectedInputError) as bad:
        read_localize(b"{oops")
    assert (bad.value.reason, bad.value.status) == ("not_json", 422)
    with pytest.raises(RejectedInputError) as big:
        read_localize(b" " * (wire.MAX_PAYLOAD_BYTES + 1))
    assert (big.value.reason, big.value.status) == ("too_large", 413)


def test_an_observation_takes_its_robot_id_from_the_key() -> None:
    (obs,) = decode_observations(KEY, json.dumps({"bearings": B, "t": 1.5}).encode(), SHAPE)
    assert (obs.robot_id, obs.t, obs.bearings) == ("r1", 1.5, B)


def test_a_batch_body_gives_every_observation() -> None:
    body = {"observations": [{"bearings": B, "cell": 3}, {"bearings": B, "robot_id": "r1"}]}
    got = decode_observations(KEY, json.dumps(body).encode(), SHAPE)
    assert [(o.robot_id, o.cell) for o in got] == [("r1", 3), ("r1", None)]


@pytest.mark.parametrize(
    ("body", "reason", "field"),
    [
        (b"", "empty", None),
        (b"\xff\xfe", "not_json", None),
        (b"{", "not_json", None),
        (json.dumps({"bearings": [0.1]}).encode(), "wrong_length", "bearings"),
        (json.dumps({"bearings": B, "cell": 16}).encode(), "bad_cell", "cell"),
        (json.dumps({"bearings": B, "robot_id": "r2"}).encode(), "robot_id_mismatch", "robot_id"),
        (
            json.dumps({"observations": [{"bearings": B}, {"bearings": [1.0]}]}).encode(),
            "wrong_length",
            "observations.1.bearings",
        ),
        (
            json.dumps({"observations": [{"bearings": B, "robot_id": "x"}]}).encode(),
            "robot_id_mismatch",
            "observations.0.robot_id",
        ),
        (json.dumps({"observations": []}).encode(), "schema", "observations"),
        (json.dumps({"bearings": B, "position": {"x": 1}}).encode(), "schema", "position.y"),
        (json.dumps("hello").encode(), "schema", None),
    ],
)
def test_bad_observation_bodies_say_why(body: bytes, reason: str, field: str | None) -> None:
    with pytest.raises(RejectedInputError) as err:
        decode_observations(KEY, body, SHAPE)
    assert (err.value.reason, err.value.field) == (reason, field)
