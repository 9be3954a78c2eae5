"""The walk test the geodesic graph asks of every robot's stream (service/core/graph_walk_check.py).

Simulated streams in the paper room and a 6 x 4 m lab (8 x 12 cells, five
landmarks): walks and cell-by-cell surveys pass at every noise and step the
calibration covers; shuffled surveys, interleaved robots and still robots fail,
each with its own verdict.  ``bench/walk_check.py`` sweeps the full grid.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from service.core.graph_walk_check import (
    MAX_LAG_RATIO,
    MAX_STEP_RATIO,
    MIN_JUDGED_ROWS,
    check_stream,
    check_streams,
)
from service.core.walk import random_walk
from service.core.world import World, noisy_bearings, paper_world

LAB = World(6.0, 4.0, 8, 12, np.array([(-0.5, 1.0), (-0.5, 3.0), (6.5, 1.0), (6.5, 3.0), (3.0, 4.8)]), "lab")
WORLDS = {"paper": paper_world(), "lab": LAB}


def _walk(world: World, n: int, step: float, noise_deg: float, seed: int) -> NDArray[np.float64]:
    rng = np.random.default_rng(seed)
    return noisy_bearings(world, random_walk(world, n, step, rng), np.deg2rad(noise_deg), rng)


def _survey(world: World, per_cell: int, noise_deg: float, seed: int) -> NDArray[np.float64]:
    """A survey cell after cell (the order ``sim_robot.survey.survey_observations`` posts it in)."""
    rng = np.random.default_rng(seed)
    xy, _ = world.random_positions(per_cell, rng)
    return noisy_bearings(world, xy, np.deg2rad(noise_deg), rng)


@pytest.mark.parametrize("world", sorted(WORLDS))
@pytest.mark.parametrize(("step", "noise_deg"), [(0.05, 0.0), (0.05, 2.0), (0.1, 1.0), (0.5, 0.0), (0.5, 2.0)])
def test_a_walk_passes(world: str, step: float, noise_deg: float) -> None:
    for seed in range(3):
        c = check_stream(_walk(WORLDS[world], 400, step, noise_deg, seed))
        assert c.is_walk, (seed, c)
        assert c.ratio < MAX_STEP_RATIO and c.lag_ratio < MAX_LAG_RATIO
        assert c.reason() == ""


@pytest.mark.parametrize("world", sorted(WORLDS))
def test_a_survey_posted_cell_after_cell_passes_and_the_same_survey_shuffled_fails(world: str) -> None:
    w = WORLDS[world]
    per_cell = max(1, 400 // w.n_cells)
    for seed in range(3):
        survey = _survey(w, per_cell, 1.0, seed)
        assert check_stream(survey).is_walk
        shuffled = check_stream(survey[np.random.default_rng(seed).permutation(len(survey))])
        assert shuffled.verdict == "unordered", shuffled
        assert shuffled.ratio > MAX_STEP_RATIO + 0.1  # a consecutive pair is a random pair: ratio about 1
        assert "not near neighbours" in shuffled.reason()


@pytest.mark.parametrize("k", [2, 3, 5])
def test_robots_interleaved_under_one_id_fail(k: int) -> None:
    for seed in range(3):
        walks = [_walk(LAB, 400 // k, 0.1, 1.0, 10 * seed + i) for i in range(k)]
        m = min(len(w) for w in walks)
        mixed = np.stack([w[:m] for w in walks], axis=1).reshape(k * m, -1)
        c = check_stream(mixed)
        assert c.verdict == "interleaved", c
        assert "several robots interleaved" in c.reason()


def test_a_convoy_under_one_id_passes_the_step_ratio_but_not_the_lag_test() -> None:
    """Two robots on one path, the second 3 steps behind the first, interleaved: consecutive rows are only 0.3 m
    apart (``ratio`` looks like a walk's), but rows 2 apart are 0.1 m apart."""
    rng = np.random.default_rng(4)
    path = random_walk(LAB, 403, 0.1, rng)
    lead, follow = path[3:], path[:-3]
    mixed = noisy_bearings(LAB, np.stack([lead, follow], axis=1).reshape(-1, 2), np.deg2rad(0.5), rng)
    c = check_stream(mixed)
    assert c.ratio < MAX_STEP_RATIO and c.lag_ratio > MAX_LAG_RATIO + 0.5
    assert c.verdict == "interleaved"


@pytest.mark.parametrize("world", sorted(WORLDS))
@pytest.mark.parametrize("noise_deg", [0.0, 0.5, 2.0])
def test_a_robot_standing_still_fails_as_not_moving(world: str, noise_deg: float) -> None:
    w = WORLDS[world]
    rng = np.random.default_rng(3)
    spot = np.tile(rng.uniform((0, 0), (w.width, w.height)), (300, 1))
    c = check_stream(noisy_bearings(w, spot, np.deg2rad(noise_deg), rng))
    assert c.verdict == "still", c
    assert "does not move" in c.reason()
    if noise_deg > 0:  # a vibrating robot (1 cm) is no different
        jitter = spot + rng.normal(0.0, 0.01, size=spot.shape)
        assert check_stream(noisy_bearings(w, jitter, np.deg2rad(noise_deg), rng)).verdict == "still"


def test_a_robot_that_mostly_stands_without_noise_is_still() -> None:
    X = _walk(LAB, 400, 0.1, 0.0, 1)
    X[np.arange(400) % 4 != 0] = X[0]  # three steps in four: exactly the same reading
    assert check_stream(X).verdict == "still"


def test_a_short_stream_is_too_short_to_judge() -> None:
    c = check_stream(_walk(LAB, MIN_JUDGED_ROWS - 1, 0.2, 1.0, 0))
    assert c.verdict == "short" and str(MIN_JUDGED_ROWS) in c.reason()
    assert check_stream(_walk(LAB, MIN_JUDGED_ROWS, 0.2, 1.0, 0)).is_walk
    with pytest.raises(ValueError, match="at least 3"):
        check_stream(np.zeros((2, 5)))


def test_the_verdict_is_reproducible_and_per_segment() -> None:
    walk = _walk(LAB, 300, 0.1, 1.0, 2)
    survey = _survey(LAB, 3, 1.0, 2)
    shuffled = survey[np.random.default_rng(0).permutation(len(survey))]
    X = np.vstack([walk, shuffled])
    segments = np.r_[np.zeros(len(walk), dtype=np.int64), np.ones(len(shuffled), dtype=np.int64)]
    checks = check_streams(X, segments)
    assert [c.verdict for c in checks] == ["walk", "unordered"]
    assert checks == check_streams(X, segments)  # seeded pair sample: the same data, the same numbers


def test_relative_step_scales_compare_the_streams_where_they_meet() -> None:
    from service.core.graph_walk_check import relative_step_scales

    def scales(*parts: NDArray[np.float64]) -> NDArray[np.float64]:
        segments = np.concatenate([np.full(len(p), i, dtype=np.int64) for i, p in enumerate(parts)])
        return relative_step_scales(np.vstack(parts), segments)

    alike = scales(_walk(LAB, 400, 0.1, 1.0, 1), _walk(LAB, 400, 0.1, 1.0, 2))
    assert np.all(np.abs(alike - 1.0) < 0.15)
    fast, slow = scales(_walk(LAB, 400, 0.4, 0.0, 1), _walk(LAB, 400, 0.1, 0.0, 2))
    assert fast > 2.5 and slow < 0.4  # four times the step: about 4 and 1/4
    assert np.isnan(scales(_walk(LAB, 100, 0.1, 1.0, 1))).all()  # one stream: nothing to compare with
