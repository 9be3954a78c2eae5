"""Decoding zenoh payloads into wire models: same rules as the REST door, every failure a reason."""

from __future__ import annotations

import json

import pytest
from pydantic import ValidationError

from service import wire
from service.core.site import paper_site
from service.zenoh_decode import (
    RejectedInputError,
    decode_observations,
    from_validation_error,
    load_json,
    read_localize,
)

SITE = paper_site()  # 4 landmarks, 3 x 5 cells of 1 m in a 3 m x 5 m room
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


#: bodies json.loads cannot take: nesting past the recursion limit, an integer past the 4300-digit limit
UNREADABLE = [
    b'{"queries": ' + b"[" * 50_000 + b"]" * 50_000 + b"}",
    b'{"queries": [{"bearings": [' + b"1" * 5000 + b", 1, 1, 1]}]}",
    b'{"observations": ' + b"[" * 50_000 + b"]" * 50_000 + b"}",
    b'{"bearings": [' + b"1" * 5000 + b", 1, 1, 1]}",
]


@pytest.mark.parametrize("body", UNREADABLE)
def test_json_too_deep_or_with_a_huge_integer_is_not_json(body: bytes) -> None:
    with pytest.raises(RejectedInputError) as err:
        load_json(body)
    assert (err.value.reason, err.value.status) == ("not_json", 422)


@pytest.mark.parametrize("body", UNREADABLE)
def test_read_localize_refuses_unreadable_json_with_a_reason(body: bytes) -> None:
    with pytest.raises(RejectedInputError) as err:
        read_localize(body)
    assert err.value.reason in ("not_json", "schema")  # pydantic's own parser reads a huge integer, then refuses it


def test_read_localize_tells_batches_from_single_queries() -> None:
    batch = read_localize(json.dumps({"queries": [{"bearings": B}, {"bearings": B, "metric": "euclidean"}]}).encode())
    assert isinstance(batch, wire.LocalizeBatch) and len(batch.queries) == 2
    with pytest.raises(RejectedInputError) as bad:
        read_localize(b"{oops")
    assert (bad.value.reason, bad.value.status) == ("not_json", 422)
    with pytest.raises(RejectedInputError) as big:
        read_localize(b" " * (wire.MAX_PAYLOAD_BYTES + 1))
    assert (big.value.reason, big.value.status) == ("too_large", 413)


def test_a_localize_body_whose_robot_id_is_queries_is_a_single_query() -> None:
    q = read_localize(json.dumps({"bearings": B, "robot_id": "queries"}).encode())
    assert isinstance(q, wire.LocalizeQuery) and q.robot_id == "queries"


def test_an_observation_takes_its_robot_id_from_the_key() -> None:
    (obs,), rejected = decode_observations(KEY, json.dumps({"bearings": B, "t": 1.5}).encode(), SITE)
    assert (obs.robot_id, obs.t, obs.bearings, rejected) == ("r1", 1.5, B, [])


def test_a_batch_body_gives_every_observation() -> None:
    body = {
        "observations": [
            {"bearings": B, "cell": 3},
            {"bearings": B, "robot_id": "r1"},
            {"bearings": B, "robot_id": None},
        ]
    }
    got, rejected = decode_observations(KEY, json.dumps(body).encode(), SITE)
    assert [(o.robot_id, o.cell) for o in got] == [("r1", 3), ("r1", None), ("r1", None)] and rejected == []


def test_a_position_labels_its_cell_and_must_agree_with_a_given_one() -> None:
    body = {
        "observations": [
            {"bearings": B, "position": {"x": 2.5, "y": 4.5}},  # cell 15
            {"bearings": B, "position": {"x": 1.0, "y": 1.0}, "cell": 4},  # on the corner of cells 1, 2, 4, 5
            {"bearings": B, "position": {"x": 3.0, "y": 5.0}, "cell": 15},  # the far corner, walls included
        ]
    }
    got, rejected = decode_observations(KEY, json.dumps(body).encode(), SITE)
    assert [o.cell for o in got] == [None, 4, 15] and rejected == []


def test_one_bad_observation_of_a_batch_is_refused_alone_with_its_own_reason() -> None:
    good = {"bearings": B, "t": 0.0}  # each good one's t is its index in the batch
    bad = [
        ({"bearings": [1.0, 2.0]}, "wrong_length", "bearings"),
        ({"bearings": B, "cell": 0}, "bad_cell", "cell"),
        ({"bearings": B, "cell": 99}, "bad_cell", "cell"),
        ({"bearings": B, "position": {"x": 100.0, "y": 1.0}}, "bad_position", "position"),
        ({"bearings": B, "position": {"x": 2.5, "y": 4.5}, "cell": 1}, "label_mismatch", "cell"),
        ({"bearings": B, "robot_id": "r2"}, "robot_id_mismatch", "robot_id"),
        ({"bearings": B, "robot_id": 5}, "schema", "robot_id"),
        ({"bearings": ["a", 0, 0, 0]}, "schema", "bearings.0"),
        (7, "schema", None),
    ]
    items = [good]
    for item, _, _ in bad:
        items += [item, {**good, "t": float(len(items) + 1)}]
    got, rejected = decode_observations(KEY, json.dumps({"observations": items}).encode(), SITE)
    assert [o.t for o in got] == [float(i) for i in range(0, len(items), 2)]
    where = [f"observations.{2 * k + 1}" for k in range(len(bad))]  # the bad ones sit at the odd indices
    assert [(r.reason, r.field) for r in rejected] == [
        (reason, at + (f".{field}" if field else "")) for at, (_, reason, field) in zip(where, bad, strict=True)
    ]


@pytest.mark.parametrize(
    ("body", "reason", "field"),
    [
        (b"", "empty", None),
        (b"\xff\xfe", "not_json", None),
        (b"{", "not_json", None),
        (json.dumps({"bearings": [0.1]}).encode(), "wrong_length", "bearings"),
        (json.dumps({"bearings": B, "cell": 16}).encode(), "bad_cell", "cell"),
        (json.dumps({"bearings": B, "cell": -1}).encode(), "bad_cell", "cell"),
        (json.dumps({"bearings": B, "position": {"x": -0.5, "y": 1}}).encode(), "bad_position", "position"),
        (json.dumps({"bearings": B, "cell": 2, "position": {"x": 0.5, "y": 0.5}}).encode(), "label_mismatch", "cell"),
        (json.dumps({"bearings": B, "robot_id": "r2"}).encode(), "robot_id_mismatch", "robot_id"),
        (json.dumps({"observations": []}).encode(), "schema", "observations"),
        (json.dumps({"observations": {"bearings": B}}).encode(), "schema", "observations"),
        (json.dumps({"observations": [{"bearings": B}], "t": 1}).encode(), "schema", "t"),
        (json.dumps({"bearings": B, "position": {"x": 1}}).encode(), "schema", "position.y"),
        (json.dumps("hello").encode(), "schema", None),
    ],
)
def test_bad_observation_bodies_say_why(body: bytes, reason: str, field: str | None) -> None:
    with pytest.raises(RejectedInputError) as err:
        decode_observations(KEY, body, SITE)
    assert (err.value.reason, err.value.field) == (reason, field)
