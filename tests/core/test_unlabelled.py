"""The geometric measure learned without labels, end to end: train_unlabelled, its report and frames, the experiment.

Small walks (1,500-2,000 rows) so the file runs in seconds; the issue's figures
(5,000 rows, 2 degrees) come from ``bearloc evaluate-unlabelled`` (docs/science.md).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from service.cli import main
from service.core.bearing_frames import to_robot
from service.core.errors import InvalidInputError
from service.core.evaluate_unlabelled import UnlabelledConfig, run_unlabelled_experiment, walk_rows
from service.core.geometric import GeometricModel
from service.core.site import load_site_file
from service.core.unlabelled import train_unlabelled
from service.core.walk import random_walk
from service.core.world import noisy_bearings, paper_world

WORLD = paper_world()
LAB = load_site_file("service/core/sites/lab.json").world


@pytest.fixture(scope="module")
def walk() -> tuple[np.ndarray, np.ndarray]:
    """``(positions, bearings)`` of one 2,000-step walk of 0.1 m at 1 degree."""
    rng = np.random.default_rng(11)
    P = random_walk(WORLD, 2000, 0.1, rng)
    return P, noisy_bearings(WORLD, P, math.radians(1.0), rng)


def test_learns_the_landmarks_from_a_walk_with_the_step_and_the_room(walk: tuple[np.ndarray, np.ndarray]) -> None:
    P, X = walk
    fit = train_unlabelled(X, WORLD, ordered=[True], step=0.1, frame_from="room")
    report = fit.report
    assert report["learned_without_labels"] is True and report["frame_from"] == "room+step"
    assert isinstance(fit.model, GeometricModel) and fit.model.usable.all()
    assert np.sqrt(np.mean(np.sum((fit.model.landmarks - WORLD.landmarks) ** 2, axis=1))) < 0.06
    assert abs(math.degrees(fit.model.sigma) - 1.0) < 0.1
    assert abs(fit.similarity.scale / fit.scale_from_step - 1) < 1e-12  # the step fixed the scale
    assert np.sqrt(np.nanmean(np.sum((fit.positions - P) ** 2, axis=1))) < 0.1  # the smoothed walk, in the room
    stds = [lm["std_major_m"] for lm in report["landmarks"]]
    assert all(0 < s < 0.03 for s in stds) and report["walk"]["rho"] > 0.5
    assert report["n_ordered_streams"] == 1 and report["landmark_rms_error_m"] is not None
    json.dumps(report)  # JSON-able
    # the same answers as a surveyed model: cells, positions, covariances, unknown
    answer = fit.model.locate(WORLD.bearings([[1.5, 2.5], [0.5, 4.5]]))
    assert answer.cell.tolist() == [8, 13]
    assert np.abs(answer.position - [[1.5, 2.5], [0.5, 4.5]]).max() < 0.05
    assert not answer.unknown.any() and np.all(np.isfinite(answer.covariance))
    assert fit.model.locate([1.0, 1.0, 1.0, 1.0]).unknown[0]


def test_frame_from_the_site_landmarks_and_from_labels(walk: tuple[np.ndarray, np.ndarray]) -> None:
    P, X = walk
    by_site = train_unlabelled(X, WORLD, frame_from="landmarks")
    assert by_site.report["frame_from"] == "landmarks"
    assert by_site.report["landmark_rms_error_m"] < 0.01  # only the map's shape is left to be wrong
    labels = np.full_like(P, np.nan)
    labels[[10, 900, 1700]] = P[[10, 900, 1700]]
    by_labels = train_unlabelled(X, WORLD.with_landmarks(np.full((4, 2), np.nan)), labels=labels)
    assert by_labels.report["frame_from"] == "labels"  # auto: labels first
    assert np.sqrt(np.mean(np.sum((by_labels.model.landmarks - WORLD.landmarks) ** 2, axis=1))) < 0.25
    with pytest.raises(InvalidInputError) as err:
        train_unlabelled(X, WORLD.with_landmarks(np.full((4, 2), np.nan)), frame_from="landmarks")
    assert err.value.field == "frame_from"


def test_unordered_rows_need_no_time_order(walk: tuple[np.ndarray, np.ndarray]) -> None:
    _, X = walk
    order = np.random.default_rng(3).permutation(len(X))
    fit = train_unlabelled(X[order], WORLD, step=0.1, frame_from="room")
    assert fit.report["frame_from"] == "room" and fit.walk is None  # no time order: the step cannot say
    assert np.sqrt(np.mean(np.sum((fit.model.landmarks - WORLD.landmarks) ** 2, axis=1))) < 0.12


def test_robot_frame_learns_the_headings_too() -> None:
    rng = np.random.default_rng(12)
    P = random_walk(LAB, 1500, 0.1, rng)
    X = noisy_bearings(LAB, P, math.radians(0.5), rng)
    h = rng.uniform(-np.pi, np.pi, len(P))
    fit = train_unlabelled(to_robot(X, h), LAB, frame="robot", frame_from="landmarks")
    assert fit.report["frame"] == "robot" and fit.report["headings"] == "learned"
    assert fit.report["landmark_rms_error_m"] < 0.01
    q = np.array([[3.0, 2.0]])
    answer = fit.model.locate(to_robot(LAB.bearings(q), np.array([0.4])), "robot")
    assert np.abs(answer.position - q).max() < 0.01 and abs(answer.heading[0] - 0.4) < 0.005


def test_refusals_name_the_field(walk: tuple[np.ndarray, np.ndarray]) -> None:
    _, X = walk
    with pytest.raises(InvalidInputError) as err:
        train_unlabelled(X[:, :3], WORLD)
    assert err.value.field == "bearings"
    with pytest.raises(InvalidInputError) as err:
        train_unlabelled(X, WORLD, step=-1.0)
    assert err.value.field == "step"
    with pytest.raises(InvalidInputError) as err:
        train_unlabelled(X, WORLD, frame_from="compass")
    assert err.value.field == "frame_from"


def test_shuffled_walks_interleave_robots_without_order() -> None:
    config = UnlabelledConfig(n=400, shuffle=True, robots=4, seeds=(0,))
    P, H, segments, ordered = walk_rows(WORLD, config, np.random.default_rng(0))
    assert P.shape == (400, 2) and H.shape == (400,) and not ordered.any() and (segments == 0).all()
    steps = np.hypot(*np.diff(P, axis=0).T)
    assert np.median(steps) > 0.5  # consecutive rows are not one step apart


def test_experiment_and_command(capsys: pytest.CaptureFixture[str]) -> None:
    config = UnlabelledConfig(n=1500, seeds=(0,), per_cell=20, per_side=6, noise_deg=1.0)
    result = run_unlabelled_experiment(WORLD, config)
    assert set(result.ways) == {"room", "landmarks"} and not any(result.failures.values())
    room = result.ways["room"]
    assert abs(room.accuracy[0] - result.surveyed_accuracy[0]) < 10 and room.seconds[0] < 30
    assert (
        main(["evaluate-unlabelled", "--n", "1500", "--seeds", "1", "--per-cell", "20", "--per-side", "6", "--json"])
        == 0
    )
    doc = json.loads(capsys.readouterr().out)
    assert set(doc["unlabelled"]) >= {"accuracy", "position_rmse_m", "landmark_rmse_m", "seconds"}
    assert set(doc["surveyed"]) == {"accuracy", "position_rmse_m"} and "unlabelled_site_landmarks" in doc
    assert main(["evaluate-unlabelled", "--n", "1500", "--seeds", "1", "--per-cell", "20", "--per-side", "6"]) == 0
    assert "surveyed on a lattice" in capsys.readouterr().out
    with pytest.raises(SystemExit) as stop:
        main(["evaluate-unlabelled", "--step", "0"])
    assert stop.value.code == 2
