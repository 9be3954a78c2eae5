"""The ``evaluate-graph`` experiment as pure functions: how well each metric tracks ground distance.

One run simulates a reflecting random walk of ``n`` steps (one noisy
observation per step) in a world, then, per distance method:

* ``euclidean``: wrapped Euclidean distance in bearing space (no graph);
* ``knn``: Isomap-style kNN geodesic (:mod:`.graph_knn`);
* ``paper``: the paper's ``H`` by annealing (:mod:`.graph_paper`);
* ``walk``: the walk-metric geodesic (:mod:`.graph_walk`),

scores random pairs of training observations: Spearman correlation of the
distance with the true ground distance, and the median relative error after
one fitted scale factor (the factor minimising it).  Disconnected pairs (only
``paper`` has them) rank as the largest distances and count as 100 % error.
``seconds`` is the build time (graph and all-pairs distances).

Then per SOM (a rows x cols map, rows/cols of the world's cell grid): the
Euclidean SOM on bearings, and the geodesic SOM on each graph.  Each neuron's
ground centroid (mean true position of its training points) is matched to a
cell centre (Hungarian assignment); ``spread`` is the mean matched distance in
cell units, ``purity`` the share of points whose neuron is matched to their
own cell.  Labels are used only to score, never to build.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment
from scipy.stats import spearmanr

from .angles import wrapped_residual
from .graph import GeodesicGraph, build_graph
from .som import EuclideanSOM, GeodesicSOM
from .walk import random_walk
from .world import World, noisy_bearings

GRAPH_METHODS: tuple[str, ...] = ("knn", "paper", "walk")
DISTANCE_METHODS: tuple[str, ...] = ("euclidean", *GRAPH_METHODS)


@dataclass(frozen=True)
class GraphExperimentConfig:
    """One ``evaluate-graph`` setup.

    Attributes:
        n: observations (steps) per walk.
        step: step length, metres.
        noise_deg: bearing noise std, degrees.
        seeds: seeds, one walk each; results are averaged.
        pairs: random pairs scored per seed.
        methods: distance methods to run (subset of :data:`DISTANCE_METHODS`).
    """

    n: int = 2000
    step: float = 0.1
    noise_deg: float = 2.0
    seeds: tuple[int, ...] = (0, 1)
    pairs: int = 5000
    methods: tuple[str, ...] = DISTANCE_METHODS


@dataclass
class SeedResult:
    """Scores of one seed: ``methods[name] = {spearman, mre, seconds, ...}``, ``som[name] = {spread, purity}``."""

    methods: dict[str, dict[str, float]] = field(default_factory=dict)
    som: dict[str, dict[str, float]] = field(default_factory=dict)


def simulate_walk(
    world: World, n: int, step: float, noise_deg: float, seed: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(bearings (n, L) radians, positions (n, 2) metres)`` of one noisy random walk, reproducible by ``seed``."""
    rng = np.random.default_rng(seed)
    positions = random_walk(world, n, step, rng)
    return noisy_bearings(world, positions, np.deg2rad(noise_deg), rng), positions


def random_pairs(n: int, count: int, rng: np.random.Generator) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """``count`` random index pairs ``(i, j)`` with ``i != j``."""
    i = rng.integers(0, n, size=count)
    j = (i + rng.integers(1, n, size=count)) % n
    return i.astype(np.int64), j.astype(np.int64)


def fitted_mre(d: NDArray[np.float64], g: NDArray[np.float64]) -> float:
    """Median relative error ``|k d - g| / g`` at the scale ``k`` minimising it (candidates: ratio quantiles)."""
    fin = np.isfinite(d) & (d > 0) & (g > 0)
    if not fin.any():
        return 1.0
    ratios = g[fin] / d[fin]
    best = np.inf
    for k in np.quantile(ratios, np.linspace(0.05, 0.95, 181)):
        err = np.where(fin, np.abs(k * np.where(fin, d, 0.0) - g) / g, 1.0)
        best = min(best, float(np.median(err)))
    return best


def rank_scores(d: NDArray[np.float64], g: NDArray[np.float64]) -> dict[str, float]:
    """``{spearman, mre, connected}`` of distances ``d`` against ground distances ``g`` (inf = disconnected)."""
    fin = np.isfinite(d)
    ranked = np.where(fin, d, np.nanmax(np.where(fin, d, np.nan)) * 10 if fin.any() else 1.0)
    rho = float(spearmanr(ranked, g).statistic)
    return {"spearman": rho, "mre": fitted_mre(d, g), "connected": float(fin.mean())}


