"""``bearloc localize B1 B2 ... | ID=B ... [--deg] [--metric M] [--site ID] [--url URL]``: where were these bearings
seen?"""

from __future__ import annotations

import argparse
import sys

from service import wire

from .cli_common import QueryClient, add_connection_arguments, bearings_arg, run_with_client


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Bearings (one per landmark, ``null`` = unseen), unit, measure, connection options."""
    parser.add_argument(
        "bearings",
        nargs="+",
        help="absolute bearing to each landmark in the site's order (radians unless --deg), null = unseen; "
        "or ID=BEARING by landmark id (e.g. tag-3=0.71), the ids left out unseen",
    )
    parser.add_argument("--deg", action="store_true", help="bearings are in degrees")
    parser.add_argument("--metric", choices=("auto", *wire.ALL_MEASURES), default="auto", help="similarity measure")
    parser.add_argument(
        "--frame",
        choices=wire.FRAMES,
        default="world",
        help="world: absolute bearings; robot: counter-clockwise from the robot's own heading",
    )
    parser.add_argument("--robot-id", default=None, help="tag the query with a robot id")
    add_connection_arguments(parser)


def format_estimate(est: wire.Estimate) -> str:
    """A short human-readable answer: cell, position, confidence (or the SOM neuron of a neuron-only model)."""
    flag = "  (UNKNOWN place: fits no cell well)" if est.unknown else ""
    tail = f"metric {est.metric}  model v{est.model_version}{flag}"
    if est.cell is None or est.position is None:
        neuron = getattr(est, "neuron", None)  # present once the wire schema carries SOM answers
        return f"neuron {neuron} (this model cannot place it on the map)  {tail}"
    p = est.probabilities[est.cell - 1] if est.probabilities else float("nan")
    heading = "" if est.heading is None else f"  heading {est.heading:.3f} rad"
    return f"cell {est.cell}  p={p:.3f}  position ({est.position.x:.2f}, {est.position.y:.2f}) m{heading}  {tail}"


def run(args: argparse.Namespace) -> int:
    """Localize once; 0 on an answer, 1 when refused, 3 when the service cannot be reached."""
    try:
        bearings = bearings_arg(args.bearings)
    except ValueError as e:
        print(f"bearloc localize: {e}", file=sys.stderr)
        return 1

    def action(client: QueryClient) -> str:
        unit: wire.Unit = "deg" if args.deg else "rad"
        est = client.localize(bearings, unit=unit, metric=args.metric, robot_id=args.robot_id, frame=args.frame)
        return est.model_dump_json() if args.json else format_estimate(est)

    return run_with_client("bearloc localize", args, action)
