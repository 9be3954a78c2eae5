"""Service benchmarks: the REST part (``bench/service_rest.py``) and, when present, the zenoh part
(``bench/service_zenoh.py``, which exposes ``run() -> dict``).  Each prints its own ratio against a
baseline measured in the same run.

``.venv/bin/python -m bench.service [--only rest|zenoh] [--sites N]`` from the repository root (as a module:
run as a script, this file's folder would come first on ``sys.path`` and shadow the ``service`` package).
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
if __package__ in (None, ""):  # run as a script: drop bench/ from the path, where this file shadows `service`
    sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != HERE]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

PARTS = ("rest", "zenoh")


def main(argv: list[str] | None = None) -> int:
    """Run every benchmark part that exists (or only the one asked for)."""
    p = argparse.ArgumentParser(description="bearloc service benchmarks")
    p.add_argument("--only", choices=PARTS)
    p.add_argument(
        "--sites",
        type=int,
        default=1,
        help="serve N trained sites and spread the load over them round robin (default 1: paper alone)",
    )
    args = p.parse_args(argv)
    if args.sites < 1:
        p.error("--sites must be at least 1")
    for part in PARTS:
        if args.only and part != args.only:
            continue
        name = f"bench.service_{part}"
        if importlib.util.find_spec(name) is None:
            print(f"({name} not present: skipped)")
            continue
        module = importlib.import_module(name)
        module.run(sites=args.sites)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
