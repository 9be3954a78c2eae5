"""The paper's experiment with the geometric measure, position errors and the limits of the true geometry.

Per seed, on the draws of :func:`service.core.evaluate.run_experiment` (same
training positions, test points and noise for the same seed):

* the three cell measures (:class:`~service.core.classifier.CellClassifier`) on the
  bearings (world frame) or on their heading-invariant features (robot frame,
  :func:`~service.core.bearing_frames.heading_invariant`); their position is the
  probability-weighted cell centre;
* the geometric measure trained on the same survey (landmarks learned from it,
  never taken from the world), answering its posterior's most probable cell and
  its ML position;
* the Bayes limit (:func:`~service.core.limits.bayes_cells`) and the Cramér-Rao
  bound (:func:`~service.core.limits.crb_rmse`) with the true landmarks and noise
  on the same test points.

Robot frame: every training and test row gets a uniform random heading (drawn
after the world-frame draws, so positions and noise stay those of the world
frame), its bearings turned into the robot frame; the survey's headings are
known to the geometric training (a survey knows its pose), never to a query.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .angles import wrap
from .bearing_frames import Frame, check_frame, choose_reference, heading_invariant, to_robot
from .classifier import MEASURES, CellClassifier
from .evaluate import ExperimentConfig, MeasureResult, classifier_options, draw_seed
from .geometric import train_geometric
from .limits import bayes_cells, crb_rmse
from .world import World

#: the geometric measure's name, after the three cell measures
GEOMETRIC = "geometric"
ALL_MEASURES: tuple[str, ...] = (*MEASURES, GEOMETRIC)


@dataclass(frozen=True)
class GeometricExperiment:
    """Results over the seeds.

    Attributes:
        frame: the query frame.
        measures: every measure of :data:`ALL_MEASURES` -> its accuracies and confusion.
        position_rmse: measure -> position RMSE over every test point of every seed, metres.
        bayes: the Bayes limit's accuracies (confusion included).
        crb_rmse: the CRB of the position RMSE over the same points, metres.
        heading_rmse, crb_heading: the geometric heading RMSE and its CRB, radians (robot frame; else ``None``).
        landmark_rms_error: RMS distance of the learned landmarks from the true ones, metres (mean over seeds).
        sigma_deg: the learned noise std, degrees (mean over seeds).
        unknown_rate: the share of test points the geometric measure called unknown.
    """

    frame: Frame
    measures: dict[str, MeasureResult]
    position_rmse: dict[str, float]
    bayes: MeasureResult
    crb_rmse: float
    heading_rmse: float | None
    crb_heading: float | None
    landmark_rms_error: float
    sigma_deg: float
    unknown_rate: float
    per_seed_crb: tuple[float, ...] = field(default=())


def _confusion(truth: NDArray[np.int64], predicted: NDArray[np.int64], n_cells: int) -> NDArray[np.int64]:
    out = np.zeros((n_cells, n_cells), dtype=np.int64)
    ok = predicted >= 1
    np.add.at(out, (truth[ok] - 1, predicted[ok] - 1), 1)
    return out


def run_geometric_experiment(world: World, config: ExperimentConfig, frame: str = "world") -> GeometricExperiment:
    """The experiment of the module docs on ``world`` (every landmark placed) in the query ``frame``."""
    fr = check_frame(frame)
    K = world.n_cells
    names = (*MEASURES, GEOMETRIC, "bayes")
    acc: dict[str, list[float]] = {m: [] for m in names}
    conf = {m: np.zeros((K, K), dtype=np.int64) for m in names}
    sq: dict[str, float] = dict.fromkeys(ALL_MEASURES, 0.0)
    heading_sq, n_points, unknown = 0.0, 0, 0
    crb_sq, crb_h_sq, lm_err, sigmas, per_seed_crb = 0.0, 0.0, [], [], []
    noise_rad = float(np.deg2rad(config.noise_deg))
    options = classifier_options(config)
    centres = world.cell_centres()
    for seed in config.seeds:
        rng = np.random.default_rng(seed)
        d = draw_seed(world, config, rng)
        train_xy, train_cells, test_xy, test_cells = d.train_xy, d.train_cells, d.test_xy, d.test_cells
        X_train, X_test = d.X_train, d.X_test
        headings_train = headings_test = None
        if fr == "robot":
            headings_train, headings_test = draw_headings(rng, X_train.shape[0], X_test.shape[0])
            X_train = to_robot(X_train, headings_train)
            X_test = to_robot(X_test, headings_test)
            bayes = bayes_cells(world, X_test, noise_rad, "robot")
            ref = choose_reference(X_train)
            F_train, F_test = heading_invariant(X_train, ref), heading_invariant(X_test, ref)
        else:
            bayes = bayes_cells(world, X_test, noise_rad, "world")
            F_train, F_test = X_train, X_test
        clf = CellClassifier(K, **options).fit(F_train, train_cells)  # type: ignore[arg-type]
        for metric in MEASURES:
            proba = clf.predict_proba(F_test, metric)
            _score(metric, np.argmax(proba, axis=1) + 1, proba @ centres, test_xy, test_cells, acc, conf, sq)
        geo = train_geometric(X_train, train_xy, world, frame=fr, headings=headings_train)
        answer = geo.model.locate(X_test, fr)
        _score(GEOMETRIC, answer.cell, answer.position, test_xy, test_cells, acc, conf, sq)
        unknown += int(answer.unknown.sum())
        if headings_test is not None:
            heading_sq += float(np.sum(wrap(answer.heading - headings_test) ** 2))
        matrix = _confusion(test_cells, bayes, K)
        conf["bayes"] += matrix
        acc["bayes"].append(100.0 * float(np.trace(matrix)) / test_cells.size)
        pos_bound, heading_bound = crb_rmse(world.landmarks, test_xy, noise_rad, fr)
        per_seed_crb.append(pos_bound)
        crb_sq += pos_bound**2 * test_cells.size
        crb_h_sq += (heading_bound or 0.0) ** 2 * test_cells.size
        n_points += test_cells.size
        learned = geo.model.landmarks
        lm_err.append(math.sqrt(float(np.nanmean(np.sum((learned - world.landmarks) ** 2, axis=1)))))
        sigmas.append(math.degrees(geo.model.sigma))
    results = {m: MeasureResult(tuple(acc[m]), conf[m]) for m in ALL_MEASURES}
    return GeometricExperiment(
        frame=fr,
        measures=results,
        position_rmse={m: math.sqrt(sq[m] / n_points) for m in ALL_MEASURES},
        bayes=MeasureResult(tuple(acc["bayes"]), conf["bayes"]),
        crb_rmse=math.sqrt(crb_sq / n_points),
        heading_rmse=math.sqrt(heading_sq / n_points) if fr == "robot" else None,
        crb_heading=math.sqrt(crb_h_sq / n_points) if fr == "robot" else None,
        landmark_rms_error=float(np.mean(lm_err)),
        sigma_deg=float(np.mean(sigmas)),
        unknown_rate=unknown / n_points,
        per_seed_crb=tuple(per_seed_crb),
    )


def draw_headings(
    rng: np.random.Generator, n_train: int, n_test: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The robot frame's uniform random headings ``(n_train,)`` and ``(n_test,)`` (radians), drawn from ``rng``
    after the seed's world-frame draws (:func:`~service.core.evaluate.draw_seed`), training rows first."""
    return rng.uniform(-np.pi, np.pi, n_train), rng.uniform(-np.pi, np.pi, n_test)


