"""The robot's parts without the network: walk, bearing sensor, accuracy tracker."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service import wire
from service.core.world import paper_world
from sim_robot.noise import BearingSensor
from sim_robot.tracker import AccuracyTracker, Truth
from sim_robot.walker import Walker


def walk(n: int, step: float = 0.1, seed: int = 0, chunk: int = 16) -> np.ndarray:
    w = Walker(paper_world(), step, np.random.default_rng(seed), chunk=chunk)
    return np.array([w.next_position() for _ in range(n)])


def test_walk_stays_in_the_room_and_moves_at_most_one_step_across_chunk_seams() -> None:
    world = paper_world()
    path = walk(2000, step=0.1, chunk=16)  # 125 seams
    assert world.contains(path).all()
    gaps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert gaps.max() <= 0.1 + 1e-9
    assert (gaps > 0.05).mean() > 0.95  # it keeps moving (reflections may shorten a step), never repeats a point
    assert gaps.min() > 0


def test_walk_covers_the_room_and_is_reproducible_by_seed() -> None:
    world = paper_world()
    path = walk(5000, step=0.1, seed=3)
    assert set(world.cell_of(path).tolist()) == set(range(1, world.n_cells + 1))
    np.testing.assert_array_equal(path[:100], walk(100, step=0.1, seed=3))
    assert not np.array_equal(path[:100], walk(100, step=0.1, seed=4))


def test_sensor_without_noise_reads_the_true_bearings() -> None:
    world = paper_world()
    xy = np.array([1.2, 3.4])
    reading = BearingSensor(noise_deg=0.0).read(world, xy, np.random.default_rng(0))
    assert reading is not None
    np.testing.assert_allclose(reading, world.bearings(xy))


def test_sensor_noise_has_the_requested_spread_and_unseen_landmarks_are_none() -> None:
    world = paper_world()
    rng = np.random.default_rng(1)
    sensor = BearingSensor(noise_deg=3.0, p_unseen=0.25)
    xy = np.array([1.5, 2.5])
    truth = world.bearings(xy)
    readings = [sensor.read(world, xy, rng) for _ in range(4000)]
    values = [(r[i], truth[i]) for r in readings if r is not None for i in range(4) if r[i] is not None]
    unseen = sum(v is None for r in readings if r is not None for v in r)
    residual = np.array([math.remainder(a - b, 2 * math.pi) for a, b in values])
    assert np.rad2deg(residual.std()) == pytest.approx(3.0, rel=0.1)
    assert unseen / (4 * len([r for r in readings if r is not None])) == pytest.approx(0.25, abs=0.03)
    assert all(isinstance(v, float) for v, _ in values)  # plain floats, no NaN on the wire


def test_sensor_reports_nothing_when_no_landmark_is_seen() -> None:
    world = paper_world()
    rng = np.random.default_rng(2)
    sensor = BearingSensor(noise_deg=1.0, p_unseen=0.9)
    readings = [sensor.read(world, np.array([1.0, 1.0]), rng) for _ in range(500)]
    assert any(r is None for r in readings)  # 0.9**4 = 66% of readings see nothing
    for r in readings:
        if r is not None:
            wire.Observation(robot_id="r", bearings=r)  # every emitted reading is a valid observation


@pytest.mark.parametrize("bad", [{"noise_deg": -1.0}, {"p_unseen": 1.0}, {"p_unseen": -0.1}])
def test_sensor_refuses_impossible_settings(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        BearingSensor(**bad)


def estimate(t: float | None, cell: int, x: float, y: float, version: int = 1) -> wire.Estimate:
    probs = [0.0] * 15
    probs[cell - 1] = 1.0
    return wire.Estimate(
        cell=cell, probabilities=probs, position=wire.Position(x=x, y=y), unknown=False,
        metric="naive_bayes", model_version=version, robot_id="r", t=t,
    )  # fmt: skip


def test_tracker_scores_matched_estimates_and_ignores_the_rest() -> None:
    tracker = AccuracyTracker(window=2)
    tracker.sent_observation(1.0, Truth(0.5, 0.5, 1))
    tracker.sent_observation(2.0, Truth(1.5, 0.5, 2))
    tracker.sent_observation(3.0, Truth(2.5, 0.5, 3))
    assert tracker.received(estimate(1.0, 1, 0.5, 1.5))  # hit, 1 m off
    assert tracker.received(estimate(2.0, 5, 1.5, 0.5))  # miss, 0 m off
    assert not tracker.received(estimate(2.0, 2, 1.5, 0.5))  # already scored
    assert not tracker.received(estimate(9.0, 2, 0.0, 0.0))  # never sent
    assert not tracker.received(estimate(None, 2, 0.0, 0.0))
    assert tracker.received(estimate(3.0, 5, 2.5, 0.5, version=4))  # miss
    r = tracker.report()
    assert (r.sent, r.estimates, r.hits) == (3, 3, 1)
    assert r.accuracy == pytest.approx(1 / 3)
    assert r.recent_accuracy == 0.0  # the newest two were misses
    assert r.mean_error_m == pytest.approx(1 / 3)
    assert r.model_version == 4


def test_tracker_before_any_estimate_and_its_memory_bound() -> None:
    tracker = AccuracyTracker(capacity=10)
    r = tracker.report()
    assert math.isnan(r.accuracy) and math.isnan(r.mean_error_m) and r.model_version is None
    for t in range(100):
        tracker.sent_observation(float(t), Truth(0, 0, 1))
    assert not tracker.received(estimate(0.0, 1, 0, 0))  # forgotten: only the newest 10 are remembered
    assert tracker.received(estimate(99.0, 1, 0, 0))
