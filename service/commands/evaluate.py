"""``bearloc evaluate``: the paper's cell-accuracy table (Section 2).

Defaults reproduce the paper: the ``paper`` preset (``--site-file FILE``: any
site whose landmarks have x/y; :mod:`service.commands.world_options`), a
16 x 16 training lattice per cell (256, "about 250" observations), 250 random
test points per cell and 10 seeds, noise-free bearings.  Prints, per measure, the accuracy (percent) as
mean +- std over seeds and the most confused cell pairs; ``--json`` prints
``{"euclidean": {"mean": ..., "std": ..., "per_seed": [...], "most_confused": [...]}, ...}``;
``--sweep`` prints the markdown table of the README (noise levels x training layouts).

``--geometric`` adds the geometric measure (landmarks learned from the training
survey), each measure's position RMSE (the cell measures' position: the
probability-weighted cell centre) and the limits of the true geometry on the same
test points: the Bayes limit and the Cramér-Rao bound
(:mod:`service.core.evaluate_geometric`).  ``--frame robot`` (implies
``--geometric``) asks with robot-frame bearings: random headings, the cell
measures on heading-invariant features, the geometric measure estimating the
heading too.  ``--json`` then adds ``"geometric": {"mean", "std", "per_seed",
"position_rmse_m", ...}``, ``"position_rmse_m"`` to every measure,
``"bayes_limit": {"mean", "std", "per_seed"}`` and ``"crb_rmse_m"``;
``--sweep --geometric`` prints the table of noise 0 / 0.1 / 0.5 / 1 / 2 deg x
world / robot frame of every measure with the limits.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace

from service.commands.arg_types import float_in, int_in
from service.commands.world_options import add_world_arguments, is_paper_setting, world_from_args
from service.core.errors import BearlocError, InvalidInputError
from service.core.evaluate import ExperimentConfig, MeasureResult, most_confused, run_experiment
from service.core.evaluate_geometric import ALL_MEASURES, GeometricExperiment, run_geometric_experiment
from service.core.world import World

PAPER_ACCURACY = {"euclidean": 92.17, "naive_bayes": 97.14, "mahalanobis": 99.32}
SWEEP_NOISE_DEG = (0.0, 0.1, 0.5, 2.0)
MEASURE_TITLES = {"euclidean": "Euclidean", "naive_bayes": "Naive Bayes", "mahalanobis": "Mahalanobis"}
GEOMETRIC_SWEEP_NOISE_DEG = (0.0, 0.1, 0.5, 1.0, 2.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``bearloc evaluate``."""
    add_world_arguments(parser)
    parser.add_argument(
        "--noise-deg", type=float_in(0, 180), default=0.0, help="bearing noise std, degrees (default 0)"
    )
    parser.add_argument(
        "--train", choices=("lattice", "random"), default="lattice", help="training points per cell (default lattice)"
    )
    parser.add_argument(
        "--per-side", type=int_in(1, 200), default=16, help="training lattice side per cell (default 16 = 256)"
    )
    parser.add_argument(
        "--per-cell", type=int_in(1, 100_000), default=250, help="random test points per cell (default 250)"
    )
    parser.add_argument(
        "--seeds", type=int_in(1, 1000), default=10, help="number of repetitions, seeds 0..N-1 (default 10)"
    )
    parser.add_argument(
        "--reg", type=float_in(0, 1), default=None, help="covariance ridge, rad² (default: the classifier's)"
    )
    parser.add_argument(
        "--top", type=int_in(0, 1000), default=3, help="confused cell pairs to list per measure (default 3)"
    )
    parser.add_argument(
        "--geometric",
        action="store_true",
        help="add the geometric measure, position RMSE per measure, the Bayes limit and the Cramér-Rao bound",
    )
    parser.add_argument(
        "--frame",
        choices=("world", "robot"),
        default="world",
        help="bearings from the room's x axis (world, default) or from the robot's heading "
        "(robot; implies --geometric)",
    )
    parser.add_argument("--json", action="store_true", help="print machine-readable JSON instead of a table")
    parser.add_argument(
        "--sweep",
        action="store_true",
        help=f"print a markdown table over noise {', '.join(f'{n:g}' for n in SWEEP_NOISE_DEG)} deg "
        "x lattice/random training instead (ignores --noise-deg and --train)",
    )


