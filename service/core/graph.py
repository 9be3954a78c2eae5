"""Geodesic distances on the bearing manifold: build a graph, then ask it for distances and paths.

Methods (``build_graph(method=...)``):

* ``"walk"`` (default, :mod:`.graph_walk`): local metrics learned from the
  robot's own time-ordered steps; the one that tracks ground distance.
* ``"knn"`` (:mod:`.graph_knn`): Isomap-style kNN graph in bearing space (baseline).
* ``"paper"`` (:mod:`.graph_paper`): the paper's ``G_theta`` and grid-like ``H``
  by simulated annealing, faithfully (it fragments on random-walk data).

Units.  Lengths are metres (``unit == "m"``) when a scale is known -- from the
robot's ``step`` length, or else from a few labelled ``positions`` -- and robot
steps (``unit == "steps"``) otherwise.

Attach rule.  A query vector ``x`` is joined to its ``n_attach`` nearest
vertices ``v`` under the same metric the edges use,
``d(x, v) = sqrt(r^T (M_x + M_v) / 2 r)`` with ``r = wrap(x - b_v)`` and
``M_x`` the metric of the vertex nearest to ``x`` under the vertices' own
metrics.  The distance between
two query vectors is the shortest ``d(a, u) + D(u, v) + d(v, b)`` over their
attach vertices, or their direct metric length when ``b`` lies within ``a``'s
attach radius (or vice versa), so two close vectors are not forced through
the graph.  Vertices' bearings are exact matches of themselves (``d = 0``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra, shortest_path

from .angles import wrapped_residual
from .errors import InvalidInputError
from .graph_knn import knn_graph
from .graph_paper import paper_graph
from .graph_parts import GraphParts, adjacency, consecutive_pairs, metric_lengths
from .graph_walk import walk_graph

Unit = Literal["m", "steps"]
UNITS: tuple[Unit, ...] = ("m", "steps")

Builder = Callable[[NDArray[np.float64], NDArray[np.int64], np.random.Generator, dict[str, Any]], GraphParts]

#: method name -> builder(X, segments, rng, options)
METHODS: dict[str, Builder] = {
    "walk": lambda X, seg, rng, o: walk_graph(X, seg, **o),
    "knn": lambda X, seg, rng, o: knn_graph(X, **o),
    "paper": lambda X, seg, rng, o: paper_graph(X, rng, **o),
}
METHOD_NAMES: tuple[str, ...] = tuple(METHODS)

#: rows per chunk when measuring many query vectors against all vertices (bounds memory)
_CHUNK = 256

#: at most this many labelled vertices are used to fit the metre scale
_MAX_LABELLED = 64


@dataclass(frozen=True)
class GeodesicPath:
    """A geodesic between two bearing vectors.

    Attributes:
        distance: path length in ``unit`` (``inf`` when the graph does not connect them).
        unit: ``"m"`` or ``"steps"``.
        vertex_ids: graph vertices traversed, in order (empty for a direct hop).
        bearings: ``(k, L)`` the vertices' bearing vectors, radians.
        positions: ``(k, 2)`` their true positions in metres where the training data had them, NaN elsewhere.
    """

    distance: float
    unit: str
    vertex_ids: list[int]
    bearings: NDArray[np.float64]
    positions: NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class GeodesicGraph:
    """An immutable, queryable geodesic graph (see the module docstring for units and the attach rule).

    Attributes:
        method: the builder that made it (one of :data:`METHOD_NAMES`).
        vertices: ``(n, L)`` vertex bearing vectors, radians.
        metrics: ``(n, L, L)`` local metric tensors, scaled so lengths come out in ``unit``.
        edges: ``(m, 2)`` int64 undirected edges ``i < j``.
        weights: ``(m,)`` edge lengths in ``unit``.
        unit: ``"m"`` or ``"steps"``.
        positions_: ``(n, 2)`` true vertex positions, metres, NaN where unknown.
        n_attach: vertices a query vector is attached to.
        info: builder diagnostics (not persisted).
    """

    method: str
    vertices: NDArray[np.float64]
    metrics: NDArray[np.float64]
    edges: NDArray[np.int64]
    weights: NDArray[np.float64]
    unit: Unit
    positions_: NDArray[np.float64]
    n_attach: int = 4
    info: dict[str, float] = field(default_factory=dict)

    @property
    def n_vertices(self) -> int:
        """Number of graph vertices."""
        return int(self.vertices.shape[0])

    @property
    def n_landmarks(self) -> int:
        """Length of a bearing vector."""
        return int(self.vertices.shape[1])

    @cached_property
    def adjacency_(self) -> csr_matrix:
        """Symmetric sparse adjacency ``(n, n)`` with edge lengths."""
        return adjacency(self.n_vertices, self.edges, self.weights)

    @cached_property
    def distances_(self) -> NDArray[np.float64]:
        """All-pairs geodesic distances ``(n, n)`` in ``unit`` (``inf`` between components); computed once.

        Made exactly symmetric (``min`` of ``D`` and ``D.T``: both are lengths of
        real paths, they differ only by summation rounding).
        """
        D = np.asarray(shortest_path(self.adjacency_, method="D", directed=False), dtype=np.float64)
        return np.minimum(D, D.T)

    @cached_property
    def n_components(self) -> int:
        """Number of connected components of the graph."""
        from scipy.sparse.csgraph import connected_components

        return int(connected_components(self.adjacency_, directed=False)[0])

    # -- queries ----------------------------------------------------------------

    def attach(self, x: ArrayLike) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """The ``n_attach`` nearest vertices of one vector ``x`` ``(L,)``: ``(ids, lengths)``, nearest first.

        Lengths (in ``unit``) follow the edge rule ``sqrt(r^T (M_x + M_v) / 2 r)``
        with ``M_x`` the metric of ``x``'s nearest vertex under the vertices' own
        metrics, so a vertex's bearings attach to it at 0 and to its
        neighbours at exactly their edge lengths.
        """
        v = self._vector(x, "x")
        ids, lengths = self._attach_many(v[None, :])
        return ids[0], lengths[0]

    def _attach_many(self, Q: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """Attach rule for query rows ``Q`` ``(m, L)`` -> ``(ids (m, k), lengths (m, k))``, sorted by length."""
        R = wrapped_residual(Q[:, None, :], self.vertices[None, :, :])  # (m, n, L)
        q_v = np.einsum("mni,nij,mnj->mn", R, self.metrics, R)
        own = self.metrics[np.argmin(q_v, axis=1)]  # (m, L, L): M_x
        q_x = np.einsum("mni,mij,mnj->mn", R, own, R)
        d = np.sqrt(np.maximum(0.5 * (q_v + q_x), 0.0))
        k = min(self.n_attach, self.n_vertices)
        ids = np.argpartition(d, k - 1, axis=1)[:, :k] if k < self.n_vertices else np.tile(np.arange(k), (len(Q), 1))
        dk = np.take_along_axis(d, ids, axis=1)
        order = np.argsort(dk, axis=1, kind="stable")
        return np.take_along_axis(ids, order, axis=1).astype(np.int64), np.take_along_axis(dk, order, axis=1)

    def distance(self, a: ArrayLike, b: ArrayLike) -> GeodesicPath:
        """Geodesic between bearing vectors ``a`` and ``b`` (each ``(L,)`` radians, finite), with its path."""
        va, vb = self._vector(a, "a"), self._vector(b, "b")
        ia, da = self.attach(va)
        ib, db = self.attach(vb)
        D = self.distances_
        total = da[:, None] + D[np.ix_(ia, ib)] + db[None, :]
        best = float(total.min())
        # among equally short routes, prefer the shortest attach hops (a vertex's own bearings start at it)
        hops = np.where(total <= best * (1 + 1e-12), da[:, None] + db[None, :], np.inf)
        ua, vb_ = np.unravel_index(int(np.argmin(hops)), hops.shape) if np.isfinite(best) else (0, 0)
        direct = float(metric_lengths(wrapped_residual(vb, va), 0.5 * (self.metrics[ia[0]] + self.metrics[ib[0]])))
        if direct <= max(float(da[-1]), float(db[-1])) and direct <= best:
            return self._path(direct, [])
        if not np.isfinite(best):
            return self._path(float("inf"), [])
        return self._path(best, self.vertex_path(int(ia[ua]), int(ib[vb_])))

    def vertex_path(self, i: int, j: int) -> list[int]:
        """Vertex ids of a shortest path from vertex ``i`` to vertex ``j`` (inclusive); empty if unreachable."""
        for name, v in (("i", i), ("j", j)):
            if not 0 <= v < self.n_vertices:
                raise InvalidInputError(f"vertex id must be in 0..{self.n_vertices - 1}, got {v}", field=name)
        if i == j:
            return [i]
        limit = float(self.distances_[i, j])
        if not np.isfinite(limit):
            return []
        _, pred = dijkstra(self.adjacency_, directed=False, indices=i, return_predecessors=True, limit=limit * 1.000001)
        path = [j]
        while path[-1] != i:
            path.append(int(pred[path[-1]]))
        return path[::-1]

    def distances_from(self, X: ArrayLike) -> NDArray[np.float64]:
        """Geodesic distances ``(m, n_vertices)`` from query vectors ``X`` ``(m, L)`` to every vertex, via attach."""
        Q = np.atleast_2d(np.asarray(X, dtype=np.float64))
        if Q.ndim != 2 or Q.shape[1] != self.n_landmarks or not np.all(np.isfinite(Q)):
            raise InvalidInputError(f"X must be finite with shape (m, {self.n_landmarks})", field="X")
        out = np.empty((len(Q), self.n_vertices))
        D = self.distances_
        for s in range(0, len(Q), _CHUNK):
            ids, dk = self._attach_many(Q[s : s + _CHUNK])
            out[s : s + _CHUNK] = np.min(dk[:, :, None] + D[ids], axis=1)
        return out

    # -- persistence --------------------------------------------------------------

    def to_arrays(self) -> dict[str, NDArray[Any]]:
        """Plain numeric arrays that ``np.savez`` / ``np.load(allow_pickle=False)`` round-trip."""
        return {
            "method_code": np.array(METHOD_NAMES.index(self.method), dtype=np.int64),
            "unit_code": np.array(UNITS.index(self.unit), dtype=np.int64),
            "n_attach": np.array(self.n_attach, dtype=np.int64),
            "vertices": self.vertices,
            "metrics": self.metrics,
            "edges": self.edges,
            "weights": self.weights,
            "positions": self.positions_,
        }

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, NDArray[Any]]) -> GeodesicGraph:
        """Inverse of :meth:`to_arrays` (accepts the mapping ``np.load`` returns)."""
        keys = ("method_code", "unit_code", "n_attach", "vertices", "metrics", "edges", "weights", "positions")
        missing = [k for k in keys if k not in arrays]
        if missing:
            raise InvalidInputError(f"graph arrays lack {missing}", field="arrays")
        method_code, unit_code = int(arrays["method_code"]), int(arrays["unit_code"])
        if not (0 <= method_code < len(METHOD_NAMES) and 0 <= unit_code < len(UNITS)):
            raise InvalidInputError("unknown method or unit code", field="arrays")
        V = np.asarray(arrays["vertices"], dtype=np.float64)
        n, L = V.shape
        M = np.asarray(arrays["metrics"], dtype=np.float64)
        E = np.asarray(arrays["edges"], dtype=np.int64).reshape(-1, 2)
        W = np.asarray(arrays["weights"], dtype=np.float64)
        P = np.asarray(arrays["positions"], dtype=np.float64)
        if M.shape != (n, L, L) or P.shape != (n, 2) or len(W) != len(E) or (len(E) and (E.min() < 0 or E.max() >= n)):
            raise InvalidInputError("graph arrays have inconsistent shapes", field="arrays")
        return cls(METHOD_NAMES[method_code], V, M, E, W, UNITS[unit_code], P, int(arrays["n_attach"]))

    # -- helpers ----------------------------------------------------------------

    def _vector(self, x: ArrayLike, name: str) -> NDArray[np.float64]:
        v = np.asarray(x, dtype=np.float64)
        if v.shape != (self.n_landmarks,):
            raise InvalidInputError(
                f"expected a bearing vector of shape ({self.n_landmarks},), got {v.shape}", field=name
            )
        if not np.all(np.isfinite(v)):
            raise InvalidInputError("bearings must be finite (unseen landmarks are not supported here)", field=name)
        return v

    def _path(self, distance: float, ids: list[int]) -> GeodesicPath:
        idx = np.asarray(ids, dtype=np.int64)
        return GeodesicPath(distance, self.unit, ids, self.vertices[idx], self.positions_[idx])


def build_graph(
    X: ArrayLike,
    *,
    segments: ArrayLike | None = None,
    positions: ArrayLike | None = None,
    method: str = "walk",
    step: float | None = None,
    rng: np.random.Generator | int | None = None,
    n_attach: int = 4,
    **options: Any,
) -> GeodesicGraph:
    """Build a :class:`GeodesicGraph` from training bearings.

    Args:
        X: ``(N, L)`` bearing vectors, radians, finite, in time order.
        segments: ``(N,)`` int stream id per row (consecutive rows of one
            segment are consecutive steps); one segment when ``None``.
        positions: ``(N, 2)`` metres or NaN where unlabelled; used only for the
            metre scale (when ``step`` is not given) and reported on paths.
        method: one of :data:`METHOD_NAMES`.
        step: the robot's step length in metres, if known: lengths in metres.
        rng: generator or seed for the randomised methods (``"paper"``).
        n_attach: vertices a query vector is attached to.
        **options: passed to the method's builder (e.g. ``k``, ``smooth``, ``theta``).
    """
    Xa = np.asarray(X, dtype=np.float64)
    if Xa.ndim != 2 or Xa.shape[0] < 2 or Xa.shape[1] < 2:
        raise InvalidInputError("X must have shape (N, L) with N >= 2 and L >= 2", field="X")
    if not np.all(np.isfinite(Xa)):
        raise InvalidInputError("X must be finite (rows with unseen landmarks are not supported)", field="X")
    n = len(Xa)
    seg = np.zeros(n, dtype=np.int64) if segments is None else np.asarray(segments)
    if seg.shape != (n,) or not np.issubdtype(seg.dtype, np.integer):
        raise InvalidInputError(f"segments must be an int array of shape ({n},)", field="segments")
    pos = np.full((n, 2), np.nan) if positions is None else np.asarray(positions, dtype=np.float64)
    if pos.shape != (n, 2):
        raise InvalidInputError(f"positions must have shape ({n}, 2)", field="positions")
    if step is not None and not step > 0:
        raise InvalidInputError("step must be positive", field="step")
    if n_attach < 1:
        raise InvalidInputError("n_attach must be at least 1", field="n_attach")
    if method not in METHODS:
        raise InvalidInputError(f"unknown graph method {method!r}; choose one of {list(METHOD_NAMES)}", field="method")
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    try:
        parts = METHODS[method](Xa, seg.astype(np.int64), gen, dict(options))
    except TypeError as exc:
        raise InvalidInputError(f"bad option for method {method!r}: {exc}", field="options") from None
    steps_per_unit = parts.steps_per_unit or _steps_from_raw_steps(Xa, seg.astype(np.int64), parts)
    unit: Unit = "steps"
    factor = steps_per_unit
    if step is not None:
        unit, factor = "m", steps_per_unit * float(step)
    else:
        labelled_factor = _metres_from_labels(parts, pos)
        if labelled_factor is not None:
            unit, factor = "m", labelled_factor
    info = dict(parts.info, unit_factor=factor)
    return GeodesicGraph(
        method,
        parts.vertices,
        parts.metrics * factor**2,
        parts.edges,
        parts.weights * factor,
        unit,
        pos,
        n_attach,
        info,
    )


def _steps_from_raw_steps(X: NDArray[np.float64], segments: NDArray[np.int64], parts: GraphParts) -> float:
    """Steps per native unit for builders without their own scale: ``1 / median`` metric length of a raw step."""
    t = consecutive_pairs(segments)
    if len(t) == 0:
        return 1.0
    lengths = metric_lengths(wrapped_residual(X[t + 1], X[t]), parts.metrics[t])
    med = float(np.median(lengths))
    return 1.0 / med if med > 0 else 1.0


def _metres_from_labels(parts: GraphParts, positions: NDArray[np.float64]) -> float | None:
    """Metres per native unit from labelled vertices: median ground/graph ratio over their pairs; None if < 2."""
    labelled = np.flatnonzero(np.all(np.isfinite(positions), axis=1))[:_MAX_LABELLED]
    if len(labelled) < 2:
        return None
    adj = adjacency(len(parts.vertices), parts.edges, parts.weights)
    D = dijkstra(adj, directed=False, indices=labelled)[:, labelled]
    G = np.linalg.norm(positions[labelled][:, None] - positions[labelled][None], axis=2)
    iu = np.triu_indices(len(labelled), 1)
    d, g = D[iu], G[iu]
    ok = np.isfinite(d) & (d > 0) & (g > 0)
    return float(np.median(g[ok] / d[ok])) if np.any(ok) else None
