"""Micro-benchmark of the geometric measure's compiled per-query path: ``python -m service.core.geometric_timing``.

Trains the measure on a noisy lattice survey of a room (the paper room, and a
10 x 10-cell room with 8 landmarks), then times one query per call of the
locator (the service's case: one vector, dispatcher included) in both frames,
against the Mahalanobis locator of the same survey.  Prints microseconds per
query (the median of several repeats).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from .bearing_frames import to_robot
from .classifier import CellClassifier
from .geometric import train_geometric
from .world import World, noisy_bearings, paper_world


def rooms() -> list[World]:
    """The paper room (15 cells, 4 landmarks) and a 10 x 10 m room of 100 cells with 8 landmarks around it."""
    ring = [(-1, -1), (5, -1.5), (11, -1), (11.5, 5), (11, 11), (5, 11.5), (-1, 11), (-1.5, 5)]
    return [paper_world(), World(10.0, 10.0, 10, 10, np.array(ring, dtype=np.float64), "ring-100")]


def per_query_us(call: object, rows: np.ndarray, repeats: int = 5) -> float:
    """Median over ``repeats`` of the mean microseconds per one-row call of ``call(row)`` over ``rows``."""
    assert callable(call)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(rows.shape[0]):
            call(rows[i : i + 1])
        times.append((time.perf_counter() - t0) / rows.shape[0] * 1e6)
    return float(np.median(times))


def main(argv: list[str] | None = None) -> int:
    """Print the per-query timings."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--queries", type=int, default=2000)
    parser.add_argument("--noise-deg", type=float, default=0.5)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    noise = float(np.deg2rad(args.noise_deg))
    print(
        f"{'room':<10} {'cells':>5} {'landmarks':>9} {'geometric world us':>19} {'robot us':>9} {'mahalanobis us':>15}"
    )
    for world in rooms():
        xy, cells = world.lattice_positions(8)
        X = noisy_bearings(world, xy, noise, rng)
        model = train_geometric(X, xy, world).model
        locate = model.locator()
        test_xy, _ = world.random_positions(max(args.queries // world.n_cells, 1), rng)
        Q = np.ascontiguousarray(noisy_bearings(world, test_xy, noise, rng))
        R = np.ascontiguousarray(to_robot(Q, rng.uniform(-np.pi, np.pi, Q.shape[0])))
        deg = np.zeros(1, dtype=np.bool_)
        locate(Q[:1], deg, False)  # compiled and warm
        world_us = per_query_us(lambda row, f=locate, d=deg: f(row, d, False), Q)
        robot_us = per_query_us(lambda row, f=locate, d=deg: f(row, d, True), R)
        maha = CellClassifier(world.n_cells).fit(X, cells).locator("mahalanobis", 1e-3)
        centres = np.ascontiguousarray(world.cell_centres())
        maha(Q[:1], deg, centres)
        maha_us = per_query_us(lambda row, f=maha, d=deg, c=centres: f(row, d, c), Q)
        print(
            f"{world.name:<10} {world.n_cells:>5} {world.n_landmarks:>9} {world_us:>19.2f} {robot_us:>9.2f} "
            f"{maha_us:>15.2f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
