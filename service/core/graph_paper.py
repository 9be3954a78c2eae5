"""The paper's Section 3, as written: ``G_theta``, then a grid-like subgraph ``H`` by simulated annealing.

``G`` is the complete graph over the training bearing vectors with wrapped
Euclidean edge weights; ``G_theta`` keeps the edges no longer than ``theta``.
``H`` is a union of 4-cycles of ``G_theta`` found by simulated annealing whose
energy is ``sum_v (deg_H(v) - 4)^2`` (a grid has degree 4 everywhere).
Geodesic distance is shortest-path length in ``H``.

Automatic ``theta``: the median over vertices of the distance to the
``theta_k``-th nearest neighbour (default 8), so a typical vertex has about
``theta_k`` candidate neighbours and therefore many 4-cycles to choose from.

The state of the search is a set of selected 4-cycles of ``G_theta`` and
``H`` is the union of their edges, as the paper suggests.  Adding a cycle whose
edges are all in ``H`` already is a no-op (see :func:`cycle_edges_to_add`):
were it selected, the move would be free, redundant cycles would pile up, and
their shared edges could never leave ``H``.

Measured on random-walk data (README, "Geodesic graph and SOM"): ``H`` breaks
into many components and its distances rank worse than plain Euclidean ones.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from .errors import InvalidInputError
from .graph_parts import GraphParts, euclidean_edges, identity_metrics, periodic_tree, tree_query, unique_edges

TARGET_DEGREE = 4


def auto_theta(X: NDArray[np.float64], theta_k: int = 8) -> float:
    """Median wrapped-Euclidean distance (radians) from a vertex to its ``theta_k``-th nearest neighbour."""
    d, _ = tree_query(periodic_tree(X), X, theta_k + 1)
    return float(np.median(d[:, -1]))


def theta_graph(X: NDArray[np.float64], theta: float) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Edges of ``G_theta``: all pairs within wrapped Euclidean ``theta`` -> ``(edges (m, 2), weights (m,))``."""
    pairs = periodic_tree(X).query_pairs(theta, output_type="ndarray").astype(np.int64)
    if len(pairs) == 0:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0)
    return unique_edges(pairs[:, 0], pairs[:, 1], euclidean_edges(X, pairs[:, 0], pairs[:, 1]))


def four_cycles(n: int, edges: NDArray[np.int64], max_cycles: int, rng: np.random.Generator) -> NDArray[np.int64]:
    """4-cycles of the graph as ``(c, 4)`` edge ids (each cycle once); a random ``max_cycles`` of them if more.

    A cycle ``u - a - w - b - u`` is listed once, from its smallest vertex
    ``u`` with ``a < b``; ``w`` is any other common neighbour of ``a`` and ``b``.
    """
    nbrs: list[set[int]] = [set() for _ in range(n)]
    eid: dict[tuple[int, int], int] = {}
    for e, (i, j) in enumerate(edges.tolist()):
        nbrs[i].add(j)
        nbrs[j].add(i)
        eid[(i, j)] = e
    out: list[tuple[int, int, int, int]] = []

    def edge(x: int, y: int) -> int:
        return eid[(x, y) if x < y else (y, x)]

    for u in range(n):
        higher = sorted(v for v in nbrs[u] if v > u)
        for ia, a in enumerate(higher):
            for b in higher[ia + 1 :]:
                for w in nbrs[a] & nbrs[b]:
                    if w > u:
                        out.append((edge(u, a), edge(a, w), edge(w, b), edge(b, u)))
    cycles = np.array(out, dtype=np.int64).reshape(-1, 4)
    if len(cycles) > max_cycles:
        cycles = cycles[np.sort(rng.choice(len(cycles), max_cycles, replace=False))]
    return cycles


def cycle_edges_to_add(cover: NDArray[np.int64], cycle: NDArray[np.int64]) -> NDArray[np.int64]:
    """Edge ids that adding ``cycle`` would insert into ``H`` (``cover[e]`` = selected cycles holding edge ``e``).

    Empty when ``H`` already holds every edge of the cycle: such an add is a
    no-op and the cycle is not selected.
    """
    return cycle[cover[cycle] == 0]


