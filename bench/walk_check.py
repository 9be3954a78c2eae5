"""Calibration of the geodesic graph's walk test (:mod:`service.core.graph_walk_check`).

Simulates streams of complete bearing vectors in two rooms -- the paper's
(3 x 5 m, 15 cells, 4 landmarks) and a 6 x 4 m lab (8 x 12 cells, 5
landmarks) -- at bearing noise 0-2 degrees and steps 0.05-0.5 m, and prints
the walk test's ``ratio`` (median consecutive step over median pair distance)
and verdict per kind of stream:

* must pass: random walks (turn std 0.2-1.0 rad), and surveys posted cell after
  cell (``sim_robot.survey.survey_observations``'s order);
* must fail: the same surveys shuffled, two or three walks interleaved under one
  id, a robot standing still (noise only), a robot vibrating 1 cm around one spot.

For each kind it prints the lowest and highest ratio seen and how many streams
got the wrong verdict; the margins are the distance of those extremes from
``MAX_STEP_RATIO``.  Run with ``.venv/bin/python -m bench.walk_check``
(``--quick``: fewer seeds and lengths).  The numbers of the last run are in
docs/science.md.
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from collections.abc import Iterator

import numpy as np
from numpy.typing import NDArray

from service.core.graph_walk_check import MAX_LAG_RATIO, MAX_STEP_RATIO, check_stream
from service.core.walk import random_walk
from service.core.world import World, noisy_bearings, paper_world

#: the 6 x 4 m lab of the sites tests, its fifth landmark placed
LAB = World(
    6.0,
    4.0,
    8,
    12,
    np.array([(-0.5, 1.0), (-0.5, 3.0), (6.5, 1.0), (6.5, 3.0), (3.0, 4.8)]),
    "lab",
)

NOISES_DEG = (0.0, 0.5, 1.0, 2.0)
STEPS_M = (0.05, 0.1, 0.2, 0.5)
PASS = ("walk", "cell-by-cell survey")


def streams(
    world: World, n: int, noise: float, step: float, rng: np.random.Generator
) -> Iterator[tuple[str, NDArray[np.float64]]]:
    """``(kind, X (n, L))`` of every kind of stream for one setting."""
    for turn in (0.2, 0.5, 1.0):
        yield "walk", noisy_bearings(world, random_walk(world, n, step, rng, turn_std=turn), noise, rng)
    per_cell = -(-n // world.n_cells)  # at least n rows
    xy, _ = world.random_positions(per_cell, rng)
    survey = noisy_bearings(world, xy, noise, rng)
    yield "cell-by-cell survey", survey
    yield "shuffled survey", survey[rng.permutation(len(survey))]
    for k in (2, 3):
        walks = [noisy_bearings(world, random_walk(world, n // k, step, rng), noise, rng) for _ in range(k)]
        m = min(len(w) for w in walks)
        yield f"{k} walks interleaved", np.stack([w[:m] for w in walks], axis=1).reshape(k * m, -1)
    spot = rng.uniform((0, 0), (world.width, world.height))
    if noise > 0:
        yield "still (noise only)", noisy_bearings(world, np.tile(spot, (n, 1)), noise, rng)
        jitter = spot + rng.normal(0.0, 0.01, size=(n, 2))
        yield "vibrating 1 cm", noisy_bearings(world, jitter, noise, rng)
    else:
        yield "still (noise only)", noisy_bearings(world, np.tile(spot, (n, 1)), 0.0, rng)


def _range(values: list[float]) -> str:
    """``"lo-hi"`` of the finite values (``"nan"`` when none)."""
    arr = np.array(values)
    finite = arr[np.isfinite(arr)]
    return f"{finite.min():.3f}-{finite.max():.3f}" if finite.size else "nan"


def main() -> None:
    """Print the ratio range and the wrong verdicts per kind of stream."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else "")
    parser.add_argument("--quick", action="store_true", help="2 seeds, lengths 50 and 400")
    args = parser.parse_args()
    seeds = range(2) if args.quick else range(4)
    lengths = (50, 400) if args.quick else (50, 100, 200, 400, 2000)
    ratios: dict[str, list[float]] = defaultdict(list)
    lag_ratios: dict[str, list[float]] = defaultdict(list)
    wrong: dict[str, list[str]] = defaultdict(list)
    verdicts: dict[str, set[str]] = defaultdict(set)
    for world in (paper_world(), LAB):
        for noise_deg in NOISES_DEG:
            for step in STEPS_M:
                for n in lengths:
                    for seed in seeds:
                        rng = np.random.default_rng(seed)
                        for kind, X in streams(world, n, np.deg2rad(noise_deg), step, rng):
                            c = check_stream(X)
                            group = f"{kind} ({'< 100' if len(X) < 100 else '>= 100'} rows)"
                            ratios[group].append(c.ratio)
                            lag_ratios[group].append(c.lag_ratio)
                            verdicts[group].add(c.verdict)
                            if (kind in PASS) != c.is_walk:
                                where = f"{world.name} {noise_deg} deg {step} m n={n} seed {seed}"
                                wrong[kind].append(f"{where}: ratio {c.ratio:.3f} {c.verdict}")
    print(f"MAX_STEP_RATIO = {MAX_STEP_RATIO}, MAX_LAG_RATIO = {MAX_LAG_RATIO}")
    print(f"{'stream':36s} {'must':6s} {'ratio range':>14s} {'lag ratio range':>16s}  verdicts")
    for group in sorted(ratios):
        must = "pass" if group.split(" (")[0] in PASS else "fail"
        spans = f"{_range(ratios[group]):>14s} {_range(lag_ratios[group]):>16s}"
        print(f"{group:36s} {must:6s} {spans}  {sorted(verdicts[group])}")
    for kind, items in wrong.items():
        print(f"{kind}: {len(items)} wrong verdicts")
        for item in items[:5]:
            print(f"  {item}")


if __name__ == "__main__":
    main()
