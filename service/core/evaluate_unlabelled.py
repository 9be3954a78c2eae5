"""The geometric measure learned without labels against the one surveyed on a lattice, on random walks.

Per seed, on the draws of :func:`service.core.evaluate.draw_seed` (the paper's
lattice survey and uniform test points, as ``bearloc evaluate --geometric``
draws them, so the surveyed figures are that command's), then, from the same
generator:

* **the walks**: one reflecting random walk of ``n`` steps of ``step`` metres
  (:func:`service.core.walk.random_walk`, heading turning 0.5 rad per step), in
  time order; or, with ``shuffle``, ``robots`` walks of ``n / robots`` steps
  interleaved in random order with no time order at all.  Bearings with the same
  noise.  Robot frame: each row seen from the robot's heading, the way it walks
  (the simulated robots' convention); the test points and the survey get uniform
  random headings (:func:`service.core.evaluate_geometric.draw_headings`);
* **unlabelled**: :func:`service.core.unlabelled.train_unlabelled` on the walks
  alone, the step length given, the site's frame from the room's extent, and
  once more from the site document's landmark x/y (``frame_from="landmarks"``);
* **surveyed**: :func:`service.core.geometric.train_geometric` on the lattice
  survey (robot frame: its headings known);
* on the uniform test points, each model's cell accuracy and position RMSE
  (:func:`service.core.evaluate_geometric.cell_accuracy`, :func:`~service.core.evaluate_geometric.answer_errors`);
  for the unlabelled model also the landmarks' RMS error in the room, their RMS
  error after removing the similarity the method cannot see (translation and
  scale; robot frame also rotation), the path's RMSE after the same, the scale's
  error, and the training time.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .angles import wrap
from .bearing_frames import Frame, check_frame, to_robot
from .errors import InvalidInputError
from .evaluate import ExperimentConfig, draw_seed
from .evaluate_geometric import answer_errors, cell_accuracy, draw_headings
from .geometric import GeometricModel, train_geometric
from .unlabelled import train_unlabelled
from .unlabelled_frame import fit_to_points
from .walk import random_walk
from .world import World, noisy_bearings

#: the frame sources the experiment measures, in order
WAYS: tuple[str, ...] = ("room", "landmarks")


@dataclass(frozen=True)
class UnlabelledConfig:
    """One run.

    Attributes:
        n: observations of the walks (all robots together).
        step: metres per step.
        noise_deg: bearing noise std, degrees (walks, survey and test points).
        seeds: one repetition per seed.
        frame: ``"world"`` or ``"robot"`` bearings.
        shuffle: ``robots`` interleaved walks in random order, no time order (else one walk in time order).
        robots: walks when shuffled.
        per_side, per_cell: the survey's lattice per cell and the test points per cell (as ``bearloc evaluate``).
        turn_std: the walk's heading change per step, radians.
    """

    n: int = 5000
    step: float = 0.1
    noise_deg: float = 2.0
    seeds: tuple[int, ...] = (0, 1, 2)
    frame: Frame = "world"
    shuffle: bool = False
    robots: int = 4
    per_side: int = 16
    per_cell: int = 250
    turn_std: float = 0.5

    def __post_init__(self) -> None:
        if self.n < 50 or self.robots < 1 or self.n < 50 * self.robots:
            raise InvalidInputError("n must be at least 50 per robot", field="n")
        if not (math.isfinite(self.step) and self.step > 0):
            raise InvalidInputError("step must be a positive number of metres", field="step")
        if not self.seeds:
            raise InvalidInputError("at least one seed is needed", field="seeds")
        check_frame(self.frame)


@dataclass(frozen=True)
class WayResult:
    """The unlabelled model's figures over the seeds, for one way of fixing the frame (means, and per seed).

    Attributes:
        accuracy: cell accuracy on the test points, percent, per seed.
        position_rmse: position RMSE on the test points, metres, per seed.
        landmark_rmse: RMS distance of the learned landmarks from the true ones, in the room, metres, per seed.
        shape_rmse: the same after removing the similarity the method cannot see, per seed.
        path_rmse: RMSE of the learned path after removing that similarity, metres, per seed.
        scale_error: the frame's scale over the true one, minus 1, per seed.
        seconds: training time, per seed.
        unknown_rate: share of test points answered unknown, per seed.
        turned: seeds whose map came out turned by a half-turn (robot frame, room extent only: a rectangle looks
            the same after one).
    """

    accuracy: tuple[float, ...]
    position_rmse: tuple[float, ...]
    landmark_rmse: tuple[float, ...]
    shape_rmse: tuple[float, ...]
    path_rmse: tuple[float, ...]
    scale_error: tuple[float, ...]
    seconds: tuple[float, ...]
    unknown_rate: tuple[float, ...]
    turned: int


@dataclass(frozen=True)
class UnlabelledExperiment:
    """Results: per way of fixing the frame (:data:`WAYS`, where it could be fixed) and the surveyed model's."""

    ways: dict[str, WayResult]
    surveyed_accuracy: tuple[float, ...]
    surveyed_rmse: tuple[float, ...]
    failures: dict[str, list[str]]


