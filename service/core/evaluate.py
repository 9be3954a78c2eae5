"""Accuracy tables, confusion matrices and the paper's experiment (Section 2).

The experiment: train a :class:`CellClassifier` on bearings taken on a regular
lattice (or at random points) in every cell of a world, then classify bearings
of fresh uniform random points in every cell and count how often each measure
names the right cell.  Repeated over several seeds, it gives a mean and a
standard deviation per measure.  Accuracies here are in **percent**.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .classifier import MEASURES, CellClassifier, check_metric
from .errors import InvalidInputError
from .stats import validate_cells
from .world import World, noisy_bearings

TrainLayout = Literal["lattice", "random"]


def accuracy_report(clf: CellClassifier, X: ArrayLike, cells: ArrayLike) -> dict[str, float]:
    """Held-out accuracy (fraction in ``[0, 1]``) of each measure on ``X`` ``(m, L)`` with true ``cells`` ``(m,)``."""
    truth = validate_cells(cells, clf.n_cells, np.shape(X)[0] if np.ndim(X) == 2 else 1) + 1
    if truth.size == 0:
        raise InvalidInputError("cannot score zero observations", field="cells")
    return {metric: float(np.mean(clf.predict(X, metric) == truth)) for metric in MEASURES}


def confusion(clf: CellClassifier, X: ArrayLike, cells: ArrayLike, metric: str) -> NDArray[np.int64]:
    """Confusion counts ``(n_cells, n_cells)``: entry ``[t-1, p-1]`` counts true cell ``t`` predicted as ``p``."""
    check_metric(metric)
    truth = validate_cells(cells, clf.n_cells, np.shape(X)[0] if np.ndim(X) == 2 else 1)
    predicted = clf.predict(X, metric) - 1
    out = np.zeros((clf.n_cells, clf.n_cells), dtype=np.int64)
    np.add.at(out, (truth, predicted), 1)
    return out


def most_confused(matrix: NDArray[np.int64], top: int = 3) -> list[tuple[int, int, int]]:
    """The ``top`` largest off-diagonal entries of a confusion matrix as ``(true cell, predicted cell, count)``.

    Cells are 1-based; pairs with a zero count are left out.
    """
    off = np.array(matrix, dtype=np.int64)
    np.fill_diagonal(off, 0)
    order = np.argsort(off, axis=None, kind="stable")[::-1][:top]
    pairs = [(int(i) + 1, int(j) + 1, int(off[i, j])) for i, j in zip(*np.unravel_index(order, off.shape), strict=True)]
    return [p for p in pairs if p[2] > 0]


@dataclass(frozen=True)
class ExperimentConfig:
    """One run of the paper's experiment.

    Attributes:
        per_side: training lattice is ``per_side x per_side`` per cell (random
            training draws ``per_side**2`` points per cell instead).
        per_cell: random test points per cell.
        seeds: one repetition per seed (test points, noise, random training).
        noise_deg: std of Gaussian bearing noise, degrees, on training and test bearings.
        train: ``"lattice"`` (the paper's regularly spaced observations) or ``"random"``.
        reg, min_samples: passed to :class:`CellClassifier`.
    """

    per_side: int = 16
    per_cell: int = 250
    seeds: tuple[int, ...] = tuple(range(10))
    noise_deg: float = 0.0
    train: TrainLayout = "lattice"
    reg: float | None = None
    min_samples: int | None = None

    def __post_init__(self) -> None:
        if self.per_side < 1:
            raise InvalidInputError("per_side must be at least 1", field="per_side")
        if self.per_cell < 1:
            raise InvalidInputError("per_cell must be at least 1", field="per_cell")
        if not self.seeds:
            raise InvalidInputError("at least one seed is needed", field="seeds")
        if not (np.isfinite(self.noise_deg) and self.noise_deg >= 0):
            raise InvalidInputError("noise_deg must be a finite number >= 0", field="noise_deg")
        if self.train not in ("lattice", "random"):
            raise InvalidInputError("train must be 'lattice' or 'random'", field="train")


@dataclass(frozen=True)
class MeasureResult:
    """Accuracies of one measure over the seeds (percent) and its summed confusion counts."""

    per_seed: tuple[float, ...]
    confusion: NDArray[np.int64] = field(repr=False)

    @property
    def mean(self) -> float:
        """Mean accuracy over seeds, percent."""
        return float(np.mean(self.per_seed))

    @property
    def std(self) -> float:
        """Standard deviation of the accuracy over seeds, percent (population std; 0 for one seed)."""
        return float(np.std(self.per_seed))


@dataclass(frozen=True)
class SeedDraw:
    """One seed's draw of the experiment: training and test positions (metres), their 1-based cells and their
    noisy world-frame bearings (radians), ``(m, 2)``, ``(m,)`` and ``(m, L)``."""

    train_xy: NDArray[np.float64]
    train_cells: NDArray[np.int64]
    test_xy: NDArray[np.float64]
    test_cells: NDArray[np.int64]
    X_train: NDArray[np.float64]
    X_test: NDArray[np.float64]


def draw_seed(world: World, config: ExperimentConfig, rng: np.random.Generator) -> SeedDraw:
    """The training layout, the uniform test points and the bearings of both with the configured noise, drawn
    from ``rng`` in a fixed order (so every experiment on the same seed sees the same points)."""
    noise_rad = float(np.deg2rad(config.noise_deg))
    if config.train == "lattice":
        train_xy, train_cells = world.lattice_positions(config.per_side)
    else:
        train_xy, train_cells = world.random_positions(config.per_side**2, rng)
    test_xy, test_cells = world.random_positions(config.per_cell, rng)
    X_train = noisy_bearings(world, train_xy, noise_rad, rng)
    X_test = noisy_bearings(world, test_xy, noise_rad, rng)
    return SeedDraw(train_xy, train_cells, test_xy, test_cells, X_train, X_test)


def classifier_options(config: ExperimentConfig) -> dict[str, float | int]:
    """The :class:`CellClassifier` options the configuration sets (``reg``, ``min_samples``)."""
    options: dict[str, float | int] = {}
    if config.reg is not None:
        options["reg"] = config.reg
    if config.min_samples is not None:
        options["min_samples"] = config.min_samples
    return options


def run_experiment(world: World, config: ExperimentConfig) -> dict[str, MeasureResult]:
    """The paper's cell-accuracy experiment on ``world``: measure name -> result."""
    accuracies: dict[str, list[float]] = {m: [] for m in MEASURES}
    confusions = {m: np.zeros((world.n_cells, world.n_cells), dtype=np.int64) for m in MEASURES}
    options = classifier_options(config)
    for seed in config.seeds:
        d = draw_seed(world, config, np.random.default_rng(seed))
        X_test, test_cells = d.X_test, d.test_cells
        clf = CellClassifier(world.n_cells, **options).fit(d.X_train, d.train_cells)  # type: ignore[arg-type]
        for metric in MEASURES:
            matrix = confusion(clf, X_test, test_cells, metric)
            confusions[metric] += matrix
            accuracies[metric].append(100.0 * float(np.trace(matrix)) / float(matrix.sum()))
    return {m: MeasureResult(tuple(accuracies[m]), confusions[m]) for m in MEASURES}


def ground_partition(
    clf: CellClassifier, world: World, metric: str, resolution: int = 200
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64], float]:
    """Predicted cell on a fine grid of ground points: the partition a measure induces (Figs. 3-5).

    Args:
        resolution: grid points per metre along each axis.

    Returns:
        ``(xs (nx,), ys (ny,), predicted (ny, nx) 1-based cells, accuracy)``,
        the accuracy being the fraction of grid points given their own cell.
    """
    check_metric(metric)
    if resolution < 1:
        raise InvalidInputError("resolution must be at least 1", field="resolution")
    nx = max(round(world.width * resolution), 1)
    ny = max(round(world.height * resolution), 1)
    xs = (np.arange(nx) + 0.5) * world.width / nx
    ys = (np.arange(ny) + 0.5) * world.height / ny
    gx, gy = np.meshgrid(xs, ys)
    points = np.column_stack((gx.ravel(), gy.ravel()))
    predicted = clf.predict(world.bearings(points), metric)
    accuracy = float(np.mean(predicted == world.cell_of(points)))
    return xs, ys, predicted.reshape(ny, nx), accuracy
