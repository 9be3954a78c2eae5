"""``bearloc plot --out DIR``: the ground partition each measure induces (the paper's Figs. 3-5).

For each measure, a fine grid of ground points is coloured by the cell its
noise-free bearing vector is assigned to; the true cell borders, cell numbers
and landmarks are drawn, and the title gives the fraction of the ground
assigned to the right cell.  One PNG per measure: ``DIR/<measure>.png``.

matplotlib is the optional extra ``bearloc[plot]``; it is imported only here,
inside :func:`run`, so no other command needs it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from service.commands.arg_types import int_in
from service.commands.world_options import add_world_arguments, world_from_args
from service.core.classifier import MEASURES, CellClassifier
from service.core.errors import BearlocError
from service.core.evaluate import ground_partition
from service.core.world import World

TITLES = {"euclidean": "Euclidean", "naive_bayes": "Naive Bayes", "mahalanobis": "Mahalanobis"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``bearloc plot``."""
    parser.add_argument("--out", required=True, type=_folder, help="directory for the PNG files (created if missing)")
    add_world_arguments(parser)
    parser.add_argument(
        "--per-side", type=int_in(1, 200), default=16, help="training lattice side per cell (default 16)"
    )
    parser.add_argument(
        "--resolution", type=int_in(1, 400), default=100, help="ground grid points per metre (default 100)"
    )
    parser.add_argument("--dpi", type=int_in(10, 1200), default=120, help="PNG resolution (default 120)")


def palette_image(predicted: np.ndarray, palette: list[tuple[float, float, float]]) -> np.ndarray:
    """RGB image ``(ny, nx, 3)`` of 1-based cell labels ``(ny, nx)`` coloured by ``palette[cell - 1]``."""
    colours = np.asarray(palette, dtype=np.float64)
    return colours[(predicted - 1) % len(colours)]


def draw(plt: Any, world: World, metric: str, clf: CellClassifier, resolution: int, out: Path, dpi: int) -> float:
    """Draw one measure's partition to ``out``; returns the ground accuracy (fraction)."""
    _, _, predicted, accuracy = ground_partition(clf, world, metric, resolution)
    lm = world.landmarks
    x_lo, x_hi = min(0.0, lm[:, 0].min()) - 0.3, max(world.width, lm[:, 0].max()) + 0.3
    y_lo, y_hi = min(0.0, lm[:, 1].min()) - 0.3, max(world.height, lm[:, 1].max()) + 0.3
    fig, ax = plt.subplots(figsize=(0.9 * (x_hi - x_lo) + 1.0, 0.9 * (y_hi - y_lo)))
    # tab20 pairs a dark and a light shade of each hue: give cells all dark hues first, so neighbours differ.
    base = plt.get_cmap("tab20").colors
    palette = [base[(2 * i) % 20 + (2 * i) // 20 % 2] for i in range(world.n_cells)]
    ax.imshow(
        palette_image(predicted, palette),
        origin="lower",
        extent=(0.0, world.width, 0.0, world.height),
        interpolation="nearest",
    )
    cw, ch = world.cell_size
    for c in range(world.cols + 1):
        ax.plot([c * cw, c * cw], [0.0, world.height], color="black", lw=1.2)
    for r in range(world.rows + 1):
        ax.plot([0.0, world.width], [r * ch, r * ch], color="black", lw=1.2)
    for cell, (cx, cy) in enumerate(world.cell_centres(), start=1):
        ax.text(cx, cy, str(cell), ha="center", va="center", fontsize=11, weight="bold")
    ax.scatter(lm[:, 0], lm[:, 1], s=90, color="black", zorder=3, label="landmarks")
    ax.set_xlim(x_lo, x_hi)
    ax.set_ylim(y_lo, y_hi)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{TITLES[metric]}: {100 * accuracy:.2f}% of the ground in its own cell", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return accuracy


def run(args: argparse.Namespace) -> int:
    """Write one PNG per measure; 2 on bad options, 3 when matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("bearloc plot: matplotlib is needed: pip install 'bearloc[plot]'", file=sys.stderr)
        return 3
    try:
        world = world_from_args(args)
        if args.resolution < 1 or args.per_side < 1:
            raise BearlocError("--resolution and --per-side must be at least 1", field="resolution")
        train_xy, train_cells = world.lattice_positions(args.per_side)
        clf = CellClassifier(world.n_cells).fit(world.bearings(train_xy), train_cells)
        args.out.mkdir(parents=True, exist_ok=True)
        for metric in MEASURES:
            path = args.out / f"{metric}.png"
            accuracy = draw(plt, world, metric, clf, args.resolution, path, args.dpi)
            print(f"{path}: {TITLES[metric]} {100 * accuracy:.2f}%")
    except BearlocError as err:
        print(f"bearloc plot: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # the folder cannot be made or written (a file in the way, no permission, /proc)
        print(f"bearloc plot: cannot write to {args.out}: {err.strerror or err}", file=sys.stderr)
        return 2
    return 0


def _folder(text: str) -> Path:
    """``--out``: a folder path, not empty (an empty one would write into the current folder)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("give a folder for the PNG files")
    return Path(text)
