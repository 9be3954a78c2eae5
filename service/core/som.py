"""Self-organising maps over bearing vectors: one on the geodesic metric, one Euclidean baseline.

:class:`GeodesicSOM` is a *batch median SOM* on a geodesic distance matrix:
every neuron's prototype is a training vertex, and each epoch moves it to the
vertex minimising ``sum_i h(k, bmu_i) D(i, j)^2`` (the neighbourhood-weighted
generalised median).  Each training vertex is weighted by the area it stands
for on the manifold (``r_k^2``, its squared geodesic distance to its ``k``-th
nearest vertex), so a walk that lingers in one corner does not pull the
neurons there: the map spreads over the ground the walk covered, not over its
visit counts.  ``k`` (``density_k``, default 50) must exceed the handful of
consecutive samples a single pass leaves in a neighbourhood, or the estimate
measures the walk's step rather than its coverage.  It is initialised from a classical-MDS embedding of the
same distances (a grid laid at the embedding's quantiles, the longest axis
along the longer grid side), so the map starts untwisted.  Because geodesic
distances track ground distance, its neurons spread evenly on the ground and
define *unsupervised cells*: :func:`neuron_classifier` fits the three
similarity measures on neuron labels with no ground truth at all.

:class:`EuclideanSOM` is the plain batch SOM on bearing vectors (wrapped
Euclidean distance, circular-mean prototypes) the geodesic SOM is measured
against.

Both own their ``np.random.Generator`` (seeded by ``random_seed``), take their
options by name (``neighborhood``, ``init``) with an error listing the choices,
and persist as plain numeric arrays (``to_arrays`` / ``from_arrays``).
Neuron ids in the public API are 1-based, numbered row by row like cells.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .angles import circular_mean, unwrap_around, wrapped_residual
from .classifier import CellClassifier
from .errors import InvalidInputError, NotReadyError
from .graph import GeodesicGraph
from .graph_parts import periodic_tree, tree_query
from .som_grid import NEIGHBORHOODS, choose, classical_mds, grid_distances, grid_on_plane, widths

GRAPH_PREFIX = "graph."

#: weights of the density correction are clipped to this many times their mean
_MAX_WEIGHT = 5.0

#: disconnected pairs (inf distance, e.g. the paper's fragmented H) count as this many times the largest finite one
_INF_FACTOR = 2.0


def _check_grid(rows: int, cols: int, epochs: int) -> None:
    if rows < 1 or cols < 1:
        raise InvalidInputError("rows and cols must be at least 1", field="rows")
    if epochs < 1:
        raise InvalidInputError("epochs must be at least 1", field="epochs")


def finite_distances(D: NDArray[np.float64]) -> NDArray[np.float64]:
    """``D`` with ``inf`` (disconnected pairs) replaced by twice the largest finite distance."""
    finite = np.isfinite(D)
    if finite.all():
        return D
    top = float(D[finite].max()) if finite.any() else 1.0
    return np.where(finite, D, _INF_FACTOR * max(top, 1e-12))


def area_weights(D: NDArray[np.float64], k: int) -> NDArray[np.float64]:
    """``(N,)`` weights proportional to ``r_k^2`` (squared distance to the ``k``-th nearest other vertex), mean 1.

    On a 2-D manifold the local sample density is about ``k / (pi r_k^2)``, so
    these weights undo uneven visiting.  Clipped at ``5x`` the mean.
    """
    k = int(np.clip(k, 1, len(D) - 1)) if len(D) > 1 else 0
    if k == 0:
        return np.ones(len(D))
    r = np.partition(D, k, axis=1)[:, k]
    w = r**2
    w = w / w.mean() if w.mean() > 0 else np.ones(len(D))
    w = np.minimum(w, _MAX_WEIGHT)
    return np.asarray(w / w.mean(), dtype=np.float64)


def distinct_medians(cost: NDArray[np.float64]) -> NDArray[np.int64]:
    """Each neuron's cheapest vertex (``cost`` ``(K, N)``), no vertex shared: neurons pick in order of their best cost.

    A batch median SOM whose prototypes coincide never separates them again
    (one neuron takes every tied point and the other stays empty), so a
    neuron whose best vertex is taken gets its best free one.  Ties break on
    the lower vertex id, which keeps the result reproducible.
    """
    k, n = cost.shape
    top = min(k, n)
    cand = (
        np.argsort(cost, axis=1, kind="stable")[:, :top]
        if top >= n
        else np.argpartition(cost, top - 1, axis=1)[:, :top]
    )
    cand = np.take_along_axis(cand, np.lexsort((cand, np.take_along_axis(cost, cand, axis=1)), axis=1), axis=1)
    taken: set[int] = set()
    out = np.empty(k, dtype=np.int64)
    for neuron in np.argsort(cost[np.arange(k), cand[:, 0]], kind="stable"):
        choice = next((int(v) for v in cand[neuron] if int(v) not in taken), int(cand[neuron, 0]))
        taken.add(choice)
        out[neuron] = choice
    return out


def _mds_init(D: NDArray[np.float64], rows: int, cols: int, rng: np.random.Generator) -> NDArray[np.int64]:
    Y = classical_mds(D, 2)
    targets = grid_on_plane(Y, rows, cols)
    return np.argmin(np.linalg.norm(Y[None, :, :] - targets[:, None, :], axis=2), axis=1).astype(np.int64)


def _random_init(D: NDArray[np.float64], rows: int, cols: int, rng: np.random.Generator) -> NDArray[np.int64]:
    k = rows * cols
    return rng.choice(len(D), size=k, replace=len(D) < k).astype(np.int64)


#: init name -> f(distance matrix, rows, cols, rng) -> prototype vertex ids (K,)
GEODESIC_INITS: dict[str, Callable[[NDArray[np.float64], int, int, np.random.Generator], NDArray[np.int64]]] = {
    "mds": _mds_init,
    "random": _random_init,
}


class GeodesicSOM:
    """Batch median SOM on geodesic distances (see the module docstring).

    Args:
        rows, cols: the neuron grid.
        epochs: batch epochs.
        sigma_start: initial neighbourhood width (grid units); ``None``: 1 for the
            MDS start, ``max(rows, cols) / 2`` for a random one.
        sigma_end: final width; small values end as k-medoids with a grid-ordered start.
        neighborhood: one of :data:`~service.core.som_grid.NEIGHBORHOODS`.
        init: one of :data:`GEODESIC_INITS`.
        density_k: neighbour rank of the density correction (:func:`area_weights`); 0 turns it off.
        random_seed: seeds the generator the SOM owns.

    Learned state: ``prototypes_`` ``(K,)`` vertex ids, ``prototype_bearings_``
    ``(K, L)``, ``labels_`` ``(N,)`` 1-based neuron of each training vertex,
    ``graph_`` (when fitted on a graph) or ``train_bearings_`` (when fitted on
    a bare matrix with ``bearings``).
    """

    prototypes_: NDArray[np.int64]
    prototype_bearings_: NDArray[np.float64]
    labels_: NDArray[np.int64]

    def __init__(
        self,
        rows: int,
        cols: int,
        *,
        epochs: int = 30,
        sigma_start: float | None = None,
        sigma_end: float = 0.3,
        neighborhood: str = "gaussian",
        init: str = "mds",
        density_k: int = 50,
        random_seed: int | None = None,
    ) -> None:
        _check_grid(rows, cols, epochs)
        if density_k < 0:
            raise InvalidInputError("density_k must be >= 0", field="density_k")
        self.density_k = int(density_k)
        self.rows, self.cols, self.epochs = int(rows), int(cols), int(epochs)
        # An MDS start is already ordered on the grid: a narrow first width keeps it so.
        default_start = 1.0 if init == "mds" else max(rows, cols) / 2.0
        self.sigma_start = float(sigma_start) if sigma_start is not None else default_start
        self.sigma_end = float(sigma_end)
        self._neighborhood = choose(NEIGHBORHOODS, neighborhood, "neighborhood")
        self._init = choose(GEODESIC_INITS, init, "init")
        self._rng = np.random.default_rng(random_seed)
        self.graph_: GeodesicGraph | None = None
        self.train_bearings_: NDArray[np.float64] | None = None

    @property
    def n_neurons(self) -> int:
        """``rows * cols``."""
        return self.rows * self.cols

    def fit(self, source: GeodesicGraph | ArrayLike, *, bearings: ArrayLike | None = None) -> GeodesicSOM:
        """Train on a :class:`GeodesicGraph` (its all-pairs distances) or a distance matrix ``(N, N)``.

        With a bare matrix, pass the training ``bearings`` ``(N, L)`` too if
        :meth:`neuron_of` must place new vectors (nearest training vector).
        """
        V: NDArray[np.float64] | None
        if isinstance(source, GeodesicGraph):
            self.graph_, self.train_bearings_ = source, None
            D, V = source.distances_, source.vertices
        else:
            D = np.asarray(source, dtype=np.float64)
            if D.ndim != 2 or D.shape[0] != D.shape[1] or D.shape[0] < 1 or np.isnan(D).any():
                raise InvalidInputError("distance matrix must be square (N, N) without NaN", field="source")
            self.graph_ = None
            V = None if bearings is None else np.asarray(bearings, dtype=np.float64)
            if V is not None and (V.ndim != 2 or len(V) != len(D)):
                raise InvalidInputError(f"bearings must have shape ({len(D)}, L)", field="bearings")
            self.train_bearings_ = V
        Dm = finite_distances(D)
        D2 = Dm**2
        weights = area_weights(Dm, self.density_k) if self.density_k > 0 else np.ones(len(Dm))
        G = grid_distances(self.rows, self.cols)
        protos = self._init(Dm, self.rows, self.cols, self._rng)
        for sigma in widths(self.epochs, self.sigma_start, self.sigma_end):
            bmu = np.argmin(Dm[:, protos], axis=1)
            H = self._neighborhood(G[:, bmu], float(sigma)) * weights[None, :]  # (K, N)
            protos = distinct_medians(H @ D2)
        self.prototypes_ = protos
        self.labels_ = (np.argmin(Dm[:, protos], axis=1) + 1).astype(np.int64)
        self.prototype_bearings_ = (
            V[protos] if V is not None else np.full((self.n_neurons, 0), np.nan, dtype=np.float64)
        )
        return self

    def neuron_of(self, X: ArrayLike) -> NDArray[np.int64]:
        """1-based neuron of each bearing vector ``X`` ``(m, L)``, under the geodesic metric."""
        if not hasattr(self, "prototypes_"):
            raise NotReadyError("the SOM is not fitted", field="som")
        Q = np.atleast_2d(np.asarray(X, dtype=np.float64))
        if self.graph_ is not None:
            return (np.argmin(self.graph_.distances_from(Q)[:, self.prototypes_], axis=1) + 1).astype(np.int64)
        if self.train_bearings_ is None:
            raise NotReadyError("fitted on a bare distance matrix without bearings: pass bearings to fit", field="X")
        if Q.shape[1] != self.train_bearings_.shape[1] or not np.all(np.isfinite(Q)):
            raise InvalidInputError(f"X must be finite with shape (m, {self.train_bearings_.shape[1]})", field="X")
        _, nearest = tree_query(periodic_tree(self.train_bearings_), Q, 1)
        return self.labels_[nearest[:, 0]]

    def to_arrays(self) -> dict[str, NDArray[Any]]:
        """Plain numeric arrays (graph arrays under the ``graph.`` prefix when fitted on a graph)."""
        if not hasattr(self, "prototypes_"):
            raise NotReadyError("the SOM is not fitted", field="som")
        out: dict[str, NDArray[Any]] = {
            "grid": np.array([self.rows, self.cols], dtype=np.int64),
            "prototypes": self.prototypes_,
            "prototype_bearings": self.prototype_bearings_,
            "labels": self.labels_,
        }
        if self.graph_ is not None:
            out.update({GRAPH_PREFIX + k: v for k, v in self.graph_.to_arrays().items()})
        if self.train_bearings_ is not None:
            out["train_bearings"] = self.train_bearings_
        return out

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, NDArray[Any]]) -> GeodesicSOM:
        """Inverse of :meth:`to_arrays`."""
        for key in ("grid", "prototypes", "prototype_bearings", "labels"):
            if key not in arrays:
                raise InvalidInputError(f"SOM arrays lack {key!r}", field="arrays")
        rows, cols = (int(v) for v in np.asarray(arrays["grid"]))
        som = cls(rows, cols)
        som.prototypes_ = np.asarray(arrays["prototypes"], dtype=np.int64)
        som.prototype_bearings_ = np.asarray(arrays["prototype_bearings"], dtype=np.float64)
        som.labels_ = np.asarray(arrays["labels"], dtype=np.int64)
        graph_keys = {k[len(GRAPH_PREFIX) :]: v for k, v in arrays.items() if k.startswith(GRAPH_PREFIX)}
        som.graph_ = GeodesicGraph.from_arrays(graph_keys) if graph_keys else None
        som.train_bearings_ = np.asarray(arrays["train_bearings"]) if "train_bearings" in arrays else None
        if len(som.prototypes_) != som.n_neurons:
            raise InvalidInputError("SOM arrays have inconsistent shapes", field="arrays")
        return som


def _pca_init(X: NDArray[np.float64], rows: int, cols: int, rng: np.random.Generator) -> NDArray[np.float64]:
    centre = circular_mean(X, axis=0)
    U = unwrap_around(X, centre)
    Uc = U - U.mean(axis=0)
    _, _, Vt = np.linalg.svd(Uc, full_matrices=False)
    Y = Uc @ Vt[:2].T
    targets = grid_on_plane(Y, rows, cols)
    return np.asarray(U.mean(axis=0) + targets @ Vt[:2], dtype=np.float64)


def _random_bearing_init(X: NDArray[np.float64], rows: int, cols: int, rng: np.random.Generator) -> NDArray[np.float64]:
    k = rows * cols
    return X[rng.choice(len(X), size=k, replace=len(X) < k)].copy()


#: init name -> f(X, rows, cols, rng) -> prototype bearings (K, L)
EUCLIDEAN_INITS: dict[str, Callable[[NDArray[np.float64], int, int, np.random.Generator], NDArray[np.float64]]] = {
    "pca": _pca_init,
    "random": _random_bearing_init,
}


class EuclideanSOM:
    """Baseline: batch SOM on bearing vectors with the wrapped Euclidean distance.

    Prototypes are neighbourhood-weighted circular means of the bearings.
    Same options as :class:`GeodesicSOM` (``init`` from :data:`EUCLIDEAN_INITS`).
    Learned state: ``prototypes_`` ``(K, L)`` radians, ``labels_`` ``(N,)`` 1-based.
    """

    prototypes_: NDArray[np.float64]
    labels_: NDArray[np.int64]

    def __init__(
        self,
        rows: int,
        cols: int,
        *,
        epochs: int = 30,
        sigma_start: float | None = None,
        sigma_end: float = 0.3,
        neighborhood: str = "gaussian",
        init: str = "pca",
        random_seed: int | None = None,
    ) -> None:
        _check_grid(rows, cols, epochs)
        self.rows, self.cols, self.epochs = int(rows), int(cols), int(epochs)
        self.sigma_start = float(sigma_start) if sigma_start is not None else max(rows, cols) / 2.0
        self.sigma_end = float(sigma_end)
        self._neighborhood = choose(NEIGHBORHOODS, neighborhood, "neighborhood")
        self._init = choose(EUCLIDEAN_INITS, init, "init")
        self._rng = np.random.default_rng(random_seed)

    def fit(self, X: ArrayLike) -> EuclideanSOM:
        """Train on bearing vectors ``X`` ``(N, L)`` radians (finite)."""
        Xa = np.asarray(X, dtype=np.float64)
        if Xa.ndim != 2 or len(Xa) < 1 or not np.all(np.isfinite(Xa)):
            raise InvalidInputError("X must be a finite (N, L) array", field="X")
        G = grid_distances(self.rows, self.cols)
        W = self._init(Xa, self.rows, self.cols, self._rng)
        for sigma in widths(self.epochs, self.sigma_start, self.sigma_end):
            bmu = self._bmu(Xa, W)
            H = self._neighborhood(G[:, bmu], float(sigma))  # (K, N)
            for k in range(len(W)):
                if H[k].sum() > 0:
                    W[k] = circular_mean(Xa, axis=0, weights=H[k][:, None])
        self.prototypes_ = W
        self.labels_ = self._bmu(Xa, W) + 1
        return self

    def neuron_of(self, X: ArrayLike) -> NDArray[np.int64]:
        """1-based neuron of each bearing vector ``X`` ``(m, L)`` (nearest prototype, wrapped Euclidean)."""
        if not hasattr(self, "prototypes_"):
            raise NotReadyError("the SOM is not fitted", field="som")
        return self._bmu(np.atleast_2d(np.asarray(X, dtype=np.float64)), self.prototypes_) + 1

    def to_arrays(self) -> dict[str, NDArray[Any]]:
        """Plain numeric arrays."""
        if not hasattr(self, "prototypes_"):
            raise NotReadyError("the SOM is not fitted", field="som")
        return {"grid": np.array([self.rows, self.cols], dtype=np.int64), "prototypes": self.prototypes_}

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, NDArray[Any]]) -> EuclideanSOM:
        """Inverse of :meth:`to_arrays` (``labels_`` is not persisted)."""
        rows, cols = (int(v) for v in np.asarray(arrays["grid"]))
        som = cls(rows, cols)
        som.prototypes_ = np.asarray(arrays["prototypes"], dtype=np.float64)
        return som

    @staticmethod
    def _bmu(X: NDArray[np.float64], W: NDArray[np.float64]) -> NDArray[np.int64]:
        d = np.sum(wrapped_residual(X[:, None, :], W[None, :, :]) ** 2, axis=2)
        return np.argmin(d, axis=1).astype(np.int64)


def neuron_classifier(som: GeodesicSOM | EuclideanSOM, X: ArrayLike, **options: Any) -> CellClassifier:
    """The three similarity measures on *unsupervised* cells: a :class:`CellClassifier` fit on neuron labels.

    ``X`` ``(N, L)`` are training bearings; each gets its SOM neuron as its
    cell, so per-neuron statistics (mean, spread, covariance) -- and from them
    Euclidean / naive Bayes / Mahalanobis cell probabilities -- need no ground labels.
    """
    labels = som.neuron_of(X)
    return CellClassifier(som.rows * som.cols, **options).fit(X, labels)
