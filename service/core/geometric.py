"""The geometric measure: landmark positions learned from a survey, then maximum-likelihood localization.

Training (:func:`train_geometric`) learns each landmark's position from the
survey's bearings at known positions (:mod:`service.core.triangulation`) and the
bearing noise ``sigma`` from the residuals.  A site document's landmark x/y are
never used: they only appear in the report, next to what was learned.

Localization (:meth:`GeometricModel.locate`, compiled in
:mod:`service.core.geometric_kernel`) models each seen bearing as the true
bearing to the learned landmark plus Gaussian noise of std ``sigma``:

* **position**: the maximum-likelihood point (world frame) or pose ``x, y,
  heading`` (robot frame: bearings counter-clockwise from the robot's heading);
* **covariance**: the inverse Fisher information at the estimate, ``sigma^2
  (J^T J)^-1`` (2 x 2 of the position; the heading's variance besides);
* **cell probabilities**: the posterior mass of each cell under a uniform prior
  over the room, from the Laplace Gaussian of the position (with its
  correlation; the heading marginalised), normalised over the room: not the cell
  of the ML point;
* **unknown**: the chi-square test of the normalised squared residuals ``d^2 =
  sum r_j^2 / sigma^2`` with ``s - 2`` (world) or ``s - 3`` (robot) degrees of
  freedom at the level of :func:`service.core.classifier.unknown_thresholds`;
  with no degree of freedom left (2 landmarks seen in the world frame, 3 in the
  robot frame) the test cannot fail;
* **missing landmarks** drop out, and so do landmarks the survey left poorly
  determined; fewer than 2 (world) or 3 (robot) left gives ``unknown`` with the
  reason :data:`REASONS` ``[TOO_FEW]``, no position and uniform probabilities.  A pose
  the seen landmarks do not fix (the robot on the line through both of two
  landmarks, or on the circle through three) is ``unknown`` too.

The model is plain arrays (:meth:`GeometricModel.to_arrays` /
:meth:`GeometricModel.from_arrays`) and a JSON-able report
(:attr:`GeometricTraining.report`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import geometric_kernel as gk
from .bearing_frames import Frame, check_frame, check_headings, to_world
from .classifier import check_level, unknown_thresholds
from .errors import InvalidInputError, NotReadyError
from .triangulation import Triangulation, triangulate_all
from .triangulation_heading import triangulate_unknown_headings
from .world import World

#: why an answer is unknown, by reason code (``None``: it is not)
REASONS: dict[int, str | None] = {
    gk.OK: None,
    gk.RESIDUALS: "the bearings fit no place well (chi-square test on the residuals)",
    gk.TOO_FEW: "too few trusted landmarks seen (at least 2 in the world frame, 3 in the robot frame)",
    gk.DEGENERATE_POSE: "the seen landmarks do not fix the position from here (they line up with it)",
    gk.NOT_FINITE: "bearings must be finite (use NaN for an unseen landmark)",
}

#: the arrays of :meth:`GeometricModel.to_arrays`
ARRAY_NAMES: tuple[str, ...] = ("landmarks", "covariances", "usable", "sigma", "room")


@dataclass(frozen=True)
class GeometricAnswer:
    """The geometric answers of ``m`` bearing vectors (``K`` cells).

    Attributes:
        probabilities: ``(m, K)`` posterior mass of each cell (uniform when there is no estimate).
        cell: ``(m,)`` the most probable cell, 1-based (0: no estimate).
        position: ``(m, 2)`` the ML position, metres (NaN: no estimate).
        covariance: ``(m, 2, 2)`` its covariance, m² (``inf`` for a degenerate pose).
        heading: ``(m,)`` the ML heading, radians, world frame, in ``(-pi, pi]`` (NaN in the world frame).
        heading_std: ``(m,)`` its std, radians (NaN in the world frame).
        unknown: ``(m,)`` whether the bearings fit no known place (or could not be answered).
        reason: ``(m,)`` reason codes (:data:`REASONS`).
        d2: ``(m,)`` normalised squared residuals; ``dof``: ``(m,)`` their degrees of freedom.
        seen: ``(m,)`` trusted landmarks used.
    """

    probabilities: NDArray[np.float64]
    cell: NDArray[np.int64]
    position: NDArray[np.float64]
    covariance: NDArray[np.float64]
    heading: NDArray[np.float64]
    heading_std: NDArray[np.float64]
    unknown: NDArray[np.bool_]
    reason: NDArray[np.int64]
    d2: NDArray[np.float64]
    dof: NDArray[np.int64]
    seen: NDArray[np.int64]

    def reasons(self) -> list[str | None]:
        """The reason text of each answer (``None`` where it is a known place)."""
        return [REASONS[int(c)] for c in self.reason]

    @classmethod
    def from_rows(cls, out: NDArray[np.float64], n_cells: int) -> GeometricAnswer:
        """Read the kernel's rows ``(m, K + EXTRA)`` (:func:`~service.core.geometric_kernel.locate_rows`)."""
        K = n_cells
        c = out[:, K:]
        cov = np.empty((out.shape[0], 2, 2))
        cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 0], cov[:, 1, 1] = c[:, gk.SXX], c[:, gk.SXY], c[:, gk.SXY], c[:, gk.SYY]
        return cls(
            probabilities=out[:, :K].copy(),
            cell=(c[:, gk.CELL] + 1).astype(np.int64),
            position=c[:, [gk.X, gk.Y]].copy(),
            covariance=cov,
            heading=c[:, gk.HEADING].copy(),
            heading_std=np.sqrt(c[:, gk.HEADING_VAR]),
            unknown=c[:, gk.UNKNOWN] > 0.5,
            reason=c[:, gk.REASON].astype(np.int64),
            d2=c[:, gk.D2].copy(),
            dof=c[:, gk.DOF].astype(np.int64),
            seen=c[:, gk.SEEN].astype(np.int64),
        )


