"""The raw material every geodesic-graph builder returns, and helpers they share.

A builder (``graph_walk``, ``graph_knn``, ``graph_paper``) turns training
bearings into :class:`GraphParts`: vertex bearing vectors, one local metric
tensor per vertex (used to attach new vectors and to weigh edges), and an
undirected weighted edge list.  :mod:`service.core.graph` wraps the parts into
the queryable :class:`~service.core.graph.GeodesicGraph`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix, csr_matrix
from scipy.spatial import cKDTree

from .angles import TWO_PI, wrap, wrapped_residual


@dataclass(frozen=True)
class GraphParts:
    """What a builder produces, in the builder's native length unit.

    Attributes:
        vertices: ``(n, L)`` bearing vectors (radians) of the graph vertices.
        metrics: ``(n, L, L)`` symmetric positive semi-definite tensors; the
            length of a small bearing difference ``r`` seen from vertex ``v`` is
            ``sqrt(r @ metrics[v] @ r)`` (native units).
        edges: ``(m, 2)`` int64 vertex pairs ``i < j``, each undirected edge once.
        weights: ``(m,)`` positive edge lengths, native units.
        steps_per_unit: multiply native lengths by this to get robot steps, or
            ``None`` when the builder cannot tell.
        info: diagnostic numbers (smoothing used, noise estimate, ...).
    """

    vertices: NDArray[np.float64]
    metrics: NDArray[np.float64]
    edges: NDArray[np.int64]
    weights: NDArray[np.float64]
    steps_per_unit: float | None = None
    info: dict[str, float] = field(default_factory=dict)


def periodic_tree(X: NDArray[np.float64]) -> cKDTree:
    """A k-d tree over bearings on the torus ``[0, 2pi)^L`` (wrapped Euclidean distance)."""
    return cKDTree(np.mod(X, TWO_PI), boxsize=TWO_PI)


def tree_query(tree: cKDTree, X: NDArray[np.float64], k: int) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """``k`` nearest tree points (wrapped Euclidean) of each row of ``X``: ``(dists, ids)``, both ``(m, k)``."""
    k = min(k, tree.n)
    d, idx = tree.query(np.mod(X, TWO_PI), k)
    d = np.asarray(d, dtype=np.float64).reshape(len(X), k)
    return d, np.asarray(idx, dtype=np.int64).reshape(len(X), k)


def metric_lengths(R: NDArray[np.float64], M: NDArray[np.float64]) -> NDArray[np.float64]:
    """``sqrt(r @ M @ r)`` for residuals ``R (..., L)`` and tensors ``M (..., L, L)`` (broadcast)."""
    q = np.einsum("...i,...ij,...j->...", R, M, R)
    return np.sqrt(np.maximum(q, 0.0))


def unique_edges(
    rows: NDArray[np.int64], cols: NDArray[np.int64], weights: NDArray[np.float64]
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Undirected edge list from directed candidates: drop self-loops, keep each pair once (shortest weight)."""
    keep = rows != cols
    i, j, w = np.minimum(rows, cols)[keep], np.maximum(rows, cols)[keep], weights[keep]
    order = np.lexsort((w, j, i))
    i, j, w = i[order], j[order], w[order]
    first = np.ones(len(i), dtype=bool)
    first[1:] = (i[1:] != i[:-1]) | (j[1:] != j[:-1])
    return np.column_stack((i[first], j[first])).astype(np.int64), w[first]


def adjacency(n: int, edges: NDArray[np.int64], weights: NDArray[np.float64]) -> csr_matrix:
    """Symmetric sparse ``(n, n)`` adjacency with the edge weights (for ``scipy.sparse.csgraph``)."""
    w = np.maximum(weights, 1e-12)  # csgraph reads an explicit 0 as "no edge"
    i, j = edges[:, 0], edges[:, 1]
    return coo_matrix((np.r_[w, w], (np.r_[i, j], np.r_[j, i])), shape=(n, n)).tocsr()


def euclidean_edges(
    vertices: NDArray[np.float64], rows: NDArray[np.int64], cols: NDArray[np.int64]
) -> NDArray[np.float64]:
    """Wrapped Euclidean length of each candidate edge ``rows[k] -- cols[k]`` (radians)."""
    return np.asarray(np.linalg.norm(wrapped_residual(vertices[rows], vertices[cols]), axis=1), dtype=np.float64)


def identity_metrics(n: int, n_landmarks: int) -> NDArray[np.float64]:
    """``(n, L, L)`` identity tensors: the plain wrapped Euclidean metric at every vertex."""
    return np.broadcast_to(np.eye(n_landmarks), (n, n_landmarks, n_landmarks)).copy()


def segment_starts(segments: NDArray[np.int64]) -> NDArray[np.bool_]:
    """``(N,)`` True where a row starts a new segment (first row, or segment id changes)."""
    starts = np.ones(len(segments), dtype=bool)
    starts[1:] = segments[1:] != segments[:-1]
    return starts


def consecutive_pairs(segments: NDArray[np.int64]) -> NDArray[np.int64]:
    """Row indices ``t`` whose successor ``t + 1`` is the next step of the same segment."""
    starts = segment_starts(segments)
    return np.flatnonzero(~starts[1:]).astype(np.int64)


def wrapped_diff(X: NDArray[np.float64], t: NDArray[np.int64]) -> NDArray[np.float64]:
    """Bearing change ``X[t + 1] - X[t]`` wrapped into ``[-pi, pi)``, ``(len(t), L)``."""
    return wrap(X[t + 1] - X[t])
