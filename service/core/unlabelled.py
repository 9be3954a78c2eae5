"""The geometric measure learned without labels: landmarks and the robots' paths from unlabelled bearings.

No position, no cell: only bearing vectors, grouped into streams (one per robot),
some in time order.  Training (:func:`train_unlabelled`):

1. **Linear start.**  World frame: the sight lines are linear in every unknown
   position, the robot positions are eliminated in closed form and the landmarks
   are a ``2L x 2L`` eigenvector (:mod:`service.core.unlabelled_linear`).  Robot
   frame (no compass): the minors of each row's sight-line system, bilinear in the
   landmarks (:mod:`service.core.unlabelled_robot`).  Time order is not needed.
2. **Bundle adjustment** of landmarks, positions (and headings) on the wrapped
   angular residuals (:mod:`service.core.unlabelled_bundle`).  What is left free:
   a translation and a scale (world frame), and a rotation (robot frame).
3. **Scale from the step** (when the step length is known and some stream is in
   time order): the maximum-likelihood scale of a walk model over the adjusted
   positions, with the smoothed path (:mod:`service.core.unlabelled_path`).
4. **The site's frame** (:mod:`service.core.unlabelled_frame`), by ``frame_from``:
   ``"labels"`` (a few labelled positions), ``"landmarks"`` (the site document's
   x/y), ``"room"`` (the paths fill the room up to its walls; the scale from the
   step when known), or ``"auto"``: the first of these the data allows.
5. **The model**: a :class:`~service.core.geometric.GeometricModel` like the
   surveyed one (the same localize answers), the noise ``sigma`` from the
   studentized residuals, each landmark's covariance from the adjustment with the
   frame held (how well the map's shape fixes it; the frame's own uncertainty is
   not in it) and the surveyed measure's rule for a poorly determined landmark.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .bearing_frames import Frame, check_frame
from .errors import InvalidInputError
from .geometric import GeometricModel
from .triangulation import MAX_INDUCED, MIN_SIGHTINGS, SIGMA_FLOOR
from .unlabelled_bundle import Bundle, adjust
from .unlabelled_frame import Similarity, fit_to_points, fit_to_room
from .unlabelled_linear import linear_world_start
from .unlabelled_path import WalkFit, fit_walk
from .unlabelled_report import unlabelled_report
from .unlabelled_robot import robot_start
from .world import World

FrameSource = Literal["auto", "room", "landmarks", "labels"]
FRAME_SOURCES: tuple[str, ...] = ("auto", "room", "landmarks", "labels")
#: fewest rows of an ordered stream for the walk model to use it
MIN_WALK_ROWS = 20


@dataclass(frozen=True)
class UnlabelledTraining:
    """What :func:`train_unlabelled` gives.

    Attributes (``m`` rows, ``L`` landmarks):
        model: the geometric measure in the site's frame.
        report: the JSON-able train report (:func:`~service.core.unlabelled_report.unlabelled_report`).
        similarity: the map's frame to the room's.
        positions: ``(m, 2)`` each row's position in the room, metres (the smoothed walk for rows of ordered
            streams when the walk model ran, else the adjusted one; NaN for rows left out).
        headings: ``(m,)`` radians, world frame (robot-frame bearings; NaN otherwise).
        bundle: the adjustment, in the map's own frame.
        walk: the walk model's fit (``None`` without a known step and an ordered stream).
        scale_from_step: metres per map unit from the step length (``None`` when not known).
    """

    model: GeometricModel
    report: dict[str, Any]
    similarity: Similarity
    positions: NDArray[np.float64]
    headings: NDArray[np.float64]
    bundle: Bundle = field(repr=False)
    walk: WalkFit | None = field(repr=False)
    scale_from_step: float | None


def _streams(
    m: int, segments: ArrayLike | None, ordered: ArrayLike | None
) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """The rows' streams ``(m,)`` (consecutive equal values) and each stream's time-order flag."""
    seg = np.zeros(m, dtype=np.int64) if segments is None else np.asarray(segments, dtype=np.int64)
    if seg.shape != (m,):
        raise InvalidInputError(f"segments must be ({m},), got {seg.shape}", field="segments")
    n_streams = int(seg.max()) + 1 if m else 0
    flags = np.zeros(n_streams, dtype=np.bool_) if ordered is None else np.asarray(ordered, dtype=np.bool_)
    if flags.shape != (n_streams,) or (m and seg.min() < 0):
        raise InvalidInputError("ordered must give one flag per stream 0..max(segments)", field="segments")
    return seg, flags


def _walk(
    bundle: Bundle, seg: NDArray[np.int64], ordered: NDArray[np.bool_], step: float | None
) -> tuple[WalkFit | None, NDArray[np.int64]]:
    """The walk model over the ordered streams' rows (in stream order), and those rows; ``(None, [])`` without
    a step or an ordered stream of :data:`MIN_WALK_ROWS` positioned rows."""
    if step is None:
        return None, np.zeros(0, dtype=np.int64)
    positioned = np.isfinite(bundle.positions).all(axis=1)
    counts = np.bincount(seg[positioned], minlength=ordered.size)
    use = ordered & (counts >= MIN_WALK_ROWS)
    rows = np.flatnonzero(use[seg])
    rows = rows[np.argsort(seg[rows], kind="stable")]
    if rows.size == 0:
        return None, rows
    return fit_walk(bundle.positions[rows], bundle.row_covariances[rows], seg[rows]), rows


def _frame(
    source: str,
    frame: Frame,
    world: World,
    map_landmarks: NDArray[np.float64],
    positions: NDArray[np.float64],
    covariances: NDArray[np.float64],
    labels: NDArray[np.float64] | None,
    scale: float | None,
) -> Similarity:
    """The similarity from the map's frame to the room's by ``source`` (see the module docs)."""
    rotate = frame == "robot"
    n_labels = (
        0
        if labels is None
        else int(np.count_nonzero(np.isfinite(labels).all(axis=1) & np.isfinite(positions).all(axis=1)))
    )
    given = np.isfinite(world.landmarks).all(axis=1) & np.isfinite(map_landmarks).all(axis=1)
    if source == "auto":
        source = "labels" if n_labels >= 2 else "landmarks" if int(given.sum()) >= 2 else "room"
    if source == "labels":
        if labels is None or n_labels < 2:
            raise InvalidInputError(
                f"{n_labels} labelled positions cannot fix the frame (at least 2)", field="frame_from"
            )
        return fit_to_points(positions, labels, rotate=rotate, source="labels")
    if source == "landmarks":
        if int(given.sum()) < 2:
            raise InvalidInputError(
                "the site document gives x/y for fewer than 2 of the learned landmarks", field="frame_from"
            )
        return fit_to_points(map_landmarks, world.landmarks, rotate=rotate, source="landmarks")
    if source != "room":
        raise InvalidInputError(
            f"unknown frame source {source!r}; choose one of {list(FRAME_SOURCES)}", field="frame_from"
        )
    sim = fit_to_room(positions, covariances, world.width, world.height, scale=scale, rotate=rotate)
    return Similarity(
        sim.scale, sim.rotation, sim.translation, "room+step" if scale else "room", sim.noise_factor, sim.ambiguous
    )


def shape_covariances(
    information: NDArray[np.float64], landmarks: NDArray[np.float64], robot: bool
) -> NDArray[np.float64]:
    """``(L, 2, 2)`` each landmark's covariance with the frame held: the pseudo-inverse of the landmarks'
    information ``(2L, 2L)`` on the complement of what the bearings cannot see (translation, scale and, with
    ``robot``, rotation about the centroid), in the map's unit²; ``inf`` for a landmark not estimated."""
    L = landmarks.shape[0]
    known = np.isfinite(landmarks).all(axis=1)
    idx = np.flatnonzero(np.repeat(known, 2))
    rel = landmarks[known] - landmarks[known].mean(axis=0)
    k = rel.shape[0]
    gauge = [np.tile([1.0, 0.0], k), np.tile([0.0, 1.0], k), rel.ravel()]
    if robot:
        gauge.append(np.column_stack((-rel[:, 1], rel[:, 0])).ravel())
    Q, _ = np.linalg.qr(np.column_stack(gauge))
    proj = np.eye(2 * k) - Q @ Q.T
    info = proj @ information[np.ix_(idx, idx)] @ proj
    cov_known = np.linalg.pinv(info, rcond=1e-12, hermitian=True)
    out = np.full((L, 2, 2), np.inf)
    out[known] = np.array([cov_known[2 * j : 2 * j + 2, 2 * j : 2 * j + 2] for j in range(k)])
    return out


