"""``OneQueryAnswerer``: the flat one-query pass answers the common query, declines the rest, follows the model.

An engine over a real SQLite store, trained on a noisy survey of the paper's
room (cells only).  ``tests/api/test_localize_json.py`` holds
``Engine.localize_json`` (this pass first) byte-identical to the vectorised
path for any query; this module checks that the pass really is the one
answering the common query (it could decline everything and still agree), that
it declines what it must, that a new active model is never answered from the
old one, and that ``wire.AllSeenRadQuery`` (the reader the common body takes)
accepts nothing ``LocalizeQuery`` refuses and reads what it accepts the same.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from service import wire
from service.core.errors import BearlocError
from service.core.world import paper_world
from service.engine import Engine
from service.one_query import OneQueryAnswerer
from sim_robot.survey import survey_observations
from tests.api.servers import cells_engine, vectorised_json

N_LANDMARKS = paper_world().n_landmarks


@pytest.fixture()
def engine(tmp_path: Path) -> Iterator[Engine]:
    """A trained cells-only engine whose online updates are published at once."""
    with cells_engine(tmp_path / "bearloc.db", snapshot_every_n=1) as eng:
        yield eng


def _answerer(engine: Engine) -> OneQueryAnswerer:
    snap = engine.snapshot
    assert snap is not None
    return OneQueryAnswerer(snap, engine._resolve_metric(snap, "auto"), engine.settings.model.unknown_level)


def _all_seen(draw: st.DrawFn) -> wire.LocalizeQuery:
    unit = draw(st.sampled_from(["rad", "deg"]))
    limit = 360.0 if unit == "deg" else 2.0 * math.pi
    bearings = draw(st.lists(st.floats(-limit, limit), min_size=N_LANDMARKS, max_size=N_LANDMARKS))
    return wire.LocalizeQuery(
        bearings=bearings,
        unit=unit,  # type: ignore[arg-type]
        metric=draw(st.sampled_from(["auto", *wire.MEASURES])),  # type: ignore[arg-type]
        robot_id=draw(st.one_of(st.none(), st.just("r1"))),
    )


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(q=st.composite(_all_seen)())
def test_it_answers_every_all_seen_query_with_the_vectorised_bytes(engine: Engine, q: wire.LocalizeQuery) -> None:
    body = _answerer(engine).answer(q)
    assert body is not None  # answered here, not declined to the general path
    assert body == vectorised_json(engine, q)


def test_it_declines_what_the_general_path_must_answer_or_refuse(engine: Engine) -> None:
    answerer = _answerer(engine)
    unseen = wire.LocalizeQuery(bearings=[0.1, None, 0.3, 0.4])
    short = wire.LocalizeQuery(bearings=[0.1, 0.2])
    assert answerer.answer(unseen) is None  # a landmark unseen: the pattern path
    assert answerer.answer(short) is None  # wrong length: the general path's 422
    cosine = wire.LocalizeQuery(bearings=[0.1, 0.2, 0.3, 0.4])
    cosine.__dict__["metric"] = "cosine"  # past the wire model's validation: the engine's own check words it
    assert answerer.answer(cosine) is None
    infinite = wire.LocalizeQuery(bearings=[0.1, 0.2, 0.3, 0.4])
    infinite.__dict__["bearings"] = [0.1, math.inf, 0.3, 0.4]
    assert answerer.answer(infinite) is None
    assert engine.localize_json(unseen) == vectorised_json(engine, unseen)


def test_a_new_active_model_is_answered_from_itself(engine: Engine) -> None:
    q = wire.LocalizeQuery(bearings=[0.1, 0.2, 0.3, 0.4])
    first = json.loads(engine.localize_json(q))
    before = engine.snapshot
    engine.observe_many(survey_observations(paper_world(), 2, noise_rad=0.3, seed=9, robot_id="survey"))
    assert engine.snapshot is not before  # an online update published a new snapshot of the same version
    assert engine.localize_json(q) == vectorised_json(engine, q)
    trained = engine.train(wire.TrainRequest())
    second = json.loads(engine.localize_json(q))
    assert (first["model_version"], second["model_version"]) == (trained.version - 1, trained.version)
    assert engine.localize_json(q) == vectorised_json(engine, q)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    group=st.lists(st.composite(_all_seen)(), min_size=1, max_size=8),
    metric=st.sampled_from(["auto", "mahalanobis"]),
)
def test_it_answers_a_group_of_one_measure_in_one_pass_with_each_query_s_own_bytes(
    engine: Engine, group: list[wire.LocalizeQuery], metric: str
) -> None:
    group = [q.model_copy(update={"metric": metric}) for q in group]  # the worker's usual group: one measure
    bodies = _answerer(engine).answer_each(group)
    assert None not in bodies  # every one answered here, not declined
    assert bodies == [vectorised_json(engine, q) for q in group]


def test_in_a_group_it_declines_each_query_it_must_and_answers_the_rest(engine: Engine) -> None:
    good = wire.LocalizeQuery(bearings=[0.1, 0.2, 0.3, 0.4], robot_id="r1")
    degrees = wire.LocalizeQuery(bearings=[10.0, 20.0, 300.0, 40.0], unit="deg")
    unseen = wire.LocalizeQuery(bearings=[0.1, None, 0.3, 0.4])
    short = wire.LocalizeQuery(bearings=[0.1, 0.2])
    other_measure = wire.LocalizeQuery(bearings=[0.1, 0.2, 0.3, 0.4], metric="naive_bayes")
    infinite = wire.LocalizeQuery(bearings=[0.1, 0.2, 0.3, 0.4])
    infinite.__dict__["bearings"] = [0.1, math.inf, 0.3, 0.4]
    group = [short, good, unseen, degrees, other_measure, infinite, good]
    bodies = _answerer(engine).answer_each(group)
    assert [b is None for b in bodies] == [True, False, True, False, True, True, False]
    for body, q in zip(bodies, group, strict=True):
        if body is not None:
            assert body == vectorised_json(engine, q)
    # the engine answers the declined ones the general way: each as if alone
    answers = engine.localize_each_json(group)
    assert (answers[2], answers[4]) == (engine.localize_json(unseen), engine.localize_json(other_measure))
    assert all(isinstance(answers[i], BearlocError) for i in (0, 5))


def test_a_group_on_a_new_active_model_is_answered_from_it(engine: Engine) -> None:
    group = [wire.LocalizeQuery(bearings=[0.1, 0.2, 0.3, 0.4]), wire.LocalizeQuery(bearings=[1.0, 2.0, -1.0, 0.5])]
    before = [json.loads(b) for b in engine.localize_each_json(group)]  # type: ignore[arg-type]
    trained = engine.train(wire.TrainRequest())
    after = engine.localize_each_json(group)
    assert after == [vectorised_json(engine, q) for q in group]
    assert {b["model_version"] for b in before} == {trained.version - 1}
    assert {json.loads(b)["model_version"] for b in after} == {trained.version}  # type: ignore[arg-type]


_ANY_JSON_NUMBER = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False, width=64),
    st.floats(-7.0, 7.0),
    st.integers(-400, 400),
    st.sampled_from([2.0 * math.pi, -2.0 * math.pi, math.nextafter(2.0 * math.pi, 9.0), -0.0, 360.0, 360.5]),
)
_BEARING_ITEM = st.one_of(_ANY_JSON_NUMBER, st.none(), st.booleans(), st.just("1.5"))
_BODY = st.fixed_dictionaries(
    {
        "bearings": st.one_of(
            st.lists(st.floats(-6.3, 6.3), min_size=1, max_size=6),  # mostly what robots send
            st.lists(st.one_of(st.floats(-400.0, 400.0), st.none()), min_size=1, max_size=6),
            st.lists(_BEARING_ITEM, min_size=0, max_size=6),
        )
    },
    optional={
        "unit": st.sampled_from(["rad", "deg", "grad", None]),
        "metric": st.sampled_from(["auto", *wire.MEASURES, "cosine"]),
        "robot_id": st.one_of(st.none(), st.sampled_from(["r1", "robot_7.b", "", "a b", "x" * 65])),
        "extra": st.just(1),
    },
)


@settings(max_examples=400, deadline=None)
@given(doc=_BODY)
def test_the_all_seen_reader_accepts_only_what_localize_query_accepts_and_reads_it_the_same(doc: dict) -> None:
    body = json.dumps(doc).encode()
    try:
        full = wire.LocalizeQuery.model_validate_json(body)
    except ValidationError as refused:
        event("refused")
        with pytest.raises(ValidationError):
            wire.AllSeenRadQuery.model_validate_json(body)
        with pytest.raises(ValidationError) as read:
            wire.read_localize_query(body)
        assert read.value.errors() == refused.errors()  # the caller sees LocalizeQuery's own reasons
        return
    got = wire.read_localize_query(body)
    common = full.unit == "rad" and None not in full.bearings
    event("common" if common else "accepted, not common")
    # the common body takes the Python-free reader, unless it says null (robot_id) or "deg" elsewhere
    assert isinstance(got, wire.AllSeenRadQuery) == (common and b"null" not in body and b'"deg"' not in body)
    assert got.model_dump() == full.model_dump()
    assert got.radians().tobytes() == full.radians().tobytes()


def test_a_common_body_is_answered_through_the_all_seen_reader_as_a_localize_query_is(engine: Engine) -> None:
    body = json.dumps({"bearings": [0.1, -2.0, 3.0, 6.2], "robot_id": "r1", "metric": "naive_bayes"}).encode()
    quick = wire.read_localize_query(body)
    assert isinstance(quick, wire.AllSeenRadQuery)
    full = wire.LocalizeQuery.model_validate_json(body)
    assert engine.localize_json(quick) == engine.localize_json(full) == vectorised_json(engine, full)
    assert _answerer(engine).answer(quick) is not None
