"""``bearloc distance --a A1 A2 ... --b B1 B2 ... [--deg]``: geodesic distance between two bearing vectors."""

from __future__ import annotations

import argparse
import sys

from service import wire

from .cli_common import QueryClient, add_connection_arguments, bearings_arg, run_with_client


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The two bearing vectors, unit, connection options."""
    parser.add_argument(
        "--a", nargs="+", required=True, metavar="A", help="first bearing vector (null = unseen), or ID=BEARING words"
    )
    parser.add_argument(
        "--b", nargs="+", required=True, metavar="B", help="second bearing vector (null = unseen), or ID=BEARING words"
    )
    parser.add_argument("--deg", action="store_true", help="bearings are in degrees")
    add_connection_arguments(parser)


def format_distance(answer: wire.DistanceAnswer) -> str:
    """The distance and the ground positions of the path's vertices, when known."""
    lines = [f"distance {answer.distance:.3f} {answer.unit} over {len(answer.path)} vertices"]
    for v in answer.path:
        where = f"({v.position.x:.2f}, {v.position.y:.2f}) m" if v.position is not None else "position unknown"
        lines.append(f"  {'query' if v.id < 0 else f'vertex {v.id}'}: {where}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Ask once; 0 on an answer, 1 when refused (e.g. 409: no graph yet), 3 when unreachable."""
    try:
        a, b = bearings_arg(args.a), bearings_arg(args.b)
    except ValueError as e:
        print(f"bearloc distance: {e}", file=sys.stderr)
        return 1

    def action(client: QueryClient) -> str:
        answer = client.distance(a, b, unit="deg" if args.deg else "rad")
        return answer.model_dump_json() if args.json else format_distance(answer)

    return run_with_client("bearloc distance", args, action)
