"""Bearing-only triangulation: outliers, the angle wrap, poorly determined landmarks, the noise estimate."""

from __future__ import annotations

import numpy as np
import pytest

from service.core.angles import wrap
from service.core.errors import InvalidInputError
from service.core.geometric import train_geometric
from service.core.triangulation import SIGMA_FLOOR, robust_sigma, triangulate, triangulate_all
from service.core.triangulation_heading import triangulate_unknown_headings
from service.core.world import World, noisy_bearings


def sightings(landmark: np.ndarray, n: int, noise: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    p = rng.uniform((0, 0), (3, 5), size=(n, 2))
    d = landmark[None, :] - p
    return p, wrap(np.arctan2(d[:, 1], d[:, 0]) + rng.normal(0, noise, n))


def test_triangulation_shrugs_off_outliers() -> None:
    rng = np.random.default_rng(0)
    landmark = np.array([2.75, 6.75])
    p, b = sightings(landmark, 400, np.deg2rad(0.5), rng)
    bad = rng.choice(400, 60, replace=False)  # 15 % wild bearings
    b[bad] = rng.uniform(-np.pi, np.pi, bad.size)
    fit = triangulate(p, b)
    assert fit.why is None and np.hypot(*(fit.position - landmark)) < 0.01
    assert fit.inliers <= 400 - 50 and fit.inliers >= 400 - 70
    assert robust_sigma(fit.residuals) == pytest.approx(np.deg2rad(0.5), rel=0.15)
    # plain least squares on the same data is pulled off by centimetres to decimetres
    n = np.column_stack((-np.sin(b), np.cos(b)))
    plain = np.linalg.solve(n.T @ n, n.T @ np.sum(n * p, axis=1))
    assert np.hypot(*(plain - landmark)) > 5 * np.hypot(*(fit.position - landmark))


def test_triangulation_across_the_wrap() -> None:
    rng = np.random.default_rng(1)
    landmark = np.array([-4.0, 2.5])  # due west of the room: bearings straddle +-pi
    p, b = sightings(landmark, 200, np.deg2rad(1.0), rng)
    assert (b > 3.0).any() and (b < -3.0).any()
    fit = triangulate(p, b)
    assert fit.why is None and np.hypot(*(fit.position - landmark)) < 0.05
    assert np.abs(fit.residuals).max() < np.deg2rad(5)


def test_poorly_determined_landmarks_are_reported_not_trusted() -> None:
    rng = np.random.default_rng(2)
    lm = np.array([[0.25, -1.75], [2.75, -1.75], [1.5, 400.0], [2.75, 6.75]])
    world = World(3.0, 5.0, 5, 3, lm)
    xy, _ = world.lattice_positions(4)
    X = noisy_bearings(world, xy, np.deg2rad(0.5), rng)
    X[3:, 3] = np.nan  # landmark 4 seen from 3 places only... and along one line
    X[:3, 3] = np.arctan2(lm[3, 1] - xy[:3, 1], lm[3, 0] - xy[:3, 0])
    xy3 = xy.copy()
    tri = triangulate_all(X, xy3)
    assert tri.usable.tolist() == [True, True, False, False]
    assert "uncertain" in (tri.why[2] or "") or "one way" in (tri.why[2] or "")  # 400 m away: sight lines parallel
    assert tri.why[3] is not None
    training = train_geometric(X, xy3, world)
    entries = training.report["landmarks"]
    assert [e["determined"] for e in entries] == [True, True, False, False]
    assert entries[2]["why"] and entries[3]["why"]
    # the measure still answers from the two trusted ones
    answer = training.model.locate(world.bearings(np.array([1.2, 2.2])))
    assert answer.seen[0] == 2 and np.hypot(*(answer.position[0] - (1.2, 2.2))) < 0.05


def test_too_few_sightings() -> None:
    fit = triangulate(np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([0.5, 1.0]))
    assert fit.why is not None and "2 places" in fit.why and np.isnan(fit.position).all()


def test_noise_free_survey_is_exact_and_sigma_floored(paper: World) -> None:
    xy, _ = paper.lattice_positions(4)
    tri = triangulate_all(paper.bearings(xy), xy)
    np.testing.assert_allclose(tri.landmarks, paper.landmarks, atol=1e-9)
    assert tri.sigma == SIGMA_FLOOR and tri.usable.all()


def test_robot_frame_survey_with_headings(paper: World) -> None:
    rng = np.random.default_rng(6)
    xy, _ = paper.lattice_positions(6)
    X = noisy_bearings(paper, xy, np.deg2rad(0.5), rng)
    h = rng.uniform(-np.pi, np.pi, len(X))
    world_frame = train_geometric(X, xy, paper).model
    robot = train_geometric(wrap(X - h[:, None]), xy, paper, frame="robot", headings=h).model
    np.testing.assert_allclose(robot.landmarks, world_frame.landmarks, atol=1e-9)
    for kwargs, field in (
        ({"frame": "robot", "headings": h[:-1]}, "heading"),
        ({"frame": "robot", "headings": np.where(np.arange(len(h)) == 4, 9.0, h)}, "heading.4"),
        ({"headings": h}, "heading"),
        ({"frame": "camera"}, "frame"),
    ):
        with pytest.raises(InvalidInputError) as err:
            train_geometric(X, xy, paper, **kwargs)  # type: ignore[arg-type]
        assert err.value.field == field
    with pytest.raises(InvalidInputError) as err:
        train_geometric(X, xy[:-1], paper)
    assert err.value.field == "positions"


def test_robot_frame_survey_without_headings_learns_landmarks_and_headings(paper: World) -> None:
    rng = np.random.default_rng(9)
    xy, _ = paper.lattice_positions(6)
    X = noisy_bearings(paper, xy, np.deg2rad(0.5), rng)
    h = rng.uniform(-np.pi, np.pi, len(X))
    R = wrap(X - h[:, None])
    tri, found = triangulate_unknown_headings(R, xy)
    assert tri.usable.all() and np.sqrt(np.mean(np.sum((tri.landmarks - paper.landmarks) ** 2, axis=1))) < 0.03
    assert np.sqrt(np.mean(wrap(found - h) ** 2)) < np.deg2rad(0.5)
    assert tri.sigma == pytest.approx(np.deg2rad(0.5), rel=0.1)  # corrected for the heading fitted to each row
    model = train_geometric(R, xy, paper, frame="robot").model
    np.testing.assert_allclose(model.landmarks, tri.landmarks)