def unit_ratio(graph: GeodesicGraph, d: NDArray[np.float64], g: NDArray[np.float64]) -> float:
    """Median ground / graph distance over finite pairs: 1.0 when the graph's metres are right."""
    fin = np.isfinite(d) & (d > 0)
    return float(np.median(g[fin] / d[fin])) if graph.unit == "m" and fin.any() else float("nan")


def som_scores(world: World, labels: NDArray[np.int64], positions: NDArray[np.float64]) -> dict[str, float]:
    """``{spread, purity}`` of 1-based neuron ``labels`` of points at ``positions`` (see the module docstring)."""
    k = world.n_cells
    cw, ch = world.cell_size
    centroids = np.full((k, 2), np.nan)
    for neuron in range(k):
        mine = labels == neuron + 1
        if mine.any():
            centroids[neuron] = positions[mine].mean(axis=0)
    centres = world.cell_centres()
    diff = (centroids[:, None, :] - centres[None, :, :]) / np.array((cw, ch))
    cost = np.linalg.norm(diff, axis=2)
    empty_cost = float(np.hypot(world.cols, world.rows))  # an empty neuron is as far as can be
    cost = np.where(np.isnan(cost), empty_cost, cost)
    rows, cols = linear_sum_assignment(cost)
    cell_of_neuron = np.empty(k, dtype=np.int64)
    cell_of_neuron[rows] = cols + 1
    purity = float(np.mean(cell_of_neuron[labels - 1] == world.cell_of(positions)))
    return {"spread": float(cost[rows, cols].mean()), "purity": purity}


def _timed(fn: Callable[[], GeodesicGraph]) -> tuple[GeodesicGraph, float]:
    t0 = time.perf_counter()
    graph = fn()
    _ = graph.distances_
    return graph, time.perf_counter() - t0


def evaluate_seed(world: World, config: GraphExperimentConfig, seed: int) -> SeedResult:
    """All methods and SOMs on one simulated walk."""
    X, P = simulate_walk(world, config.n, config.step, config.noise_deg, seed)
    i, j = random_pairs(config.n, config.pairs, np.random.default_rng(seed + 10_000))
    g = np.linalg.norm(P[i] - P[j], axis=1)
    out = SeedResult()
    if "euclidean" in config.methods:
        t0 = time.perf_counter()
        d = np.linalg.norm(wrapped_residual(X[i], X[j]), axis=1)
        out.methods["euclidean"] = {**rank_scores(d, g), "seconds": time.perf_counter() - t0}
        som = EuclideanSOM(world.rows, world.cols, random_seed=seed).fit(X)
        out.som["euclidean"] = som_scores(world, som.labels_, P)
    for method in GRAPH_METHODS:
        if method not in config.methods:
            continue
        graph, seconds = _timed(lambda m=method: build_graph(X, method=m, step=config.step, rng=seed))  # type: ignore[misc]
        d = graph.distances_[i, j]
        out.methods[method] = {**rank_scores(d, g), "seconds": seconds, "unit_ratio": unit_ratio(graph, d, g)}
        gsom = GeodesicSOM(world.rows, world.cols, random_seed=seed).fit(graph)
        out.som[method] = som_scores(world, gsom.labels_, P)
    return out


def mean_results(results: list[SeedResult]) -> dict[str, dict[str, dict[str, float]]]:
    """Average each number over seeds -> ``{"methods": {NAME: {...}}, "som": {NAME: {...}}}``."""

    def avg(rows: list[dict[str, dict[str, float]]]) -> dict[str, dict[str, float]]:
        names = rows[0].keys()
        return {n: {k: float(np.mean([r[n][k] for r in rows])) for k in rows[0][n]} for n in names}

    return {"methods": avg([r.methods for r in results]), "som": avg([r.som for r in results])}


def run_graph_experiment(world: World, config: GraphExperimentConfig) -> dict[str, dict[str, dict[str, float]]]:
    """The whole experiment: every seed of ``config``, averaged (see :func:`mean_results`)."""
    return mean_results([evaluate_seed(world, config, s) for s in config.seeds])
