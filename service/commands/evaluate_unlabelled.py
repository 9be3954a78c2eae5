"""``bearloc evaluate-unlabelled``: the geometric measure learned from unlabelled random walks beside the surveyed one.

Defaults: the ``paper`` room (``--site-file FILE`` or ``--landmarks``: any room whose
landmarks have x/y, :mod:`service.commands.world_options`), one walk of
``--n 5000`` steps of ``--step 0.1`` m in time order at ``--noise-deg 2``, 3
seeds; ``--shuffle``: ``--robots 4`` walks interleaved in random order, no time
order; ``--frame robot``: bearings from the robot's heading (no compass).  Prints,
per way of fixing the site's frame (the room's extent; the site document's
landmark x/y), the unlabelled model's cell accuracy and position RMSE on uniform
test points, its landmarks' RMS error (in the room, and after removing the
similarity the method cannot see), its path's RMSE after the same, the scale's
error and the training time, and, side by side, the geometric model surveyed on
a lattice in the same room (:mod:`service.core.evaluate_unlabelled`).

``--json``: ``{"unlabelled": {"accuracy", "position_rmse_m", "landmark_rmse_m",
"seconds", ...}, "surveyed": {"accuracy", "position_rmse_m"},
"unlabelled_site_landmarks": {...}, "config": {...}}``, accuracy in percent,
means over seeds (``"unlabelled"`` is the frame from the room's extent).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np

from service.commands.arg_types import float_in, int_in
from service.commands.world_options import add_world_arguments, world_from_args
from service.core.errors import BearlocError
from service.core.evaluate_unlabelled import (
    UnlabelledConfig,
    UnlabelledExperiment,
    WayResult,
    run_unlabelled_experiment,
)
from service.core.world import World

#: what each way of fixing the frame is called in the table and the JSON
WAY_TITLES = {"room": "unlabelled, frame from the room", "landmarks": "unlabelled, frame from site x/y"}
WAY_KEYS = {"room": "unlabelled", "landmarks": "unlabelled_site_landmarks"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``bearloc evaluate-unlabelled``."""
    add_world_arguments(parser)
    parser.add_argument("--n", type=int_in(50, 200_000), default=5000, help="observations of the walks (default 5000)")
    parser.add_argument("--step", type=float_in(0, 10, low_open=True), default=0.1, help="step length, m (default 0.1)")
    parser.add_argument("--noise-deg", type=float_in(0, 45), default=2.0, help="bearing noise std, degrees (default 2)")
    parser.add_argument("--seeds", type=int_in(1, 100), default=3, help="repetitions, seeds 0..N-1 (default 3)")
    parser.add_argument(
        "--frame",
        choices=("world", "robot"),
        default="world",
        help="world bearings (default) or from the robot's heading",
    )
    parser.add_argument(
        "--shuffle", action="store_true", help="interleave --robots walks in random order: no time order at all"
    )
    parser.add_argument("--robots", type=int_in(1, 100), default=4, help="walks interleaved by --shuffle (default 4)")
    parser.add_argument(
        "--per-side", type=int_in(1, 100), default=16, help="the surveyed lattice per cell, per side (default 16)"
    )
    parser.add_argument(
        "--per-cell", type=int_in(1, 10_000), default=250, help="uniform test points per cell (default 250)"
    )
    parser.add_argument("--json", action="store_true", help="print machine-readable JSON instead of a table")


def _mean(values: tuple[float, ...]) -> float:
    return float(np.mean(values)) if values else float("nan")


def way_json(r: WayResult) -> dict[str, Any]:
    """One way's means over the seeds (and the accuracy's per-seed values)."""
    return {
        "accuracy": round(_mean(r.accuracy), 4),
        "accuracy_per_seed": [round(a, 4) for a in r.accuracy],
        "position_rmse_m": round(_mean(r.position_rmse), 6),
        "landmark_rmse_m": round(_mean(r.landmark_rmse), 6),
        "landmark_shape_rmse_m": round(_mean(r.shape_rmse), 6),
        "path_rmse_m": round(_mean(r.path_rmse), 6),
        "scale_error": round(_mean(r.scale_error), 6),
        "seconds": round(_mean(r.seconds), 4),
        "unknown_rate": round(_mean(r.unknown_rate), 6),
        "half_turned_seeds": r.turned,
    }


def as_json(result: UnlabelledExperiment, config: UnlabelledConfig, world: World) -> dict[str, Any]:
    """The JSON document of ``--json`` (module docs)."""
    doc: dict[str, Any] = {WAY_KEYS[way]: way_json(r) for way, r in result.ways.items()}
    doc["surveyed"] = {
        "accuracy": round(_mean(result.surveyed_accuracy), 4),
        "position_rmse_m": round(_mean(result.surveyed_rmse), 6),
    }
    doc["failures"] = {WAY_KEYS[w]: f for w, f in result.failures.items() if f}
    doc["config"] = {
        "room": world.name,
        "n": config.n,
        "step": config.step,
        "noise_deg": config.noise_deg,
        "seeds": len(config.seeds),
        "frame": config.frame,
        "shuffle": config.shuffle,
        "robots": config.robots if config.shuffle else 1,
    }
    return doc


def format_table(result: UnlabelledExperiment, config: UnlabelledConfig, world: World) -> str:
    """The human-readable report."""
    walks = f"{config.robots} walks interleaved, no time order" if config.shuffle else "one walk in time order"
    lines = [
        f"world {world.name!r}: {world.cols} x {world.rows} cells, {world.n_landmarks} landmarks; {config.n} "
        f"observations ({walks}), step {config.step:g} m, noise {config.noise_deg:g} deg, {config.frame} frame, "
        f"{len(config.seeds)} seeds; test {config.per_cell}/cell",
        "",
        f"{'model':<34} {'accuracy %':>10} {'RMSE m':>8} {'landmarks m':>11} {'shape m':>8} {'path m':>7} "
        f"{'scale err':>9} {'train s':>7}",
    ]
    for way, r in result.ways.items():
        lines.append(
            f"{WAY_TITLES[way]:<34} {_mean(r.accuracy):10.2f} {_mean(r.position_rmse):8.4f} "
            f"{_mean(r.landmark_rmse):11.4f} {_mean(r.shape_rmse):8.4f} {_mean(r.path_rmse):7.4f} "
            f"{100 * _mean(r.scale_error):+8.2f}% {_mean(r.seconds):7.2f}"
            + (f"   half-turned in {r.turned} of {len(r.accuracy)} seeds" if r.turned else "")
        )
    lines.append(
        f"{'surveyed on a lattice':<34} {_mean(result.surveyed_accuracy):10.2f} {_mean(result.surveyed_rmse):8.4f}"
    )
    for way, fails in result.failures.items():
        for line in fails:
            lines.append(f"{WAY_TITLES[way]} failed: {line}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run the experiment and print the table (or JSON); 2 on bad options."""
    try:
        world = world_from_args(args)
        config = UnlabelledConfig(
            n=args.n,
            step=args.step,
            noise_deg=args.noise_deg,
            seeds=tuple(range(args.seeds)),
            frame=args.frame,
            shuffle=args.shuffle,
            robots=args.robots,
            per_side=args.per_side,
            per_cell=args.per_cell,
        )
        result = run_unlabelled_experiment(world, config)
    except BearlocError as err:
        print(f"bearloc evaluate-unlabelled: {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(as_json(result, config, world), indent=2))
    else:
        print(format_table(result, config, world))
    return 0