def walk_rows(
    world: World, config: UnlabelledConfig, rng: np.random.Generator
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64], NDArray[np.bool_]]:
    """``(positions (n, 2), headings (n,), segments (n,), ordered (1,))``: the walks of the module docs (headings
    the way each robot walks, radians; shuffled walks as one stream with no time order)."""
    k = config.robots if config.shuffle else 1
    sizes = [config.n // k + (1 if r < config.n % k else 0) for r in range(k)]
    paths, headings = [], []
    for size in sizes:
        P = random_walk(world, size, config.step, rng, turn_std=config.turn_std)
        d = np.diff(P, axis=0)
        h = np.arctan2(d[:, 1], d[:, 0])
        paths.append(P)
        headings.append(np.r_[h, h[-1:]])
    P, H = np.vstack(paths), np.concatenate(headings)
    if config.shuffle:
        order = rng.permutation(P.shape[0])
        P, H = P[order], H[order]
    return P, H, np.zeros(P.shape[0], dtype=np.int64), np.array([not config.shuffle])


def _score(
    model: GeometricModel, X: NDArray[np.float64], frame: str, xy: NDArray[np.float64], cells: NDArray[np.int64]
) -> tuple[float, float, float]:
    """``(accuracy %, position RMSE m, unknown share)`` of ``model`` on test bearings ``X`` at ``xy``."""
    answer = model.locate(X, frame)
    accuracy, _ = cell_accuracy(answer.cell, cells, model.n_cells)
    return accuracy, math.sqrt(float(np.mean(answer_errors(answer.position, xy)))), float(np.mean(answer.unknown))


def _aligned_rmse(mine: NDArray[np.float64], truth: NDArray[np.float64], robot: bool) -> float:
    """RMS distance of points ``mine`` from ``truth`` ``(n, 2)`` after the least-squares similarity (rows with NaN
    left out)."""
    sim = fit_to_points(mine, truth, rotate=robot, source="truth")
    err = np.sum((sim.apply(mine) - truth) ** 2, axis=1)
    return math.sqrt(float(np.nanmean(err)))


def run_unlabelled_experiment(world: World, config: UnlabelledConfig) -> UnlabelledExperiment:
    """The experiment of the module docs on ``world`` (every landmark placed)."""
    robot = config.frame == "robot"
    noise = math.radians(config.noise_deg)
    base = ExperimentConfig(
        per_side=config.per_side, per_cell=config.per_cell, seeds=config.seeds, noise_deg=config.noise_deg
    )
    tallies: dict[str, dict[str, list[float]]] = {way: {} for way in WAYS}
    turned = dict.fromkeys(WAYS, 0)
    failures: dict[str, list[str]] = {way: [] for way in WAYS}
    surveyed_acc, surveyed_rmse = [], []
    for seed in config.seeds:
        rng = np.random.default_rng(seed)
        d = draw_seed(world, base, rng)
        X_train, X_test = d.X_train, d.X_test
        headings_train = None
        if robot:
            headings_train, headings_test = draw_headings(rng, X_train.shape[0], X_test.shape[0])
            X_train, X_test = to_robot(X_train, headings_train), to_robot(X_test, headings_test)
        P, H, segments, ordered = walk_rows(world, config, rng)
        X = noisy_bearings(world, P, noise, rng)
        if robot:
            X = to_robot(X, H)
        surveyed = train_geometric(X_train, d.train_xy, world, frame=config.frame, headings=headings_train).model
        acc, rmse, _ = _score(surveyed, X_test, config.frame, d.test_xy, d.test_cells)
        surveyed_acc.append(acc)
        surveyed_rmse.append(rmse)
        for way in WAYS:
            started = time.perf_counter()
            try:
                fit = train_unlabelled(
                    X, world, frame=config.frame, segments=segments, ordered=ordered, step=config.step, frame_from=way
                )
            except InvalidInputError as exc:
                failures[way].append(f"seed {seed}: {exc.message}")
                continue
            seconds = time.perf_counter() - started
            acc, rmse, unknown = _score(fit.model, X_test, config.frame, d.test_xy, d.test_cells)
            lm = fit.model.landmarks
            truth_scale = fit_to_points(fit.bundle.landmarks, world.landmarks, rotate=robot, source="truth")
            t = tallies[way]
            for name, value in (
                ("accuracy", acc),
                ("position_rmse", rmse),
                ("landmark_rmse", math.sqrt(float(np.nanmean(np.sum((lm - world.landmarks) ** 2, axis=1))))),
                ("shape_rmse", _aligned_rmse(lm, world.landmarks, robot)),
                ("path_rmse", _aligned_rmse(fit.positions, P, robot)),
                ("scale_error", fit.similarity.scale / truth_scale.scale - 1.0),
                ("seconds", seconds),
                ("unknown_rate", unknown),
            ):
                t.setdefault(name, []).append(value)
            if robot and abs(wrap(fit.similarity.rotation - truth_scale.rotation)) > math.pi / 2:
                turned[way] += 1
    ways = {
        way: WayResult(**{k: tuple(v) for k, v in tallies[way].items()}, turned=turned[way])
        for way in WAYS
        if tallies[way]
    }
    return UnlabelledExperiment(ways, tuple(surveyed_acc), tuple(surveyed_rmse), failures)
