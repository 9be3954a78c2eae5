"""``python -m sim_robot``: the same as ``bearloc robot``."""

from __future__ import annotations

import argparse

from sim_robot.cli import add_arguments, run


def main() -> int:
    """Parse the command line and run one robot."""
    parser = argparse.ArgumentParser(prog="python -m sim_robot", description="run a simulated bearloc robot")
    add_arguments(parser)
    return run(parser.parse_args())


if __name__ == "__main__":
    raise SystemExit(main())