def train_unlabelled(
    X: ArrayLike,
    world: World,
    *,
    frame: str = "world",
    segments: ArrayLike | None = None,
    ordered: ArrayLike | None = None,
    step: float | None = None,
    labels: ArrayLike | None = None,
    frame_from: str = "auto",
) -> UnlabelledTraining:
    """Learn the geometric measure from unlabelled bearings; see the module docs.

    Args:
        X: ``(m, L)`` bearings, radians, NaN = unseen, world frame or (``frame="robot"``) from the robot's
            heading.
        world: the room and its cell grid; its landmark x/y (NaN where unknown) fix the frame only with
            ``frame_from="landmarks"`` (or ``"auto"`` without labels), and are reported beside what was learned.
        segments: ``(m,)`` each row's stream, rows of one stream consecutive (default: one stream).
        ordered: one flag per stream: its rows are in time order (default: none is).
        step: the robots' step between consecutive rows of an ordered stream, metres (``None``: unknown).
        labels: ``(m, 2)`` known positions, metres, NaN where none (a few; used only to fix the frame).
        frame_from: ``"auto"``, ``"room"``, ``"landmarks"`` or ``"labels"``.

    Raises :class:`InvalidInputError` naming ``bearings``, ``frame``, ``segments``, ``step`` or ``frame_from``.
    """
    fr = check_frame(frame)
    Xa = np.atleast_2d(np.asarray(X, dtype=np.float64))
    if Xa.ndim != 2 or Xa.shape[1] != world.n_landmarks:
        raise InvalidInputError(f"expected {world.n_landmarks} bearings per vector", field="bearings")
    if step is not None and not (math.isfinite(step) and step > 0):
        raise InvalidInputError(f"step must be a positive number of metres, got {step!r}", field="step")
    m = Xa.shape[0]
    seg, flags = _streams(m, segments, ordered)
    lab = None if labels is None else np.asarray(labels, dtype=np.float64).reshape(m, 2)
    if fr == "robot":
        rs = robot_start(Xa)
        bundle = adjust(Xa, rs.landmarks, rs.positions, headings=rs.headings)
    else:
        ls = linear_world_start(Xa)
        bundle = adjust(Xa, ls.landmarks, ls.positions)
    walk, walk_rows = _walk(bundle, seg, flags, step)
    positions, covariances = bundle.positions.copy(), bundle.row_covariances.copy()
    scale_from_step = None
    if walk is not None and step is not None:
        smoothed = walk_rows[np.isfinite(walk.positions).all(axis=1)]  # the others keep their own position
        keep = np.isfinite(walk.positions).all(axis=1)
        positions[smoothed], covariances[smoothed] = walk.positions[keep], walk.covariances[keep]
        scale_from_step = step / walk.step
    sim = _frame(frame_from, fr, world, bundle.landmarks, positions, covariances, lab, scale_from_step)
    landmarks = sim.apply(bundle.landmarks)
    cov = sim.apply_covariance(shape_covariances(bundle.information, bundle.landmarks, fr == "robot"))
    sigma = max(bundle.sigma, SIGMA_FLOOR)
    sightings = np.count_nonzero(np.isfinite(bundle.residuals), axis=0)
    room_xy = sim.apply(positions)
    why = _determination(landmarks, cov, sightings, room_xy, sigma)
    usable = np.array([w is None for w in why], dtype=np.bool_)
    need = 3 if fr == "robot" else 2  # a robot-frame pose has 3 unknowns
    if int(usable.sum()) < need:
        raise InvalidInputError(
            f"fewer than {need} landmarks are well determined without labels: "
            + "; ".join(f"landmark {j + 1}: {w}" for j, w in enumerate(why) if w),
            field="bearings",
        )
    model = GeometricModel(
        np.where(np.isfinite(landmarks), landmarks, np.nan),
        np.where(np.isfinite(cov), cov, 0.0),
        usable,
        sigma,
        world.width,
        world.height,
        world.rows,
        world.cols,
    )
    headings = bundle.headings + sim.rotation if fr == "robot" else np.full(m, np.nan)
    report = unlabelled_report(
        model, cov, sightings, why, world.landmarks, fr, sim, walk, scale_from_step, seg, flags, m
    )
    return UnlabelledTraining(model, report, sim, room_xy, headings, bundle, walk, scale_from_step)