def as_json(results: dict[str, MeasureResult], top: int) -> dict[str, dict[str, object]]:
    """The JSON document of ``--json``: accuracies in percent, confused pairs as ``[true, predicted, count]``."""
    return {
        metric: {
            "mean": round(r.mean, 4),
            "std": round(r.std, 4),
            "per_seed": [round(a, 4) for a in r.per_seed],
            "most_confused": [list(p) for p in most_confused(r.confusion, top)],
        }
        for metric, r in results.items()
    }


def geometric_json(result: GeometricExperiment, top: int) -> dict[str, object]:
    """The JSON document of ``--geometric`` / ``--frame``: :func:`as_json` of every measure with its
    ``position_rmse_m``, and the limits."""
    doc: dict[str, object] = {}
    for metric, entry in as_json(result.measures, top).items():
        entry["position_rmse_m"] = round(result.position_rmse[metric], 6)
        doc[metric] = entry
    geometric = doc["geometric"]
    assert isinstance(geometric, dict)
    geometric["unknown_rate"] = round(result.unknown_rate, 6)
    geometric["landmark_rms_error_m"] = round(result.landmark_rms_error, 6)
    geometric["sigma_deg"] = round(result.sigma_deg, 6)
    if result.heading_rmse is not None:
        geometric["heading_rmse_rad"] = round(result.heading_rmse, 6)
    doc["bayes_limit"] = {
        "mean": round(result.bayes.mean, 4),
        "std": round(result.bayes.std, 4),
        "per_seed": [round(a, 4) for a in result.bayes.per_seed],
    }
    doc["crb_rmse_m"] = round(result.crb_rmse, 6)
    if result.crb_heading is not None:
        doc["crb_heading_rad"] = round(result.crb_heading, 6)
    doc["frame"] = result.frame
    return doc


def format_geometric(result: GeometricExperiment, world: World, config: ExperimentConfig, top: int) -> str:
    """The human-readable report of ``--geometric`` / ``--frame``."""
    lines = [
        f"world {world.name!r}: {world.cols} x {world.rows} cells, {world.n_landmarks} landmarks; "
        f"train {config.train} {config.per_side**2}/cell, test {config.per_cell}/cell, "
        f"noise {config.noise_deg:g} deg, {len(config.seeds)} seeds, {result.frame} frame",
        "",
        f"{'measure':<12} {'accuracy %':>16} {'position RMSE m':>16}   most confused (true->predicted: count)",
    ]
    for metric in ALL_MEASURES:
        r = result.measures[metric]
        pairs = ", ".join(f"{t}->{p}: {n}" for t, p, n in most_confused(r.confusion, top)) or "none"
        lines.append(f"{metric:<12} {r.mean:8.2f} +- {r.std:4.2f} {result.position_rmse[metric]:16.4f}   {pairs}")
    b = result.bayes
    bayes_what = "exact posterior" if result.frame == "world" else "cell of the ML pose"
    lines.append(
        f"{'bayes limit':<12} {b.mean:8.2f} +- {b.std:4.2f} {'-':>16}   true landmarks and noise, {bayes_what}"
    )
    lines.append(f"{'crb':<12} {'-':>16} {result.crb_rmse:16.4f}   Cramér-Rao bound of the position RMSE")
    extra = (
        f"learned landmarks: RMS error {result.landmark_rms_error:.4f} m; noise estimate {result.sigma_deg:.4f} deg; "
        f"geometric unknown {100 * result.unknown_rate:.2f} %"
    )
    if result.heading_rmse is not None and result.crb_heading is not None:
        extra += f"; heading RMSE {result.heading_rmse:.5f} rad (CRB {result.crb_heading:.5f})"
    lines += ["", extra]
    return "\n".join(lines)


