"""Fuzz the zenoh front door with hypothesis: garbage in, the worker keeps working.

Each example publishes one bad sample (random bytes, JSON of the wrong shape,
wrong types, arrays over the limits, NaN/Infinity literals, unicode robot ids,
odd but legal key-expression chunks) and then one valid observation from the
same session.  Because one session's samples on one subscriber arrive in
order, once the valid observation's estimate has come back the bad sample
before it has been handled too, so each example checks that

* the worker is alive (the valid observation was answered),
* the bad sample was counted exactly once in
  ``bearloc_bad_samples_dropped_total{source="zenoh"}``,
* exactly one observation (the valid one) was stored: nothing bad got in and
  nothing good was lost.

The same is done for ``get`` on the localize queryable: every bad body gets a
``reply_err`` carrying a :class:`wire.ErrorReply`, and a valid query after it
is still answered.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from service import wire
from service.core.world import preset
from tests.zenoh.conftest import Service, ask, connect, err_json, free_port, make_settings, ok_json, recv

WORLD = preset("paper")
N = WORLD.n_landmarks
PROBE = "fuzz-probe"
BLOCK = zenoh.CongestionControl.BLOCK
ROBOT_ID = re.compile(wire.ROBOT_ID_PATTERN)
FUZZ = settings(max_examples=200, deadline=None, database=None, suppress_health_check=list(HealthCheck))

numbers = st.floats(allow_nan=True, allow_infinity=True) | st.integers(-(10**30), 10**30)
json_scalars = st.none() | st.booleans() | numbers | st.text(max_size=20)
json_values = st.recursive(
    json_scalars,
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=10), inner, max_size=5),
    max_leaves=20,
)
good_bearings = st.lists(st.floats(-math.pi, math.pi), min_size=N, max_size=N)


def _dumps(doc: Any) -> bytes:
    """JSON as Python writes it: NaN and Infinity become the non-standard literals a careless robot might send."""
    return json.dumps(doc, allow_nan=True).encode()


wrong_types = st.fixed_dictionaries(
    {
        "bearings": st.one_of(
            st.text(max_size=10),
            st.lists(
                st.text(max_size=3) | st.booleans() | st.dictionaries(st.text(), st.integers()), min_size=N, max_size=N
            ),
            st.integers(),
            st.just([]),
            st.just([None] * N),
        ),
        "t": st.none() | st.text(max_size=5) | st.floats(),
        "unit": st.sampled_from(["rad", "deg", "grad", "", "RAD"]),
    }
)
non_finite = st.builds(
    lambda b, i, v: {"bearings": [v if k == i else x for k, x in enumerate(b)]},
    good_bearings,
    st.integers(0, N - 1),
    st.sampled_from([math.nan, math.inf, -math.inf]),
)
huge_arrays = st.one_of(
    st.integers(wire.MAX_LANDMARKS + 1, 5_000).map(lambda n: {"bearings": [0.1] * n}),
    st.integers(N + 1, wire.MAX_LANDMARKS).map(lambda n: {"bearings": [0.1] * n}),  # legal length, wrong world
    st.just({"bearings": [0.1] * (wire.MAX_PAYLOAD_BYTES // 4)}),  # over the payload limit
    st.integers(1, 3).map(lambda n: {"observations": [{"bearings": [0.1] * N}] * (wire.MAX_BATCH + n)}),
)
out_of_range = good_bearings.map(lambda b: {"bearings": [b[0] + 100.0, *b[1:]]})
unicode_ids = st.text(min_size=1, max_size=80).filter(lambda s: not ROBOT_ID.match(s))
bad_bodies = st.one_of(
    st.binary(max_size=300).filter(lambda b: b.strip() != b""),  # empty payloads are counted too, below
    st.just(b""),
    json_values.map(_dumps),
    wrong_types.map(_dumps),
    non_finite.map(_dumps),
    huge_arrays.map(_dumps),
    out_of_range.map(_dumps),
    st.builds(lambda rid, b: _dumps({"robot_id": rid, "bearings": b}), unicode_ids, good_bearings),
)


def _legal_odd_chunk(chunk: str) -> bool:
    """Whether ``chunk`` is one legal key-expression chunk that is not a robot id.

    Verbatim chunks (``@...``) are left out: by zenoh's rules no wildcard matches
    them, so such a sample never reaches the service's ``robot/*/observation``
    subscriber at all (nothing to count).
    """
    if ROBOT_ID.match(chunk) or "/" in chunk or chunk.startswith("@"):
        return False
    try:
        zenoh.KeyExpr(f"bearloc/robot/{chunk}/observation")
    except zenoh.ZError:
        return False
    return True


odd_chunks = st.text(st.characters(codec="utf-8"), min_size=1, max_size=30).filter(_legal_odd_chunk)


def _bad_count(svc: Service) -> float:
    """Every sample the node (or the engine behind it) dropped, whatever the reason."""
    total = 0.0
    for line in svc.engine.telemetry.render().decode().splitlines():
        if line.startswith("bearloc_bad_samples_dropped_total{") and 'source="zenoh"' in line:
            total += float(line.rpartition(" ")[2])
    return total


class Probe:
    """A robot session that sends one bad sample then one good one, and waits for the good one's estimate."""

    def __init__(self, svc: Service, session: zenoh.Session) -> None:
        self.svc = svc
        self.session = session
        self.estimates = session.declare_subscriber(wire.estimate_key(PROBE), zenoh.handlers.FifoChannel(1024))
        self.t = 0.0
        self.rng = np.random.default_rng(0)

    def valid(self) -> bytes:
        self.t += 1.0
        bearings = WORLD.bearings((1.0 + self.rng.random(), 1.0 + 2 * self.rng.random()))
        return _dumps({"robot_id": PROBE, "t": self.t, "bearings": list(map(float, bearings))})

    def round(self, key: str, bad: bytes) -> None:
        """Send ``bad`` on ``key``, then a valid observation; check the counters and the answer."""
        stored, dropped = self.svc.store.count_observations(), _bad_count(self.svc)
        self.session.put(key, bad, congestion_control=BLOCK)
        self.session.put(wire.observation_key(PROBE), self.valid(), congestion_control=BLOCK)
        while True:  # the estimate of this round's valid observation (earlier ones were already taken)
            est = wire.Estimate.model_validate_json(
                recv(self.estimates.handler, "the probe's estimate").payload.to_bytes()
            )
            if est.t == self.t:
                break
        assert est.robot_id == PROBE and 1 <= est.cell <= WORLD.n_cells
        assert _bad_count(self.svc) == dropped + 1, f"bad sample not counted once: {bad[:120]!r} on {key!r}"
        assert self.svc.store.count_observations() == stored + 1, "a bad sample was stored or a good one lost"


