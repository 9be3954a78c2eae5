"""The parts of structure from unlabelled bearings: the linear starts, the bundle adjustment, the walk model, the frame.

Each is checked against the truth it should recover: noise-free data must give the
true map up to the similarity bearings cannot see (to ~1e-6), noisy data a map and
a noise level within the stated tolerance, and the refusals must name the field.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.core.angles import wrap
from service.core.bearing_frames import to_robot
from service.core.errors import InvalidInputError
from service.core.site import load_site_file
from service.core.unlabelled_bundle import adjust
from service.core.unlabelled_frame import Similarity, fit_to_points, fit_to_room
from service.core.unlabelled_linear import linear_world_start
from service.core.unlabelled_path import fit_walk
from service.core.unlabelled_robot import robot_poses, robot_start
from service.core.walk import random_walk
from service.core.world import World, noisy_bearings, paper_world

WORLD = paper_world()
LAB = load_site_file("service/core/sites/lab.json").world


def aligned_error(mine: np.ndarray, truth: np.ndarray, *, rotate: bool) -> float:
    """RMS distance after the best similarity (scale, translation, rotation when ``rotate``)."""
    sim = fit_to_points(mine, truth, rotate=rotate, source="truth")
    return math.sqrt(float(np.nanmean(np.sum((sim.apply(mine) - truth) ** 2, axis=1))))


def walk_bearings(world: World, n: int, noise_deg: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    P = random_walk(world, n, 0.1, rng)
    return P, noisy_bearings(world, P, math.radians(noise_deg), rng)


def test_linear_start_is_exact_without_noise_and_sees_the_half_turn() -> None:
    P, X = walk_bearings(WORLD, 300, 0.0, seed=1)
    X[::7, 2] = np.nan  # unseen landmarks drop out
    start = linear_world_start(X)
    assert aligned_error(start.landmarks, WORLD.landmarks, rotate=False) < 1e-8
    assert aligned_error(start.positions, P, rotate=False) < 1e-8
    # no rotation fitted: a half-turned solution (l -> -l) would need a negative scale
    assert fit_to_points(start.landmarks, WORLD.landmarks, rotate=False, source="t").scale > 0
    assert start.eigenvalues[0] < 1e-9 * start.eigenvalues[1]


def test_linear_start_refuses_too_few_landmarks() -> None:
    _, X = walk_bearings(WORLD, 100, 0.0, seed=2)
    X[:, 2:] = np.nan
    with pytest.raises(InvalidInputError) as err:
        linear_world_start(X)
    assert err.value.field == "bearings"


def test_robot_start_is_exact_without_noise() -> None:
    P, X = walk_bearings(LAB, 400, 0.0, seed=3)
    headings = np.random.default_rng(4).uniform(-np.pi, np.pi, len(P))
    start = robot_start(to_robot(X, headings))
    sim = fit_to_points(start.landmarks, LAB.landmarks, rotate=True, source="truth")
    assert aligned_error(start.landmarks, LAB.landmarks, rotate=True) < 1e-6
    assert np.abs(wrap(start.headings + sim.rotation - headings)).max() < 1e-6
    P2, _ = robot_poses(to_robot(X, headings), start.landmarks)
    assert np.nanmax(np.abs(sim.apply(P2) - P)) < 1e-6


def test_robot_start_refuses_three_landmarks() -> None:
    _, X = walk_bearings(WORLD, 100, 0.0, seed=2)
    with pytest.raises(InvalidInputError) as err:
        robot_start(X[:, :3])
    assert err.value.field == "bearings"


def test_bundle_refines_the_shape_and_measures_the_noise() -> None:
    P, X = walk_bearings(WORLD, 2000, 2.0, seed=5)
    start = linear_world_start(X)
    b = adjust(X, start.landmarks, start.positions)
    # studentized residuals: the noise estimate is the camera's, not the residuals' (which the poses shrink)
    assert 1.8 < math.degrees(b.sigma) < 2.2
    assert math.degrees(float(np.nanstd(b.residuals))) < 1.6
    assert aligned_error(b.landmarks, WORLD.landmarks, rotate=False) < 0.03
    assert aligned_error(b.positions, P, rotate=False) < 0.25
    assert b.information.shape == (8, 8) and np.all(np.isfinite(b.row_covariances[0]))


def test_bundle_ignores_gross_outliers() -> None:
    _, X = walk_bearings(WORLD, 1500, 1.0, seed=6)
    clean = adjust(X, *_start(X))
    dirty = X.copy()
    rng = np.random.default_rng(7)
    rows = rng.choice(len(X), 30, replace=False)
    dirty[rows, 1] = wrap(dirty[rows, 1] + rng.uniform(1.0, 2.5, rows.size))  # a wrong landmark, 60-140 deg off
    robust = adjust(dirty, *_start(dirty))
    assert aligned_error(robust.landmarks, clean.landmarks, rotate=False) < 0.02
    # most wrong bearings stop counting; a row's pose may absorb one (2 spare degrees of freedom per row)
    assert np.mean(robust.weights[rows, 1] < 0.1) > 0.6


def _start(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = linear_world_start(X)
    return s.landmarks, s.positions


def test_walk_model_finds_the_step_where_the_fitted_steps_do_not() -> None:
    rng = np.random.default_rng(8)
    P = random_walk(WORLD, 3000, 0.1, rng)
    kappa = 0.37  # map units per metre
    C = np.tile(np.diag([0.15**2, 0.25**2]) * kappa**2, (len(P), 1, 1))
    Y = kappa * P + rng.normal(0.0, 1.0, P.shape) * np.sqrt(np.diagonal(C, axis1=1, axis2=2))
    fit = fit_walk(Y, C, np.zeros(len(P), dtype=np.int64))
    assert abs(fit.step / (0.1 * kappa) - 1.0) < 0.05
    naive = float(np.median(np.hypot(*np.diff(Y, axis=0).T))) / kappa
    assert naive > 0.2  # the noisy positions' steps are more than twice the true 0.1 m
    smoothed = np.sqrt(np.mean(np.sum((fit.positions / kappa - P) ** 2, axis=1)))
    assert smoothed < 0.5 * np.sqrt(0.15**2 + 0.25**2)
    # a stream whose first rows are not observed (or left out as too loose) still fits; they get no position
    Y[:5] = np.nan
    C[1500:1505] *= 100.0
    gappy = fit_walk(Y, C, np.r_[np.zeros(1500), np.ones(1500)].astype(np.int64))
    assert np.isnan(gappy.positions[:5]).all() and np.isnan(gappy.positions[1500:1505]).all()
    assert np.isfinite(gappy.positions[5:1500]).all() and abs(gappy.step / (0.1 * kappa) - 1.0) < 0.05


def test_fit_to_points_recovers_a_similarity() -> None:
    rng = np.random.default_rng(9)
    a = rng.normal(size=(6, 2))
    truth = Similarity(2.5, 0.7, np.array([1.0, -3.0]), "t")
    b = truth.apply(a)
    got = fit_to_points(a, b, rotate=True, source="t")
    assert got.scale == pytest.approx(2.5) and got.rotation == pytest.approx(0.7)
    np.testing.assert_allclose(got.translation, [1.0, -3.0], atol=1e-12)
    fixed = fit_to_points(a, Similarity(1.5, 0.0, np.zeros(2), "t").apply(a), rotate=False, scale=1.5, source="t")
    np.testing.assert_allclose(fixed.translation, 0.0, atol=1e-12)
    with pytest.raises(InvalidInputError):
        fit_to_points(a[:1], b[:1], rotate=False, source="t")


def test_fit_to_room_from_points_spread_over_it() -> None:
    rng = np.random.default_rng(10)
    room = rng.uniform((0.0, 0.0), (3.0, 5.0), size=(4000, 2))
    truth = Similarity(0.2, 0.0, np.array([0.4, -0.1]), "t")  # room = 0.2 * map + t
    sd = 0.15
    seen = room + rng.normal(0.0, sd, room.shape)
    Y = (seen - truth.translation) / truth.scale
    C = np.tile(np.eye(2) * (sd / truth.scale) ** 2, (len(Y), 1, 1))
    got = fit_to_room(Y, C, 3.0, 5.0)
    assert got.scale == pytest.approx(0.2, rel=0.02)
    corners = (np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 5.0], [3.0, 5.0]]) - truth.translation) / truth.scale
    assert np.abs(got.apply(corners) - truth.apply(corners)).max() < 0.05  # metres, anywhere in the room
    assert got.noise_factor == pytest.approx(1.0, rel=0.3)
    # the hull would be too wide: the walls' blur is the noise, not the room
    hull = 0.5 * (3.0 / np.ptp(Y[:, 0]) + 5.0 / np.ptp(Y[:, 1]))
    assert hull < 0.9 * 0.2
    turned = fit_to_room(Y @ np.array([[0.0, 1.0], [-1.0, 0.0]]), C, 3.0, 5.0, rotate=True)
    assert turned.ambiguous
    assert abs(abs(float(wrap(turned.rotation))) - math.pi / 2) < 0.05  # a quarter-turn back, or its half-turn
