"""Service benchmarks: the REST part (``bench/service_rest.py``) and, when present, the zenoh part
(``bench/service_zenoh.py``, which exposes ``run() -> dict``).  Each prints its own ratio against a
baseline measured in the same run.

``.venv/bin/python bench/service.py [--only rest|zenoh]``
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

PARTS = ("rest", "zenoh")


def main(argv: list[str] | None = None) -> int:
    """Run every benchmark part that exists (or only the one asked for)."""
    p = argparse.ArgumentParser(description="bearloc service benchmarks")
    p.add_argument("--only", choices=PARTS)
    args = p.parse_args(argv)
    for part in PARTS:
        if args.only and part != args.only:
            continue
        name = f"service_{part}"
        if importlib.util.find_spec(name) is None:
            print(f"({name}.py not present: skipped)")
            continue
        module = importlib.import_module(name)
        module.run()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