def _determination(
    landmarks: NDArray[np.float64],
    cov: NDArray[np.float64],
    sightings: NDArray[np.int64],
    positions: NDArray[np.float64],
    sigma: float,
) -> list[str | None]:
    """Why each landmark is poorly determined (``None``: it is not), by the surveyed measure's rules
    (:mod:`service.core.triangulation`): too few sightings, or a position uncertainty seen from the paths (major
    std over the median distance) above :data:`~service.core.triangulation.MAX_INDUCED` bearing noise std."""
    out: list[str | None] = []
    for j in range(landmarks.shape[0]):
        if sightings[j] < MIN_SIGHTINGS or not np.isfinite(landmarks[j]).all():
            out.append(f"seen from {int(sightings[j])} places; at least {MIN_SIGHTINGS} are needed")
            continue
        if not np.isfinite(cov[j]).all():
            out.append("its position is not fixed by the bearings")
            continue
        dist = float(np.nanmedian(np.hypot(*(landmarks[j][None, :] - positions).T)))
        major = math.sqrt(max(float(np.linalg.eigvalsh(cov[j])[-1]), 0.0))
        induced = major / dist / sigma if dist > 0 else math.inf
        out.append(
            None
            if induced <= MAX_INDUCED
            else (
                f"its position is uncertain by {induced:.2g} bearing noise std seen from the paths (at most "
                f"{MAX_INDUCED:g}): walk closer to it, or from more sides"
            )
        )
    return out