class GeometricLocator:
    """``locate(raw, deg, robot) -> out``: the compiled geometric answer of each bearing vector, one call.

    Args:
        packed: the model's arrays (:func:`~service.core.geometric_kernel.pack_model`).
        n_landmarks, n_cells: ``L`` and ``K``.

    Call arguments: ``raw`` ``(m, L)`` C-ordered float64 bearings as sent (NaN =
    unseen), ``deg`` ``(m,)`` bool (each row in degrees, else radians), ``robot``
    (robot-frame bearings).  Returns ``out`` ``(m, K + EXTRA)`` as
    :func:`~service.core.geometric_kernel.locate_rows` writes it
    (:meth:`GeometricAnswer.from_rows` reads it).  Raises
    :class:`InvalidInputError` (field ``bearings``) for a row of the wrong length or
    with an infinity.
    """

    __slots__ = ("_floats", "_ints", "_n_cells", "_n_landmarks")

    def __init__(self, packed: tuple[NDArray[np.float64], NDArray[np.intp]], n_landmarks: int, n_cells: int) -> None:
        self._floats, self._ints = packed
        self._n_landmarks = n_landmarks
        self._n_cells = n_cells

    def __call__(self, raw: NDArray[np.float64], deg: NDArray[np.bool_], robot: bool) -> NDArray[np.float64]:
        if raw.ndim != 2 or raw.shape[1] != self._n_landmarks:
            raise InvalidInputError(
                f"expected {self._n_landmarks} bearings per vector, got {raw.shape[-1]}", field="bearings"
            )
        out = np.empty((raw.shape[0], self._n_cells + gk.EXTRA))
        if gk.locate_rows(self._floats, self._ints, raw, deg, robot, out):
            raise InvalidInputError(REASONS[gk.NOT_FINITE] or "", field="bearings")
        return out


