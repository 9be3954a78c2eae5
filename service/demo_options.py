"""The demo's command-line options (defaults suit a laptop; ``DEMO_SECONDS`` ends a run by itself)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The demo's options (defaults suit a laptop)."""
    env_seconds = os.environ.get("DEMO_SECONDS", "")
    parser.add_argument(
        "--seconds",
        type=float,
        default=float(env_seconds) if env_seconds else 0.0,
        help="stop by itself after this many seconds (default $DEMO_SECONDS, or run until Ctrl-C)",
    )
    parser.add_argument("--port", type=int, default=8000, help="REST port (default 8000; a free one if taken)")
    parser.add_argument("--zenoh-port", type=int, default=7447, help="zenoh port (default 7447; a free one if taken)")
    parser.add_argument(
        "--db", default="data/demo.db", help="the demo's SQLite file, emptied at start (default data/demo.db)"
    )
    parser.add_argument(
        "--site",
        dest="site_files",
        action="append",
        type=Path,
        metavar="FILE",
        default=None,
        help="a site document (.json / .toml, every landmark placed) to serve beside the paper room, with its own "
        "robots; repeatable (default: the shipped 6 x 4 m lab, service/core/sites/lab.json)",
    )
    parser.add_argument(
        "--rate", type=float, default=10.0, help="observations per second per localizing robot (default 10)"
    )
    parser.add_argument("--speed", type=float, default=1.0, help="localizing robot speed, m/s (default 1.0)")
    # A survey must cross every cell often enough (model.min_samples labelled observations in each): the lab's
    # 96 cells of 0.5 m take a slow walker minutes, so the surveyors walk and send faster by default.
    parser.add_argument(
        "--survey-rate", type=float, default=30.0, help="observations per second per survey robot (default 30)"
    )
    parser.add_argument("--survey-speed", type=float, default=2.0, help="survey robot speed, m/s (default 2.0)")
    parser.add_argument("--noise-deg", type=float, default=2.0, help="bearing noise std, degrees (default 2)")
    parser.add_argument("--p-unseen", type=float, default=0.05, help="probability a landmark is unseen (default 0.05)")
    parser.add_argument(
        "--train-at", type=int, default=150, help="labelled observations a site needs before its first training"
    )
    parser.add_argument("--retrain-every", type=float, default=10.0, help="seconds between retrainings (0: never)")
    parser.add_argument("--every", type=float, default=3.0, help="seconds between status lines (default 3)")
    parser.add_argument(
        "--attach", metavar="URL", default=None, help="no processes: train/report every site of this service"
    )