@pytest.fixture(scope="module")
def probe(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Probe]:
    """One trained service and one robot session for all examples of this module."""
    svc = Service(make_settings(tmp_path_factory.mktemp("fuzz") / "bearloc.db", free_port()))
    svc.train()
    svc.node.start()
    with connect(svc.port) as session:
        yield Probe(svc, session)
    svc.close()


@FUZZ
@given(bad=bad_bodies)
def test_bad_observation_payloads_are_counted_and_valid_traffic_still_answered(probe: Probe, bad: bytes) -> None:
    probe.round(wire.observation_key("fuzz-bad"), bad)


@FUZZ
@given(chunk=odd_chunks, body=st.sampled_from(["no_robot_id", "same_robot_id"]))
def test_odd_key_expression_chunks_are_refused_as_robot_ids(probe: Probe, chunk: str, body: str) -> None:
    doc: dict[str, Any] = {"bearings": [0.1] * N}
    if body == "same_robot_id":
        doc["robot_id"] = chunk
    probe.round(f"bearloc/robot/{chunk}/observation", _dumps(doc))


localize_bodies = st.one_of(
    st.binary(max_size=200),
    json_values.map(_dumps),
    non_finite.map(_dumps),
    huge_arrays.map(_dumps),
    wrong_types.map(_dumps),
    st.builds(lambda m, b: _dumps({"bearings": b, "metric": m}), st.text(max_size=12), good_bearings),
)


@settings(max_examples=80, deadline=None, database=None, suppress_health_check=list(HealthCheck))
@given(bad=localize_bodies)
def test_bad_localize_queries_get_reply_err_and_the_queryable_keeps_answering(probe: Probe, bad: bytes) -> None:
    try:
        doc = json.loads(bad)
        assume(not (isinstance(doc, dict) and doc.get("metric") in ("auto", *wire.MEASURES)))
    except (ValueError, UnicodeDecodeError):
        pass
    error = err_json(ask(probe.session, wire.localize_key(), bad))
    assert error.status in (413, 422, 409) and error.error
    good = {"bearings": list(map(float, WORLD.bearings((1.5, 2.5))))}
    est = wire.Estimate.model_validate(ok_json(ask(probe.session, wire.localize_key(), json.dumps(good))))
    assert 1 <= est.cell <= WORLD.n_cells