def answer_errors(position: NDArray[np.float64], xy: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(m,)`` squared position errors (m²) of answers ``position`` ``(m, 2)`` at true points ``xy`` ``(m, 2)``; a
    point without a position counts as twice the test points' longer extent squared (about the room's diagonal)."""
    err = np.sum((position - xy) ** 2, axis=1)
    return np.asarray(np.where(np.isfinite(err), err, np.max(np.ptp(xy, axis=0)) ** 2 * 2))


def cell_accuracy(
    predicted: NDArray[np.int64], cells: NDArray[np.int64], n_cells: int
) -> tuple[float, NDArray[np.int64]]:
    """``(accuracy %, confusion (K, K))`` of 1-based predicted cells (0: no answer) against the true ``cells``."""
    matrix = _confusion(cells, predicted, n_cells)
    return 100.0 * float(np.trace(matrix)) / cells.size, matrix


def _score(
    metric: str,
    predicted: NDArray[np.int64],
    position: NDArray[np.float64],
    xy: NDArray[np.float64],
    cells: NDArray[np.int64],
    acc: dict[str, list[float]],
    conf: dict[str, NDArray[np.int64]],
    sq: dict[str, float],
) -> None:
    """Add one seed's answers of ``metric`` to the tallies (:func:`cell_accuracy`, :func:`answer_errors`)."""
    accuracy, matrix = cell_accuracy(predicted, cells, conf[metric].shape[0])
    conf[metric] += matrix
    acc[metric].append(accuracy)
    sq[metric] += float(np.sum(answer_errors(position, xy)))