@dataclass(frozen=True)
class GeometricModel:
    """Learned landmarks and noise on a room's cell grid; see the module docs.

    Attributes (``L`` landmarks):
        landmarks: ``(L, 2)`` learned positions, metres (NaN where not learned).
        covariances: ``(L, 2, 2)`` their covariances, m².
        usable: ``(L,)`` landmarks trusted for localization.
        sigma: bearing noise std, radians.
        width, height, rows, cols: the room and its cell grid (as :class:`~service.core.world.World`).
    """

    landmarks: NDArray[np.float64]
    covariances: NDArray[np.float64]
    usable: NDArray[np.bool_]
    sigma: float
    width: float
    height: float
    rows: int
    cols: int
    _locators: dict[float, GeometricLocator] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        lm = np.asarray(self.landmarks, dtype=np.float64)
        L = lm.shape[0] if lm.ndim == 2 else 0
        if lm.ndim != 2 or lm.shape[1] != 2 or L < 1:
            raise InvalidInputError("landmarks must be an array of shape (n, 2)", field="landmarks")
        cov = np.asarray(self.covariances, dtype=np.float64)
        usable = np.asarray(self.usable, dtype=np.bool_)
        if cov.shape != (L, 2, 2) or usable.shape != (L,):
            raise InvalidInputError("covariances must be (n, 2, 2) and usable (n,)", field="covariances")
        if (usable & ~np.isfinite(lm).all(axis=1)).any():
            raise InvalidInputError("a usable landmark needs a finite position", field="landmarks")
        if not (math.isfinite(self.sigma) and self.sigma > 0):
            raise InvalidInputError(f"sigma must be a positive number of radians, got {self.sigma!r}", field="sigma")
        if not (self.width > 0 and self.height > 0 and self.rows >= 1 and self.cols >= 1):
            raise InvalidInputError("the room needs a positive size and at least one cell", field="room")
        for name, value in (("landmarks", lm), ("covariances", cov), ("usable", usable)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "sigma", float(self.sigma))
        object.__setattr__(self, "rows", int(self.rows))
        object.__setattr__(self, "cols", int(self.cols))

    @property
    def n_landmarks(self) -> int:
        """``L``, the length of a bearing vector."""
        return int(self.landmarks.shape[0])

    @property
    def n_cells(self) -> int:
        """``K = rows * cols``."""
        return self.rows * self.cols

    @property
    def x_edges(self) -> NDArray[np.float64]:
        """``(cols + 1,)`` cell edges along x, metres."""
        return np.linspace(0.0, self.width, self.cols + 1)

    @property
    def y_edges(self) -> NDArray[np.float64]:
        """``(rows + 1,)`` cell edges along y, metres."""
        return np.linspace(0.0, self.height, self.rows + 1)

    def locator(self, level: float = 1e-3) -> GeometricLocator:
        """The compiled per-query call with the unknown test at ``level`` (made once per level and kept).

        Raises :class:`InvalidInputError` (field ``level``) outside ``(0, 1)`` and
        :class:`NotReadyError` (field ``model``) when no landmark is trusted.
        """
        loc = self._locators.get(level)
        if loc is None:
            check_level(level)
            if not self.usable.any():
                raise NotReadyError(
                    "no landmark is well determined: the geometric measure cannot answer", field="model"
                )
            thresholds = np.array(unknown_thresholds(level, self.n_landmarks), dtype=np.float64)
            packed = gk.pack_model(self.landmarks, self.usable, self.sigma, thresholds, self.x_edges, self.y_edges)
            loc = self._locators[level] = GeometricLocator(packed, self.n_landmarks, self.n_cells)
        return loc

    def locate(self, bearings: ArrayLike, frame: str = "world", level: float = 1e-3) -> GeometricAnswer:
        """The geometric answers of bearing vectors ``(m, L)`` or ``(L,)`` (radians, NaN = unseen) in ``frame``.

        Raises :class:`InvalidInputError` naming ``frame``, ``level`` or ``bearings``.
        """
        robot = check_frame(frame) == "robot"
        try:
            raw = np.ascontiguousarray(np.atleast_2d(np.asarray(bearings, dtype=np.float64)))
        except (TypeError, ValueError):
            raise InvalidInputError("bearings must be numbers (radians) or NaN for unseen", field="bearings") from None
        out = self.locator(level)(raw, np.zeros(raw.shape[0], dtype=np.bool_), robot)
        return GeometricAnswer.from_rows(out, self.n_cells)

    def to_arrays(self) -> dict[str, NDArray[Any]]:
        """Plain float arrays (:data:`ARRAY_NAMES`); ``np.savez`` + ``np.load(allow_pickle=False)`` round-trips."""
        return {
            "landmarks": np.array(self.landmarks),
            "covariances": np.array(self.covariances),
            "usable": self.usable.astype(np.float64),
            "sigma": np.array([self.sigma]),
            "room": np.array([self.width, self.height, self.rows, self.cols], dtype=np.float64),
        }

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, NDArray[Any]]) -> GeometricModel:
        """Inverse of :meth:`to_arrays`; :class:`InvalidInputError` (field ``model``) on missing or misshapen arrays."""
        missing = [name for name in ARRAY_NAMES if name not in arrays]
        if missing:
            raise InvalidInputError(f"geometric model arrays missing: {missing}", field="model")
        try:
            a = {name: np.asarray(arrays[name], dtype=np.float64) for name in ARRAY_NAMES}
            width, height, rows, cols = (float(v) for v in a["room"].reshape(4))
            sigma = float(a["sigma"].reshape(1)[0])
        except (TypeError, ValueError):
            raise InvalidInputError("geometric model arrays are misshapen or not numeric", field="model") from None
        return cls(a["landmarks"], a["covariances"], a["usable"] > 0.5, sigma, width, height, int(rows), int(cols))


