"""The ground: a rectangular room, a grid of cells, landmarks, and bearings.

Coordinates are metres in the room frame, ``x`` to the right and ``y`` up,
with the room spanning ``[0, width] x [0, height]``.  Cells are numbered
``1 .. rows*cols`` row by row from the bottom-left, as in the paper's Fig. 2
(cell 1 bottom-left, cell ``cols`` bottom-right, cell ``rows*cols`` top-right).
A bearing is the absolute angle (radians, ``atan2(dy, dx)``, in ``[-pi, pi)``)
from the robot to a landmark.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .angles import wrap
from .errors import InvalidInputError, LabelMismatchError, NotFoundError

#: slack on the room's walls and a cell's bounds for a labelled position, as a fraction of the room's larger side
#: (a position computed on a wall may round a hair outside it)
LABEL_TOLERANCE = 1e-9


@dataclass(frozen=True)
class World:
    """A ``width x height`` room cut into ``rows x cols`` equal cells, with landmarks.

    Attributes:
        width, height: room size in metres.
        rows, cols: the cell grid (rows along ``y``, cols along ``x``).
        landmarks: array ``(n_landmarks, 2)`` of landmark positions in metres, NaN rows where a position
            is unknown (the cell models never need them; simulation does); landmarks may sit outside the
            room (the paper's do).
        name: a label for reports.
    """

    width: float
    height: float
    rows: int
    cols: int
    landmarks: NDArray[np.float64] = field(repr=False)
    name: str = "custom"

    def __post_init__(self) -> None:
        lm = np.asarray(self.landmarks, dtype=np.float64)
        if lm.ndim != 2 or lm.shape[1] != 2 or lm.shape[0] < 1:
            raise InvalidInputError("landmarks must be an array of shape (n, 2) with n >= 1", field="landmarks")
        if np.isinf(lm).any():
            raise InvalidInputError("landmark coordinates must be finite (NaN: unknown)", field="landmarks")
        if not (self.width > 0 and self.height > 0):
            raise InvalidInputError("room width and height must be positive", field="width")
        if self.rows < 1 or self.cols < 1:
            raise InvalidInputError("rows and cols must be at least 1", field="rows")
        lm.setflags(write=False)
        object.__setattr__(self, "landmarks", lm)

    @property
    def n_landmarks(self) -> int:
        """Number of landmarks, i.e. the length of a bearing vector."""
        return int(self.landmarks.shape[0])

    @property
    def n_cells(self) -> int:
        """Number of cells, ``rows * cols``."""
        return self.rows * self.cols

    @property
    def cell_size(self) -> tuple[float, float]:
        """``(cell width, cell height)`` in metres."""
        return self.width / self.cols, self.height / self.rows

    @property
    def placed(self) -> bool:
        """Whether every landmark's position is known (bearings can be simulated)."""
        return not bool(np.isnan(self.landmarks).any())

    def bearings(self, xy: ArrayLike) -> NDArray[np.float64]:
        """Noise-free bearings from positions ``xy`` (``(m, 2)`` or ``(2,)``, metres).

        Returns ``(m, n_landmarks)`` (or ``(n_landmarks,)`` for one position)
        radians in ``[-pi, pi)``.  InvalidInputError when a landmark's position is unknown.
        """
        if not self.placed:
            raise InvalidInputError(
                f"site {self.name!r} has landmarks without x/y: bearings cannot be simulated there", field="landmarks"
            )
        p = np.asarray(xy, dtype=np.float64)
        single = p.ndim == 1
        p = np.atleast_2d(p)
        d = self.landmarks[None, :, :] - p[:, None, :]
        b = wrap(np.arctan2(d[..., 1], d[..., 0]))
        return b[0] if single else b

    def cell_of(self, xy: ArrayLike) -> NDArray[np.int64]:
        """1-based cell index of each position (``(m, 2)`` -> ``(m,)``).

        Points on the far walls belong to the last row/column; points outside
        the room are clipped to the nearest cell.
        """
        p = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        cw, ch = self.cell_size
        col = np.clip(np.floor(p[:, 0] / cw).astype(np.int64), 0, self.cols - 1)
        row = np.clip(np.floor(p[:, 1] / ch).astype(np.int64), 0, self.rows - 1)
        return row * self.cols + col + 1

    def cell_centres(self) -> NDArray[np.float64]:
        """Centres of all cells, ``(n_cells, 2)`` metres; row ``i`` is cell ``i + 1``."""
        cw, ch = self.cell_size
        idx = np.arange(self.n_cells)
        row, col = np.divmod(idx, self.cols)
        return np.column_stack(((col + 0.5) * cw, (row + 0.5) * ch))

    def cell_bounds(self, cell: int) -> tuple[float, float, float, float]:
        """``(x0, y0, x1, y1)`` of the 1-based ``cell``, metres."""
        if not 1 <= cell <= self.n_cells:
            raise InvalidInputError(f"cell must be in 1..{self.n_cells}, got {cell}", field="cell")
        cw, ch = self.cell_size
        row, col = divmod(cell - 1, self.cols)
        return col * cw, row * ch, (col + 1) * cw, (row + 1) * ch

    def label(self, cell: int | None, position: tuple[float, float] | None) -> int | None:
        """The 1-based cell an observation labelled with ``cell`` and/or ``position`` (metres) was seen in.

        ``None`` when it carries neither.  A position must lie in the room (walls
        included): :meth:`cell_of` would clip one outside to an edge cell, a wrong
        label the statistics would learn from.  When both are given the position
        must lie in that cell (its closed bounds, so a point on the line between
        two cells fits either, give or take :data:`LABEL_TOLERANCE` of the room's
        size for rounding).  Raises :class:`InvalidInputError` naming ``cell`` or
        ``position``; :class:`LabelMismatchError` (naming ``cell``) when the two disagree.
        """
        if cell is not None and not 1 <= cell <= self.n_cells:
            raise InvalidInputError(f"cell must be in 1..{self.n_cells}, got {cell}", field="cell")
        if position is None:
            return cell
        x, y = position
        tol = LABEL_TOLERANCE * max(self.width, self.height)
        if not (-tol <= x <= self.width + tol and -tol <= y <= self.height + tol):
            raise InvalidInputError(
                f"position ({x:g}, {y:g}) lies outside the room [0, {self.width:g}] x [0, {self.height:g}] m",
                field="position",
            )
        of_position = int(self.cell_of((x, y))[0])
        if cell is None or cell == of_position:
            return of_position
        x0, y0, x1, y1 = self.cell_bounds(cell)
        if not (x0 - tol <= x <= x1 + tol and y0 - tol <= y <= y1 + tol):
            raise LabelMismatchError(
                f"cell {cell} does not contain position ({x:g}, {y:g}), which lies in cell {of_position}",
                field="cell",
            )
        return cell

    def contains(self, xy: ArrayLike) -> NDArray[np.bool_]:
        """Whether each position ``(m, 2)`` lies inside the room (walls included)."""
        p = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        return (p[:, 0] >= 0) & (p[:, 0] <= self.width) & (p[:, 1] >= 0) & (p[:, 1] <= self.height)

    def with_landmarks(self, landmarks: ArrayLike) -> World:
        """A copy of this world with other landmarks."""
        return World(self.width, self.height, self.rows, self.cols, np.asarray(landmarks, dtype=np.float64), self.name)

    # -- sampling -----------------------------------------------------------------

    def lattice_positions(self, per_side: int) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """A ``per_side x per_side`` regular lattice inside every cell.

        Points sit at the centres of a ``per_side x per_side`` sub-grid of each
        cell, so none lies on a border.  Returns ``(positions (m, 2), cells (m,))``
        with ``m = n_cells * per_side**2``, grouped by cell.
        """
        if per_side < 1:
            raise InvalidInputError("per_side must be at least 1", field="per_side")
        cw, ch = self.cell_size
        u = (np.arange(per_side) + 0.5) / per_side
        gx, gy = np.meshgrid(u * cw, u * ch)
        local = np.column_stack((gx.ravel(), gy.ravel()))
        pos = []
        for cell in range(1, self.n_cells + 1):
            x0, y0, _, _ = self.cell_bounds(cell)
            pos.append(local + np.array((x0, y0)))
        positions = np.vstack(pos)
        cells = np.repeat(np.arange(1, self.n_cells + 1), per_side * per_side)
        return positions, cells

    def random_positions(
        self, per_cell: int, rng: np.random.Generator
    ) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """``per_cell`` uniform random positions in every cell, grouped by cell.

        Returns ``(positions (m, 2), cells (m,))`` with ``m = n_cells * per_cell``.
        """
        if per_cell < 1:
            raise InvalidInputError("per_cell must be at least 1", field="per_cell")
        cw, ch = self.cell_size
        pos = []
        for cell in range(1, self.n_cells + 1):
            x0, y0, _, _ = self.cell_bounds(cell)
            pos.append(rng.uniform((x0, y0), (x0 + cw, y0 + ch), size=(per_cell, 2)))
        return np.vstack(pos), np.repeat(np.arange(1, self.n_cells + 1), per_cell)


def noisy_bearings(
    world: World,
    xy: ArrayLike,
    noise_rad: float,
    rng: np.random.Generator,
    p_unseen: float = 0.0,
) -> NDArray[np.float64]:
    """Bearings from ``xy`` (``(m, 2)``) with Gaussian noise of ``noise_rad`` std.

    Each bearing is independently replaced by NaN ("landmark not seen") with
    probability ``p_unseen``.  Returns ``(m, n_landmarks)`` radians, wrapped.
    """
    b = np.atleast_2d(world.bearings(np.atleast_2d(xy)))
    if noise_rad > 0:
        b = wrap(b + rng.normal(0.0, noise_rad, size=b.shape))
    if p_unseen > 0:
        b = np.where(rng.random(b.shape) < p_unseen, np.nan, b)
    return b


def paper_world() -> World:
    """The paper's room (Fig. 2): the world of the shipped site ``paper`` (:func:`service.core.site.paper_site`)."""
    from .site import paper_site  # site.py builds on this module

    return paper_site().world


PRESETS: dict[str, Callable[[], World]] = {"paper": paper_world}


def preset(name: str) -> World:
    """The world called ``name``; raises :class:`NotFoundError` listing the choices."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise NotFoundError(f"unknown world preset {name!r}; choose one of {sorted(PRESETS)}", field="preset") from None


def parse_landmarks(text: str) -> NDArray[np.float64]:
    """Parse ``"x,y;x,y;..."`` (metres) into an ``(n, 2)`` array; clear error if malformed."""
    try:
        pts = [tuple(float(v) for v in part.split(",")) for part in text.split(";") if part.strip()]
    except ValueError:
        raise InvalidInputError(f"landmarks must look like 'x,y;x,y', got {text!r}", field="landmarks") from None
    if not pts or any(len(p) != 2 for p in pts):
        raise InvalidInputError(f"landmarks must look like 'x,y;x,y', got {text!r}", field="landmarks")
    return np.array(pts, dtype=np.float64)
