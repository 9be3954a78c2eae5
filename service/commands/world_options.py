"""The ``--preset`` / ``--landmarks`` options shared by the commands that simulate a world."""

from __future__ import annotations

import argparse

from service.core.world import PRESETS, World, parse_landmarks, preset


def add_world_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--preset NAME`` and ``--landmarks "x,y;x,y;..."`` (metres) to ``parser``."""
    parser.add_argument("--preset", default="paper", choices=sorted(PRESETS), help="world preset (default: paper)")
    parser.add_argument(
        "--landmarks", default=None, metavar="X,Y;X,Y;...", help="replace the preset's landmarks (metres)"
    )


def world_from_args(args: argparse.Namespace) -> World:
    """The preset named by ``--preset``, with ``--landmarks`` applied."""
    world = preset(args.preset)
    if args.landmarks:
        world = world.with_landmarks(parse_landmarks(args.landmarks))
    return world
