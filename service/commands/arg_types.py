"""``argparse`` types for command-line numbers: a bad value is a one-line usage error (exit status 2).

Each is bounded on purpose: a size far beyond what the command was made for
would exhaust memory (``MemoryError`` tracebacks) or run for hours, and NaN or
an infinity is never a sensible size, noise or step.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def int_in(low: int, high: int | None = None) -> Callable[[str], int]:
    """A whole number in ``[low, high]`` (``low`` or more when ``high`` is ``None``)."""
    bounds = f"{low} or more" if high is None else f"in {low}..{high}"

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
        if value < low or (high is not None and value > high):
            raise argparse.ArgumentTypeError(f"must be {bounds}, got {value}")
        return value

    return parse


def float_in(low: float, high: float | None = None, *, low_open: bool = False) -> Callable[[str], float]:
    """A finite number in ``[low, high]`` (``(low, high]`` with ``low_open``; no upper bound when ``high`` is
    ``None``)."""
    bracket = "(" if low_open else "["
    bounds = f"{'above' if low_open else 'at least'} {low:g}" if high is None else f"in {bracket}{low:g}, {high:g}]"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        above = value > low if low_open else value >= low
        if not (math.isfinite(value) and above and (high is None or value <= high)):
            raise argparse.ArgumentTypeError(f"must be a finite number {bounds}, got {text!r}")
        return value

    return parse