def degree_energy(degrees: NDArray[np.int64]) -> int:
    """Annealing energy ``sum_v (deg(v) - 4)^2``."""
    return int(np.sum((degrees - TARGET_DEGREE) ** 2))


def anneal(
    n: int,
    edges: NDArray[np.int64],
    cycles: NDArray[np.int64],
    rng: np.random.Generator,
    *,
    sweeps: float = 20.0,
    t_start: float = 4.0,
    t_end: float = 0.05,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Simulated annealing over 4-cycles -> ``(selected (c,) bool, in_h (m,) bool)``.

    The state is a set ``S`` of selected cycles; ``H`` is the union of their
    edges (an edge stays while any selected cycle holds it).  A move picks a
    random cycle: a selected one is proposed for removal, an unselected one for
    addition -- unless ``H`` already holds all its edges, in which case the
    move does nothing (selecting it would change no degree, be accepted for
    free, and pile up cycles that pin ``H`` full).  ``sweeps * len(cycles)``
    moves, geometric temperatures from ``t_start`` to ``t_end``, Metropolis
    acceptance on the change in :func:`degree_energy`.
    """
    selected = np.zeros(len(cycles), dtype=bool)
    if len(cycles) == 0:
        return selected, np.zeros(len(edges), dtype=bool)
    ends = edges.tolist()
    cyc = cycles.tolist()
    deg = [0] * n
    cover = [0] * len(edges)
    chosen = [False] * len(cyc)
    n_moves = max(1, int(sweeps * len(cyc)))
    picks = rng.integers(0, len(cyc), size=n_moves).tolist()
    coins = rng.random(n_moves).tolist()
    ratio = (t_end / t_start) ** (1.0 / max(n_moves - 1, 1))
    temp = t_start
    for pick, coin in zip(picks, coins, strict=True):
        temp *= ratio
        c = cyc[pick]
        if chosen[pick]:
            sign, flips = -1, [e for e in c if cover[e] == 1]
        else:
            sign, flips = 1, [e for e in c if cover[e] == 0]
            if not flips:
                continue  # H already holds this cycle: adding it changes nothing
        change: dict[int, int] = {}
        for e in flips:
            i, j = ends[e]
            change[i] = change.get(i, 0) + sign
            change[j] = change.get(j, 0) + sign
        delta = 0
        for v, dv in change.items():
            d0 = deg[v] - TARGET_DEGREE
            delta += (d0 + dv) ** 2 - d0 * d0
        if delta <= 0 or coin < math.exp(-delta / temp):
            for v, dv in change.items():
                deg[v] += dv
            for e in c:
                cover[e] += sign
            chosen[pick] = sign > 0
    selected[:] = chosen
    return selected, np.asarray(cover, dtype=np.int64) > 0


def paper_graph(
    X: NDArray[np.float64],
    rng: np.random.Generator,
    *,
    theta: float | None = None,
    theta_k: int = 8,
    max_cycles: int = 200_000,
    sweeps: float = 20.0,
) -> GraphParts:
    """The paper's ``H`` over bearings ``X`` ``(N, L)`` radians; edge weights wrapped Euclidean (radians)."""
    if theta is not None and not theta > 0:
        raise InvalidInputError("theta must be positive", field="theta")
    n = len(X)
    th = auto_theta(X, theta_k) if theta is None else float(theta)
    g_edges, g_weights = theta_graph(X, th)
    cycles = four_cycles(n, g_edges, max_cycles, rng)
    selected, in_h = anneal(n, g_edges, cycles, rng, sweeps=sweeps)
    edges, weights = g_edges[in_h], g_weights[in_h]
    deg = np.bincount(edges.ravel(), minlength=n)
    info = {
        "theta": th,
        "g_theta_edges": float(len(g_edges)),
        "cycles": float(len(cycles)),
        "selected_cycles": float(selected.sum()),
        "h_edges": float(len(edges)),
        "isolated": float(np.sum(deg == 0)),
        "degree_energy": float(degree_energy(deg)),
    }
    return GraphParts(X.copy(), identity_metrics(n, X.shape[1]), edges, weights, None, info)
