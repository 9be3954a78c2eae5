"""The SOM model part: a geodesic SOM on the training graph, with per-neuron statistics and an optional calibration.

:class:`SomModel` bundles what the service needs to answer with *unsupervised
cells*:

* the fitted :class:`~service.core.som.GeodesicSOM` (prototypes are vertices of
  the training graph, so it shares the graph's arrays and persists only its own);
* a :class:`~service.core.classifier.CellClassifier` over the ``K`` neurons,
  fit on the raw training bearings with each row's 1-based neuron as its
  label, so the three measures give ``P(neuron | bearings)`` with no ground
  truth at all;
* per-neuron training counts and, when some training rows carried the truth, a
  *calibration*: ``cell_counts`` ``(K, n_cells)`` (each neuron's labelled rows
  per world cell; ``cell_weights`` are their shares) and ``centroids``
  ``(K, 2)`` (the mean true position of its positioned rows, NaN where it has none).

With a calibration, :meth:`SomModel.cell_estimate` turns neuron probabilities
into world-cell probabilities ``P(cell) = sum_k P(k) cell_weights[k]`` and a
position ``sum_k P(k) centroid_k``, both renormalised over the neurons that
have a calibration (an uncalibrated neuron's probability mass is spread over
the calibrated ones).  Without one, the model is neuron-only.

Everything persists as plain numeric arrays (``to_arrays`` / ``from_arrays``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .classifier import CellClassifier, check_level
from .errors import InvalidInputError
from .graph import GeodesicGraph
from .som import GeodesicSOM
from .stats import CellStats

_SOM_KEYS = ("grid", "prototypes", "prototype_bearings", "labels")
_CELLS_PREFIX = "cells."


@dataclass(frozen=True, eq=False)
class SomModel:
    """A fitted geodesic SOM with its neuron classifier and calibration (see the module docstring).

    Attributes:
        som: the fitted SOM (on the model's graph).
        classifier: the three measures over the ``K`` neurons (treated as read-only).
        counts: ``(K,)`` training rows whose best-matching neuron is each neuron.
        cell_counts: ``(K, n_cells)`` labelled training rows of each neuron per world cell.
        centroids: ``(K, 2)`` mean true position (metres) of each neuron's positioned rows; NaN where none.
    """

    som: GeodesicSOM
    classifier: CellClassifier
    counts: NDArray[np.int64]
    cell_counts: NDArray[np.int64]
    centroids: NDArray[np.float64]

    def __post_init__(self) -> None:
        _ = self.classifier.fitted_  # derive the per-measure scorers now, before readers share the object

    @classmethod
    def fit(
        cls,
        graph: GeodesicGraph,
        X: ArrayLike,
        *,
        rows: int,
        cols: int,
        n_cells: int,
        cells: ArrayLike | None = None,
        positions: ArrayLike | None = None,
        epochs: int = 30,
        random_seed: int | None = 0,
        reg: float = 1e-12,
        min_samples: int = 10,
        priors: Literal["uniform", "counts"] = "uniform",
    ) -> SomModel:
        """Fit the SOM on ``graph`` and the neuron classifier on its training rows.

        Args:
            graph: the training graph; its vertex ``i`` was built from row ``i`` of ``X``.
            X: ``(N, L)`` raw training bearings, radians (the graph's vertices may be time-smoothed;
                the neuron statistics must describe raw vectors like the queries).
            rows, cols: the neuron grid.
            n_cells: world cells, for the calibration.
            cells: ``(N,)`` 1-based true cells, 0 where unknown (``None``: no labels).
            positions: ``(N, 2)`` true positions in metres, NaN where unknown.
            epochs, random_seed: SOM training options.
            reg, min_samples, priors: neuron classifier options (as for the cell model).
        """
        Xa = np.asarray(X, dtype=np.float64)
        n = graph.n_vertices
        if Xa.shape != (n, graph.n_landmarks):
            raise InvalidInputError(f"X must have shape ({n}, {graph.n_landmarks}) like the graph", field="X")
        labels_in = np.zeros(n, dtype=np.int64) if cells is None else np.asarray(cells, dtype=np.int64)
        pos = np.full((n, 2), np.nan) if positions is None else np.asarray(positions, dtype=np.float64)
        if labels_in.shape != (n,) or pos.shape != (n, 2):
            raise InvalidInputError(f"cells must be ({n},) and positions ({n}, 2)", field="cells")
        som = GeodesicSOM(rows, cols, epochs=epochs, random_seed=random_seed).fit(graph)
        k = som.n_neurons
        neuron = som.labels_  # (N,) 1-based
        classifier = CellClassifier(k, reg=reg, min_samples=min_samples, priors=priors).fit(Xa, neuron)
        counts = np.bincount(neuron - 1, minlength=k).astype(np.int64)
        known = (labels_in >= 1) & (labels_in <= n_cells)
        tally = np.zeros((k, n_cells), dtype=np.int64)
        np.add.at(tally, (neuron[known] - 1, labels_in[known] - 1), 1)
        placed = np.all(np.isfinite(pos), axis=1)
        sums = np.zeros((k, 2))
        np.add.at(sums, neuron[placed] - 1, pos[placed])
        n_placed = np.bincount(neuron[placed] - 1, minlength=k).astype(np.float64)[:, None]
        centroids = np.divide(sums, n_placed, out=np.full((k, 2), np.nan), where=n_placed > 0)
        return cls(som, classifier, counts, tally, centroids)

    # -- facts ------------------------------------------------------------------------------

    @property
    def n_neurons(self) -> int:
        """``rows * cols``."""
        return self.som.n_neurons

    @property
    def cell_weights(self) -> NDArray[np.float64]:
        """``(K, n_cells)`` share of each neuron's labelled rows per world cell (zero rows where it has none)."""
        tally = self.cell_counts.astype(np.float64)
        totals = tally.sum(axis=1, keepdims=True)
        return np.divide(tally, totals, out=np.zeros_like(tally), where=totals > 0)

    @property
    def calibrated(self) -> NDArray[np.bool_]:
        """``(K,)`` neurons with at least one labelled training row."""
        return np.asarray(self.cell_counts.sum(axis=1) > 0, dtype=np.bool_)

    @property
    def has_calibration(self) -> bool:
        """Whether any neuron can be mapped to a world cell."""
        return bool(self.calibrated.any())

    def purity(self) -> float | None:
        """Share of labelled training rows whose neuron's majority cell is their own cell (``None`` without labels).

        Computed from the calibration tallies: ``sum_k max_c n(k, c) / sum_k n(k)``.
        """
        if not self.has_calibration:
            return None
        return float(self.cell_counts.max(axis=1).sum() / self.cell_counts.sum())

    def majority_cells(self) -> list[int | None]:
        """Each neuron's most common 1-based labelled cell (``None`` where it has no labelled row)."""
        best = np.argmax(self.cell_counts, axis=1) + 1
        return [int(c) if ok else None for c, ok in zip(best, self.calibrated, strict=True)]

    # -- answers ----------------------------------------------------------------------------

    def neuron_proba(self, X: ArrayLike, metric: str, level: float) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """``(P (m, K), unknown (m,))``: neuron probabilities under ``metric`` and the chi-square unknown test.

        ``X`` ``(m, L)`` (or ``(L,)``) bearings, radians, NaN = unseen; ``level`` the unknown test's
        false-alarm rate in ``(0, 1)`` (checked first, then ``metric``, then ``X``).
        """
        check_level(level)
        return self.classifier.predict_proba(X, metric), self.classifier.unknown(X, level)

    def cell_estimate(self, P: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
        """World-cell probabilities ``(m, n_cells)`` and positions ``(m, 2)`` (or ``None``) from neuron ones ``P``.

        Requires :attr:`has_calibration`.  Positions come from the neuron
        centroids when some neuron has one, else ``None`` (the caller may use
        cell centres).
        """
        if not self.has_calibration:
            raise InvalidInputError("the SOM has no calibration (no labelled training rows)", field="som")
        cal = self.calibrated
        Pc = P[:, cal]
        mass = Pc.sum(axis=1, keepdims=True)
        Pc = np.where(mass > 0, Pc / np.where(mass > 0, mass, 1.0), 1.0 / cal.sum())
        cells = Pc @ self.cell_weights[cal]
        placed = np.all(np.isfinite(self.centroids), axis=1)
        if not placed.any():
            return cells, None
        Pp = P[:, placed]
        mass_p = Pp.sum(axis=1, keepdims=True)
        Pp = np.where(mass_p > 0, Pp / np.where(mass_p > 0, mass_p, 1.0), 1.0 / placed.sum())
        return cells, Pp @ self.centroids[placed]

    # -- persistence ------------------------------------------------------------------------

    def to_arrays(self) -> dict[str, NDArray[Any]]:
        """Plain numeric arrays: the SOM's own (not its graph's), the neuron statistics under ``cells.``, the rest."""
        som = self.som.to_arrays()
        out: dict[str, NDArray[Any]] = {k: som[k] for k in _SOM_KEYS}
        out.update({_CELLS_PREFIX + k: v for k, v in self.classifier.stats_.to_arrays().items()})
        out.update({"counts": self.counts, "cell_counts": self.cell_counts, "centroids": self.centroids})
        return out

    @classmethod
    def from_arrays(
        cls,
        arrays: Mapping[str, NDArray[Any]],
        graph: GeodesicGraph,
        *,
        reg: float,
        min_samples: int,
        priors: Literal["uniform", "counts"],
    ) -> SomModel:
        """Inverse of :meth:`to_arrays`, on the same ``graph`` the SOM was fit on (classifier options as in fit)."""
        missing = [k for k in (*_SOM_KEYS, "counts", "cell_counts", "centroids") if k not in arrays]
        if missing:
            raise InvalidInputError(f"SOM arrays lack {missing}", field="arrays")
        som = GeodesicSOM.from_arrays({k: arrays[k] for k in _SOM_KEYS})
        if len(som.labels_) != graph.n_vertices or som.prototypes_.max(initial=-1) >= graph.n_vertices:
            raise InvalidInputError("SOM arrays do not fit the model's graph", field="arrays")
        som.graph_ = graph
        stats = CellStats.from_arrays(
            {k[len(_CELLS_PREFIX) :]: v for k, v in arrays.items() if k.startswith(_CELLS_PREFIX)}
        )
        classifier = CellClassifier.from_stats(stats, reg=reg, min_samples=min_samples, priors=priors)
        counts = np.asarray(arrays["counts"], dtype=np.int64)
        cell_counts = np.asarray(arrays["cell_counts"], dtype=np.int64)
        centroids = np.asarray(arrays["centroids"], dtype=np.float64)
        k = som.n_neurons
        if counts.shape != (k,) or cell_counts.ndim != 2 or len(cell_counts) != k or centroids.shape != (k, 2):
            raise InvalidInputError("SOM arrays have inconsistent shapes", field="arrays")
        return cls(som, classifier, counts, cell_counts, centroids)
