"""Robot-frame bearings: round trips, heading-invariant features, the pose with its heading, the limits and the
evaluate command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from service.cli import main
from service.core.angles import wrap
from service.core.bearing_frames import (
    check_frame,
    check_headings,
    choose_reference,
    heading_invariant,
    invariant_rows,
    to_robot,
    to_world,
    wrap_heading,
)
from service.core.errors import InvalidInputError
from service.core.evaluate import ExperimentConfig
from service.core.evaluate_geometric import run_geometric_experiment
from service.core.geometric import GeometricModel
from service.core.limits import bayes_cells, crb, crb_rmse, exact_posterior
from service.core.world import World, noisy_bearings


def test_frames_round_trip_and_features_ignore_the_heading(paper: World) -> None:
    rng = np.random.default_rng(0)
    xy, _ = paper.random_positions(4, rng)
    X = noisy_bearings(paper, xy, 0.01, rng, p_unseen=0.2)
    h = rng.uniform(-np.pi, np.pi, len(X))
    R = to_robot(X, h)
    back = to_world(R, h)
    np.testing.assert_array_equal(np.isnan(back), np.isnan(X))
    np.testing.assert_allclose(np.nan_to_num(wrap(back - X)), 0.0, atol=1e-12)
    ref = choose_reference(X)
    F, G = heading_invariant(X, ref), heading_invariant(R, ref)
    np.testing.assert_array_equal(np.isnan(F), np.isnan(G))
    np.testing.assert_allclose(np.nan_to_num(wrap(F - G)), 0.0, atol=1e-12)
    assert F.shape == (len(X), 3)
    no_ref = np.isnan(X[:, ref])
    assert np.isnan(F[no_ref]).all() and not invariant_rows(F)[no_ref].any()
    assert wrap_heading(np.pi) == np.pi and wrap_heading(-np.pi) == np.pi


def test_bad_frames_and_headings_are_refused_with_the_field() -> None:
    assert check_frame("robot") == "robot"
    with pytest.raises(InvalidInputError) as err:
        check_frame("North")
    assert err.value.field == "frame"
    for bad, field in (([np.nan], "heading"), ([1.0, 20.0], "heading.1"), (["x"], "heading")):
        with pytest.raises(InvalidInputError) as err:
            check_headings(bad, len(bad))
        assert err.value.field == field


def test_robot_frame_pose_round_trip(paper: World) -> None:
    L = paper.n_landmarks
    model = GeometricModel(paper.landmarks, np.zeros((L, 2, 2)), np.ones(L, dtype=bool), 0.01, 3.0, 5.0, 5, 3)
    rng = np.random.default_rng(1)
    xy, _ = paper.random_positions(4, rng)
    h = rng.uniform(-np.pi, np.pi, len(xy))
    h[0] = np.pi  # answered as +pi, not -pi
    answer = model.locate(to_robot(paper.bearings(xy), h), "robot")
    np.testing.assert_allclose(answer.position, xy, atol=1e-8)
    np.testing.assert_allclose(wrap(answer.heading - h), 0.0, atol=1e-8)
    assert answer.heading[0] == pytest.approx(np.pi) and (answer.heading > -np.pi).all()
    assert (answer.heading_std > 0).all() and not answer.unknown.any()
    np.testing.assert_array_equal(answer.cell, paper.cell_of(xy))
    np.testing.assert_allclose(answer.covariance, crb(paper.landmarks, xy, 0.01, "robot")[:, :2, :2], rtol=1e-6)
    # 3 seen: exactly determined (no residual degree of freedom); 2 seen: too few
    b = to_robot(paper.bearings(xy[:1]), h[:1])
    b[0, 1] = np.nan
    three = model.locate(b, "robot")
    assert three.dof[0] == 0 and not three.unknown[0] and np.hypot(*(three.position[0] - xy[0])) < 1e-8
    b[0, 2] = np.nan
    assert model.locate(b, "robot").reason[0] == 2


def test_crb_and_bayes_limit(paper: World) -> None:
    xy = np.array([[1.5, 2.5], [0.4, 0.3]])
    world_bound = crb(paper.landmarks, xy, 0.01)
    robot_bound = crb(paper.landmarks, xy, 0.01, "robot")
    # not knowing the heading never helps
    assert (np.trace(robot_bound[:, :2, :2], axis1=1, axis2=2) >= np.trace(world_bound, axis1=1, axis2=2)).all()
    pos, heading = crb_rmse(paper.landmarks, xy, 0.01, "robot")
    assert heading is not None and pos > 0
    assert crb_rmse(paper.landmarks, xy, 0.0) == (0.0, None)
    rng = np.random.default_rng(2)
    txy, cells = paper.random_positions(10, rng)
    X = noisy_bearings(paper, txy, np.deg2rad(1.0), rng)
    P = exact_posterior(paper, X, np.deg2rad(1.0))
    np.testing.assert_allclose(P.sum(axis=1), 1.0)
    np.testing.assert_allclose(P, exact_posterior(paper, X, np.deg2rad(1.0), nodes=40), atol=1e-5)
    assert np.mean(bayes_cells(paper, X, np.deg2rad(1.0)) == cells) > 0.8
    np.testing.assert_array_equal(bayes_cells(paper, paper.bearings(txy), 0.0), cells)


def test_geometric_experiment_reaches_the_limits(paper: World) -> None:
    config = ExperimentConfig(per_side=8, per_cell=40, seeds=(0,), noise_deg=1.0)
    world = run_geometric_experiment(paper, config)
    assert abs(world.measures["geometric"].mean - world.bayes.mean) < 2.0
    assert world.position_rmse["geometric"] < 1.15 * world.crb_rmse
    assert world.position_rmse["mahalanobis"] > 2 * world.position_rmse["geometric"]
    robot = run_geometric_experiment(paper, config, "robot")
    assert abs(robot.measures["geometric"].mean - robot.bayes.mean) < 2.0
    assert robot.position_rmse["geometric"] < 1.15 * robot.crb_rmse and robot.crb_rmse > world.crb_rmse
    assert robot.heading_rmse is not None and robot.crb_heading is not None
    assert robot.heading_rmse < 1.2 * robot.crb_heading
    assert robot.measures["mahalanobis"].mean > 80.0  # the cell measures answer from heading-invariant features


def test_evaluate_command_geometric_rows_and_json(capsys: pytest.CaptureFixture[str]) -> None:
    small = ["--seeds", "1", "--per-side", "6", "--per-cell", "20", "--noise-deg", "0.5"]
    assert main(["evaluate", *small, "--geometric"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].endswith("world frame")
    rows = {line.split()[0] for line in lines[3:] if line.strip()}
    assert {"euclidean", "naive_bayes", "mahalanobis", "geometric", "bayes", "crb", "learned"} <= rows
    assert main(["evaluate", *small, "--frame", "robot", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["frame"] == "robot"
    for metric in ("euclidean", "naive_bayes", "mahalanobis", "geometric"):
        assert {"mean", "std", "position_rmse_m"} <= set(doc[metric])
    assert {"mean", "std"} <= set(doc["bayes_limit"]) and doc["crb_rmse_m"] > 0 and doc["crb_heading_rad"] > 0
    assert doc["geometric"]["position_rmse_m"] < 0.3
    with pytest.raises(SystemExit) as usage:
        main(["evaluate", "--frame", "camera"])
    assert usage.value.code == 2