def format_geometric_sweep(world: World, base: ExperimentConfig) -> str:
    """Markdown table: accuracy (percent) and position RMSE (m) of every measure with the limits, over noise levels
    x frames (lattice training)."""
    titles = [*(MEASURE_TITLES[m] for m in PAPER_ACCURACY), "geometric"]
    header = (
        "| noise (deg) | frame | " + " | ".join(titles) + " | Bayes limit | geometric RMSE m | CRB m | ratio "
        "| heading RMSE / CRB mrad | landmarks RMS m |"
    )
    lines = [header, "|" + "---|" * (len(titles) + 8)]
    for frame in ("world", "robot"):
        for noise in GEOMETRIC_SWEEP_NOISE_DEG:
            r = run_geometric_experiment(world, replace(base, noise_deg=noise, train="lattice"), frame)
            cells = " | ".join(f"{r.measures[m].mean:.2f} +- {r.measures[m].std:.2f}" for m in ALL_MEASURES)
            rmse = r.position_rmse["geometric"]
            ratio = f"{rmse / r.crb_rmse:.3f}" if r.crb_rmse > 0 else "-"
            heading = "-"
            if r.heading_rmse is not None and r.crb_heading is not None:
                heading = f"{1e3 * r.heading_rmse:.2f} / {1e3 * r.crb_heading:.2f}"
            lines.append(
                f"| {noise:g} | {frame} | {cells} | {r.bayes.mean:.2f} +- {r.bayes.std:.2f} | {rmse:.4f} | "
                f"{r.crb_rmse:.4f} | {ratio} | {heading} | {r.landmark_rms_error:.4f} |"
            )
    return "\n".join(lines)


def format_sweep(world: World, base: ExperimentConfig) -> str:
    """Markdown table of mean +- std accuracy (percent) per measure over noise levels and training layouts."""
    header = "| noise (deg) | training | " + " | ".join(MEASURE_TITLES[m] for m in PAPER_ACCURACY) + " | best |"
    lines = [header, "|" + "---|" * (len(PAPER_ACCURACY) + 3)]
    for noise in SWEEP_NOISE_DEG:
        for train in ("lattice", "random"):
            config = replace(base, noise_deg=noise, train=train)
            results = run_experiment(world, config)
            cells = " | ".join(f"{results[m].mean:.2f} +- {results[m].std:.2f}" for m in PAPER_ACCURACY)
            best = max(results, key=lambda m: results[m].mean)
            lines.append(f"| {noise:g} | {train} | {cells} | {MEASURE_TITLES[best]} |")
    return "\n".join(lines)


def format_table(
    results: dict[str, MeasureResult], world: World, config: ExperimentConfig, top: int, show_paper: bool
) -> str:
    """The human-readable report; ``show_paper`` adds the paper's figures (only meaningful for its setting)."""
    n_train = config.per_side**2
    lines = [
        f"world {world.name!r}: {world.cols} x {world.rows} cells, {world.n_landmarks} landmarks; "
        f"train {config.train} {n_train}/cell, test {config.per_cell}/cell, "
        f"noise {config.noise_deg:g} deg, {len(config.seeds)} seeds",
        "",
        f"{'measure':<12} {'accuracy %':>16} {'paper %':>8}   most confused (true->predicted: count)",
    ]
    for metric, r in results.items():
        pairs = ", ".join(f"{t}->{p}: {n}" for t, p, n in most_confused(r.confusion, top)) or "none"
        paper = f"{PAPER_ACCURACY[metric]:8.2f}" if show_paper else f"{'-':>8}"
        lines.append(f"{metric:<12} {r.mean:8.2f} +- {r.std:4.2f} {paper}   {pairs}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run the experiment and print the table (or JSON); 2 on bad options."""
    try:
        world = world_from_args(args)
        if args.seeds < 1:
            raise InvalidInputError("must be at least 1", field="seeds")
        config = ExperimentConfig(
            per_side=args.per_side,
            per_cell=args.per_cell,
            seeds=tuple(range(args.seeds)),
            noise_deg=args.noise_deg,
            train=args.train,
            reg=args.reg,
        )
        geometric = args.geometric or args.frame == "robot"
        if args.sweep:
            print(format_geometric_sweep(world, config) if geometric else format_sweep(world, config))
            return 0
        if geometric:
            result = run_geometric_experiment(world, config, args.frame)
            if args.json:
                print(json.dumps(geometric_json(result, args.top), indent=2))
            else:
                print(format_geometric(result, world, config, args.top))
            return 0
        results = run_experiment(world, config)
    except BearlocError as err:
        print(f"bearloc evaluate: {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(as_json(results, args.top), indent=2))
    else:
        paper_setting = is_paper_setting(args) and config.noise_deg == 0
        print(format_table(results, world, config, args.top, paper_setting and config.train == "lattice"))
    return 0
