"""The serialised paths: ``Engine.localize_json`` / ``localize_each_json`` bytes equal ``Estimate.model_dump_json``.

An engine over a real SQLite store in a temporary folder, trained on a noisy
survey of the paper's room (cells only: the fast path's case).  Hypothesis draws
queries (units, unseen landmarks, out-of-room bearings, metrics, robot ids) and
every answer must be byte-identical to the one the vectorised path serialises,
and a query answered among others byte-identical to its answer alone.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service import wire
from service.core.chart_kernel import _seen_radians
from service.core.errors import InvalidInputError
from service.core.world import paper_world
from service.engine import Engine
from tests.api.servers import cells_engine, vectorised_json

N_LANDMARKS = paper_world().n_landmarks


@pytest.fixture(scope="module")
def engine(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Engine]:
    """A started engine with a trained cells-only model (graph and SOM off)."""
    with cells_engine(tmp_path_factory.mktemp("fast") / "bearloc.db") as eng:
        yield eng


def _query(draw: st.DrawFn) -> wire.LocalizeQuery:
    unit = draw(st.sampled_from(["rad", "deg"]))
    limit = 360.0 if unit == "deg" else 2.0 * math.pi
    bearing = st.floats(-limit, limit, allow_nan=False)
    bearings = draw(st.lists(st.one_of(bearing, st.none()), min_size=N_LANDMARKS, max_size=N_LANDMARKS))
    if all(b is None for b in bearings):
        bearings[0] = 0.5
    return wire.LocalizeQuery(
        bearings=bearings,
        unit=unit,  # type: ignore[arg-type]
        metric=draw(st.sampled_from(["auto", *wire.MEASURES])),  # type: ignore[arg-type]
        robot_id=draw(st.one_of(st.none(), st.sampled_from(["r1", "robot_7.b"]))),
    )


queries = st.composite(_query)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(q=queries())
def test_localize_json_is_byte_identical_to_the_vectorised_estimate(engine: Engine, q: wire.LocalizeQuery) -> None:
    expected = vectorised_json(engine, q)
    assert engine.localize_json(q) == expected
    assert engine.localize(q).model_dump_json().encode() == expected


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(batch=st.lists(queries(), min_size=1, max_size=12))
def test_each_json_answers_every_query_as_if_alone_and_as_the_batch_does(
    engine: Engine, batch: list[wire.LocalizeQuery]
) -> None:
    got = engine.localize_each_json(batch)  # mixed measures, units, unseen landmarks and robot ids
    assert got == [engine.localize_json(q) for q in batch]
    b = wire.LocalizeBatch(queries=batch)
    assert got == [e.model_dump_json().encode() for e in engine.localize_batch(b).estimates]


def test_each_json_gives_each_bad_query_its_own_error_and_answers_the_others(engine: Engine) -> None:
    good = wire.LocalizeQuery(bearings=[0.1, 0.2, 0.3, 0.4])
    short = wire.LocalizeQuery(bearings=[0.1])
    # what the wire model refuses, slipped past its validation: the engine's own checks still apply
    unseen = wire.LocalizeQuery(bearings=[0.1, 0.2, 0.3, 0.4])
    unseen.__dict__["bearings"] = [None] * N_LANDMARKS
    cosine = wire.LocalizeQuery(bearings=[0.1, 0.2, 0.3, 0.4])
    cosine.__dict__["metric"] = "cosine"
    got = engine.localize_each_json([good, short, unseen, cosine, good])
    assert got[0] == got[4] == engine.localize_json(good)
    for answer, query, field in ((got[1], short, "bearings"), (got[2], unseen, "bearings"), (got[3], cosine, "metric")):
        assert isinstance(answer, InvalidInputError)
        with pytest.raises(InvalidInputError) as alone:
            engine.localize_json(query)
        assert (answer.message, answer.field) == (alone.value.message, alone.value.field) and answer.field == field


@settings(max_examples=200, deadline=None)
@given(
    unit=st.sampled_from(["rad", "deg"]),
    bearings=st.lists(st.one_of(st.floats(-720.0, 720.0, allow_nan=False), st.none()), min_size=0, max_size=6),
)
def test_the_compiled_conversion_to_radians_equals_the_numpy_one(unit: str, bearings: list[float | None]) -> None:
    """The localize kernel converts the bearings it is sent (degrees too) exactly as wire.to_radians does."""
    raw = np.array(bearings, dtype=np.float64)
    seen = np.flatnonzero(~np.isnan(raw))
    x = np.full(seen.size, 7.0)
    assert _seen_radians(raw, unit == "deg", seen, x)
    assert x.tobytes() == wire.to_radians(bearings, unit)[seen].tobytes()
    if seen.size < raw.size:  # a landmark not seen is not one of the pattern's
        assert not _seen_radians(raw, unit == "deg", np.arange(raw.size), np.empty(raw.size))


def test_a_wrong_length_is_refused_as_by_the_vectorised_path(engine: Engine) -> None:
    q = wire.LocalizeQuery(bearings=[0.1, 0.2])
    with pytest.raises(InvalidInputError) as fast:
        engine.localize_json(q)
    snap = engine.snapshot
    assert snap is not None
    with pytest.raises(InvalidInputError) as slow:
        engine._localize_one(snap, q)
    assert (fast.value.message, fast.value.field) == (slow.value.message, slow.value.field)
