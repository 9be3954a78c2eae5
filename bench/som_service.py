"""Benchmark: the SOM model part in the service, on real engines over SQLite files in a temporary folder.

For each walk (paper preset, 2000 observations, 0.1 m steps, 2 degrees noise,
default settings: 3 x 5 neurons, graph of the newest 2000 observations):

* **unlabelled** -- a SOM-only model: training time (graph + SOM + neuron
  classifier, i.e. what a background rebuild costs), SOM purity against the
  true cells (known to the benchmark, never to the service), and how often a
  fresh noisy query's ``neuron`` is the neuron its true position's training
  neighbours belong to (purity of answers: the majority cell of the answered
  neuron is the query's true cell);
* **5 % surveyed** -- the same walk with every 20th observation carrying its
  position (too few for a full labelled cell model): the SOM calibrated to the
  room answers ``cell`` and ``position`` for fresh queries;
* **hot path** -- a localize call of 200 queries, and 200 calls of one query each
  (the service's usual case: one zenoh or REST query), with the SOM part against
  the same snapshot without it (the ratios are the cost of the ``neuron`` fields).

Run with ``.venv/bin/python -m bench.som_service`` from the repository root (``--seeds N``).
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from service import wire
from service.core.errors import BearlocError
from service.core.stats import CellStats
from service.core.walk import random_walk
from service.core.world import noisy_bearings, paper_world
from service.engine import Engine
from service.localize import Localizer, estimate_model
from service.settings import Settings
from service.snapshot import Snapshot
from service.store import Store

WORLD = paper_world()
N, STEP, NOISE = 2000, 0.1, np.deg2rad(2.0)


def _observations(X: NDArray[np.float64], positions: NDArray[np.float64], every: int | None) -> list[wire.Observation]:
    out = []
    for i, row in enumerate(X):
        pos = None
        if every is not None and i % every == 0:
            pos = wire.Position(x=float(positions[i, 0]), y=float(positions[i, 1]))
        out.append(wire.Observation(robot_id="walker", t=float(i), bearings=[float(b) for b in row], position=pos))
    return out


def _purity(neurons: NDArray[np.int64], cells: NDArray[np.int64]) -> float:
    return sum(int(np.bincount(cells[neurons == k]).max()) for k in np.unique(neurons)) / len(neurons)


def _timed(fn: object, repeat: int = 20) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()  # type: ignore[operator]
        best = min(best, time.perf_counter() - t0)
    return best


def run_seed(seed: int, folder: Path) -> dict[str, float]:
    """Figures for one walk."""
    rng = np.random.default_rng(seed)
    P = random_walk(WORLD, N, STEP, rng)
    X = noisy_bearings(WORLD, P, NOISE, rng)
    Pq = rng.uniform((0, 0), (WORLD.width, WORLD.height), size=(200, 2))
    Q = noisy_bearings(WORLD, Pq, NOISE, rng)
    queries = [wire.LocalizeQuery(bearings=list(map(float, q))) for q in Q]
    cells, q_cells = WORLD.cell_of(P), WORLD.cell_of(Pq)
    out: dict[str, float] = {}
    for name, every in (("unlabelled", None), ("surveyed", 20)):
        settings = Settings(store={"path": folder / f"{name}-{seed}.db"}, zenoh={"enabled": False})  # type: ignore[arg-type]
        store = Store(settings.store.path)
        engine = Engine(store, settings)
        engine.start()
        try:
            engine.observe_many(_observations(X, P, every))
            t0 = time.perf_counter()
            trained = engine.train(wire.TrainRequest())
            out[f"{name}_train_s"] = time.perf_counter() - t0
            snap = engine.snapshot
            assert snap is not None and snap.som is not None
            labels = snap.som.som.labels_
            # the SOM's own answers (a survey this sparse may still make a cell or two usable for the cell model)
            est = _som_answers(snap, queries, settings.model.unknown_level)
            out[f"{name}_has_cells"] = float("cells" in trained.parts)
            answered = np.array([e.neuron for e in est], dtype=np.int64)
            majority = np.array(
                [np.bincount(cells[labels == k], minlength=WORLD.n_cells + 1).argmax() for k in answered]
            )
            if name == "unlabelled":
                out["purity"] = _purity(labels, cells)
                out["answer_purity"] = float(np.mean(majority == q_cells))
                out["unknown"] = float(np.mean([e.unknown for e in est]))
            else:
                err = [
                    np.hypot(e.position.x - x, e.position.y - y)
                    for e, (x, y) in zip(est, Pq, strict=True)
                    if e.position
                ]
                out["cell_hits"] = float(np.mean([e.cell == c for e, c in zip(est, q_cells, strict=True)]))
                out["median_error_m"] = float(np.median(err))
        finally:
            engine.close()
            store.close()
    # hot path: a cells + graph + som model from a labelled copy, with and without its SOM part
    settings = Settings(store={"path": folder / f"cells-{seed}.db"}, zenoh={"enabled": False})  # type: ignore[arg-type]
    store = Store(settings.store.path)
    engine = Engine(store, settings)
    engine.start()
    try:
        engine.observe_many(_observations(X, P, 1))
        engine.train(wire.TrainRequest())
        snap = engine.snapshot
        assert snap is not None and snap.som is not None
        level = settings.model.unknown_level
        with_som = Localizer(snap, "mahalanobis", level)
        without = Localizer(dataclasses.replace(snap, som=None), "mahalanobis", level)  # the same model, no SOM part
        with_som_s, without_s = _timed(lambda: with_som.answer(queries)), _timed(lambda: without.answer(queries))
        out["batch_ms_with_som"], out["batch_ms_without"] = 1e3 * with_som_s, 1e3 * without_s
        singles = [[q] for q in queries]
        one_with = _timed(lambda: [with_som.answer(one) for one in singles])
        one_without = _timed(lambda: [without.answer(one) for one in singles])
        out["single_us_with_som"] = 1e6 * one_with / len(singles)
        out["single_us_without"] = 1e6 * one_without / len(singles)
    finally:
        engine.close()
        store.close()
    return out


def _som_answers(snap: Snapshot, queries: list[wire.LocalizeQuery], level: float) -> list[wire.Estimate]:
    """The SOM part's own answers to ``queries``: those of the same model without its cell statistics."""
    w = snap.world
    som_only = Snapshot.build(
        w, CellStats.empty(w.n_cells, w.n_landmarks), snap.options, graph=snap.graph, som=snap.som, meta=snap.meta
    )
    answers = Localizer(som_only, "mahalanobis", level).answer(queries)
    return [estimate_model(a) for a in answers if not isinstance(a, BearlocError)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=2, help="walks to average over")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        rows = [run_seed(seed, Path(tmp)) for seed in range(args.seeds)]
    for key in rows[0]:
        values = [r[key] for r in rows]
        print(f"{key:>20}: {np.mean(values):.3f}  (per walk: {', '.join(f'{v:.3f}' for v in values)})")
    ratio = np.mean([r["batch_ms_with_som"] / r["batch_ms_without"] for r in rows])
    print(f"{'hot-path ratio':>20}: {ratio:.2f}x  (200 queries answered with the SOM part / without)")
    single = np.mean([r["single_us_with_som"] / r["single_us_without"] for r in rows])
    print(f"{'one-query ratio':>20}: {single:.2f}x  (one query per call, with the SOM part / without)")


if __name__ == "__main__":
    main()
