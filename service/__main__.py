"""``python -m service [serve options]``: the same as ``bearloc serve``."""

from __future__ import annotations

import sys

from service.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["serve", *sys.argv[1:]]))
