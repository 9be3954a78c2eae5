"""The ``bearloc`` command line: a thin dispatcher over one module per subcommand.

Each subcommand lives in ``service.commands.<name>`` (or another module named
in :data:`COMMANDS`) and exposes ``add_arguments(parser)`` and
``run(args) -> int``.  Modules are imported only when their subcommand runs,
so ``bearloc evaluate`` never loads fastapi or zenoh.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

#: subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "evaluate": ("service.commands.evaluate", "reproduce the paper's cell-accuracy table (Section 2)"),
    "plot": ("service.commands.plot", "draw the ground partition each measure induces (Figs. 3-5)"),
    "evaluate-graph": ("service.commands.evaluate_graph", "compare geodesic metrics and SOMs on random walks"),
    "evaluate-unlabelled": (
        "service.commands.evaluate_unlabelled",
        "the geometric measure learned from unlabelled walks against the surveyed one",
    ),
    "serve": ("service.commands.serve", "run the localization service (REST + zenoh)"),
    "robot": ("sim_robot.cli", "run a simulated robot that publishes observations over zenoh"),
    "localize": ("client.cli_localize", "localize one bearing vector against a running service"),
    "distance": ("client.cli_distance", "geodesic distance between two bearing vectors"),
    "models": ("client.cli_models", "list the service's model versions"),
}


def _usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = ["usage: bearloc COMMAND [options]", "", "commands:"]
    lines += [f"  {name.ljust(width)}  {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "Run 'bearloc COMMAND --help' for a command's options."]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``bearloc`` console script; returns the exit status."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(_usage())
        return 0 if args else 2
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"bearloc: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    parser = argparse.ArgumentParser(prog=f"bearloc {name}", description=COMMANDS[name][1])
    module.add_arguments(parser)
    return int(module.run(parser.parse_args(rest)))


if __name__ == "__main__":
    raise SystemExit(main())