@dataclass(frozen=True)
class GeometricTraining:
    """What :func:`train_geometric` gives: the model and its JSON-able report."""

    model: GeometricModel
    report: dict[str, Any]
    triangulation: Triangulation = field(repr=False)


def train_geometric(
    X: ArrayLike,
    positions: ArrayLike,
    world: World,
    *,
    frame: str = "world",
    headings: ArrayLike | None = None,
) -> GeometricTraining:
    """Learn the geometric measure from a labelled survey.

    Args:
        X: ``(m, L)`` bearings, radians, NaN = unseen.
        positions: ``(m, 2)`` the survey's known positions, metres.
        world: the room and its cell grid; its landmark positions (NaN where the site
            document has none) appear in the report only, never in the model.
        frame: ``"world"``, or ``"robot"`` (bearings from the robot's heading).
        headings: ``(m,)`` the survey's headings, radians, world frame, when a robot-frame
            survey knows them (refused for a world-frame one); without them the headings are
            estimated with the landmarks (:mod:`service.core.triangulation_heading`).

    Raises :class:`InvalidInputError` naming ``frame``, ``heading``, ``positions`` or ``bearings``.
    """
    fr: Frame = check_frame(frame)
    Xa = np.atleast_2d(np.asarray(X, dtype=np.float64))
    if Xa.ndim != 2 or Xa.shape[1] != world.n_landmarks:
        raise InvalidInputError(f"expected {world.n_landmarks} bearings per vector", field="bearings")
    P = np.asarray(positions, dtype=np.float64)
    if fr == "robot" and headings is None:
        tri, _ = triangulate_unknown_headings(Xa, P)
    else:
        if headings is not None and fr == "world":
            raise InvalidInputError("headings belong to a robot-frame survey only", field="heading")
        if headings is not None:
            Xa = to_world(Xa, check_headings(headings, Xa.shape[0]))
        tri = triangulate_all(Xa, P)
    model = GeometricModel(
        tri.landmarks,
        np.where(np.isfinite(tri.covariances), tri.covariances, 0.0),
        tri.usable,
        tri.sigma,
        world.width,
        world.height,
        world.rows,
        world.cols,
    )
    return GeometricTraining(model, train_report(tri, world.landmarks, fr, Xa.shape[0]), tri)


def train_report(tri: Triangulation, given: NDArray[np.float64], frame: str, n_rows: int) -> dict[str, Any]:
    """The JSON-able train report: per landmark the learned position, how well it is determined and, where
    ``given`` ``(L, 2)`` (NaN rows: unknown) has a position, the difference; the noise estimate."""
    rows = []
    errors = []
    for j, fit in enumerate(tri.fits):
        entry: dict[str, Any] = {
            "index": j,
            "x": _num(tri.landmarks[j, 0]),
            "y": _num(tri.landmarks[j, 1]),
            "std_x_m": None,
            "std_y_m": None,
            "std_major_m": None,
            "sightings": fit.sightings,
            "inliers": fit.inliers,
            "spread_deg": _num(fit.spread_deg),
            "determined": bool(tri.usable[j]),
            "why": tri.why[j],
            "given": None,
            "difference_m": None,
        }
        cov = tri.covariances[j]
        if np.isfinite(cov).all():
            entry["std_x_m"], entry["std_y_m"] = _num(math.sqrt(cov[0, 0])), _num(math.sqrt(cov[1, 1]))
            entry["std_major_m"] = _num(math.sqrt(float(np.linalg.eigvalsh(cov)[-1])))
        if np.isfinite(given[j]).all():
            entry["given"] = {"x": float(given[j, 0]), "y": float(given[j, 1])}
            if np.isfinite(tri.landmarks[j]).all():
                diff = float(np.hypot(*(tri.landmarks[j] - given[j])))
                entry["difference_m"] = diff
                if tri.usable[j]:
                    errors.append(diff)
        rows.append(entry)
    return {
        "frame": frame,
        "n_observations": n_rows,
        "sigma_rad": tri.sigma,
        "sigma_deg": math.degrees(tri.sigma),
        "n_determined": int(tri.usable.sum()),
        "landmarks": rows,
        "landmark_rms_error_m": math.sqrt(float(np.mean(np.square(errors)))) if errors else None,
    }


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None
