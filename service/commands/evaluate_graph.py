"""``bearloc evaluate-graph``: how well each geodesic metric, and each SOM on it, tracks the ground.

Simulates random walks in the ``paper`` preset, or any site with
``--site-file FILE`` (one noisy observation per step) and prints, per
distance method (``euclidean`` in bearing space, the ``knn`` geodesic, the
``paper``'s annealed ``H``, the ``walk`` metric): the Spearman correlation
with true ground distance over random pairs, the median relative error after
one fitted scale factor, and the build time; per SOM: the spread of neuron
centroids from the ideal cell centres (cell units) and the purity.  ``--json`` prints
``{"methods": {NAME: {"spearman", "mre", "seconds", ...}}, "som": {NAME: {"spread", "purity"}}, "config": {...}}``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from service.commands.arg_types import float_in, int_in
from service.commands.world_options import add_world_arguments, world_from_args
from service.core.errors import BearlocError, InvalidInputError
from service.core.graph_eval import DISTANCE_METHODS, GraphExperimentConfig, run_graph_experiment


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``bearloc evaluate-graph``."""
    add_world_arguments(parser)
    parser.add_argument("--n", type=int_in(50, 5000), default=2000, help="observations (steps) per walk (default 2000)")
    parser.add_argument(
        "--step", type=float_in(0, 10, low_open=True), default=0.1, help="step length, metres (default 0.1)"
    )
    parser.add_argument("--noise-deg", type=float_in(0, 90), default=2.0, help="bearing noise std, degrees (default 2)")
    parser.add_argument("--seeds", type=int_in(1, 100), default=2, help="number of walks, seeds 0..N-1 (default 2)")
    parser.add_argument(
        "--pairs", type=int_in(10, 1_000_000), default=5000, help="random pairs scored per walk (default 5000)"
    )
    parser.add_argument(
        "--methods",
        default=",".join(DISTANCE_METHODS),
        help=f"comma-separated subset of {','.join(DISTANCE_METHODS)} (default: all)",
    )
    parser.add_argument("--json", action="store_true", help="print machine-readable JSON instead of a table")


def config_from_args(args: argparse.Namespace) -> GraphExperimentConfig:
    """The experiment setup named by the options; clear errors for bad values."""
    if args.n < 50:
        raise InvalidInputError("--n must be at least 50", field="n")
    if args.seeds < 1:
        raise InvalidInputError("--seeds must be at least 1", field="seeds")
    if args.pairs < 10:
        raise InvalidInputError("--pairs must be at least 10", field="pairs")
    if not args.step > 0 or args.noise_deg < 0:
        raise InvalidInputError("--step must be positive and --noise-deg non-negative", field="step")
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    unknown = [m for m in methods if m not in DISTANCE_METHODS]
    if unknown or not methods:
        raise InvalidInputError(f"unknown methods {unknown}; choose from {list(DISTANCE_METHODS)}", field="methods")
    return GraphExperimentConfig(
        n=args.n,
        step=args.step,
        noise_deg=args.noise_deg,
        seeds=tuple(range(args.seeds)),
        pairs=args.pairs,
        methods=methods,
    )


def format_table(results: dict[str, dict[str, dict[str, float]]], config: GraphExperimentConfig) -> str:
    """The human-readable report."""
    lines = [
        f"random walk: n={config.n}, step={config.step} m, noise={config.noise_deg} deg, "
        f"seeds={len(config.seeds)}, pairs={config.pairs}",
        "",
        f"{'method':<10} {'spearman':>9} {'mre':>7} {'connected':>10} {'build s':>8} {'unit ratio':>11}",
    ]
    for name, r in results["methods"].items():
        ratio = r.get("unit_ratio", float("nan"))
        ratio_text = "-" if ratio != ratio else f"{ratio:.3f}"
        lines.append(
            f"{name:<10} {r['spearman']:>9.3f} {r['mre']:>7.3f} {r['connected']:>10.3f} "
            f"{r['seconds']:>8.2f} {ratio_text:>11}"
        )
    lines += ["", f"{'SOM':<10} {'spread':>9} {'purity':>7}"]
    for name, r in results["som"].items():
        lines.append(f"{name:<10} {r['spread']:>9.3f} {r['purity']:>7.3f}")
    lines += [
        "",
        "spread: mean distance (cells) of neuron ground centroids from matched cell centres; "
        "purity: share of points on their own cell's neuron.",
        "unit ratio: median true/graph distance when the graph reports metres (1.0 = scale right).",
    ]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run the experiment and print it; exit 2 on a bad option."""
    try:
        config = config_from_args(args)
        world = world_from_args(args)
        results = run_graph_experiment(world, config)
    except BearlocError as exc:
        print(f"bearloc evaluate-graph: {exc}", file=sys.stderr)
        return 2
    if args.json:
        doc = {
            **results,
            "config": {
                "n": config.n,
                "step": config.step,
                "noise_deg": config.noise_deg,
                "seeds": list(config.seeds),
                "pairs": config.pairs,
            },
        }
        print(json.dumps(_finite_or_null(doc), indent=2, allow_nan=False))
    else:
        print(format_table(results, config))
    return 0


def _finite_or_null(value: object) -> object:
    """``value`` with every NaN/inf float replaced by ``None`` (strict JSON has no NaN)."""
    if isinstance(value, dict):
        return {k: _finite_or_null(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite_or_null(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
