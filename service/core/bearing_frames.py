"""Bearing frames: world bearings (from the room's x axis) and robot bearings (from the robot's heading).

A camera on a robot measures each landmark's angle counter-clockwise from the
robot's own heading ``h`` (radians, world frame): a *robot-frame* bearing
``b_robot = wrap(b_world - h)``.  Indoors there is no compass, so ``h`` is
unknown at query time.  Two things follow:

* the geometric measure (:mod:`service.core.geometric`) estimates ``x, y`` and
  ``h`` together;
* the three cell measures answer from **heading-invariant features**: each
  bearing minus the bearing of one *reference* landmark, wrapped
  (:func:`heading_invariant`).  They are the same for a world-frame and a
  robot-frame vector taken at the same place, so cell models trained on them
  learn from observations of either frame.

The reference and a missing reference, decided here once: the reference is one
fixed landmark per model (:func:`choose_reference`: the landmark seen in the most
training rows, the lowest index on a tie), so feature ``k`` always means the same
pair of landmarks.  A row that does not see the reference has no features (all
NaN, :func:`invariant_rows` is ``False`` for it): the cell measures cannot answer
it (a bearing relative to another landmark would be a different feature) and
training leaves it out; the geometric measure, which needs no reference, still
answers it.  With ``L`` landmarks there are ``L - 1`` features, in landmark order
with the reference left out (:func:`feature_landmarks`).

Headings are answered wrapped to ``(-pi, pi]`` (:func:`wrap_heading`); bearings
stay in ``[-pi, pi)`` (:func:`service.core.angles.wrap`).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .angles import TWO_PI, wrap
from .errors import InvalidInputError

Frame = Literal["world", "robot"]

#: the bearing frames, the default first
FRAMES: tuple[str, ...] = ("world", "robot")


def check_frame(frame: object, field: str = "frame") -> Frame:
    """``frame`` if it names a frame (``"world"`` or ``"robot"``), else :class:`InvalidInputError` naming ``field``."""
    if frame == "world":
        return "world"
    if frame == "robot":
        return "robot"
    raise InvalidInputError(f"unknown frame {frame!r}; choose one of {list(FRAMES)}", field=field)


def wrap_heading(headings: ArrayLike) -> NDArray[np.float64]:
    """Headings (radians, any shape) wrapped into ``(-pi, pi]``; NaN stays NaN."""
    return -wrap(-np.asarray(headings, dtype=np.float64))


def check_headings(headings: ArrayLike, m: int, field: str = "heading") -> NDArray[np.float64]:
    """``m`` headings (radians) as a ``(m,)`` array wrapped to ``(-pi, pi]``.

    A heading must be a finite number within ``[-2pi, 2pi]`` (larger ones are
    almost always degrees sent as radians, as for bearings).  Raises
    :class:`InvalidInputError` naming ``field`` (``heading.3`` for the fourth of several).
    """
    try:
        h = np.asarray(headings, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InvalidInputError("headings must be numbers (radians)", field=field) from None
    if h.size != m:
        raise InvalidInputError(f"expected {m} headings, got {h.size}", field=field)
    bad = np.flatnonzero(~(np.isfinite(h) & (np.abs(h) <= TWO_PI)))
    if bad.size:
        where = field if m == 1 else f"{field}.{int(bad[0])}"
        raise InvalidInputError(
            f"a heading must be a finite number of radians in [-2pi, 2pi], got {h[bad[0]]!r}", field=where
        )
    return wrap_heading(h)


def to_robot(X_world: ArrayLike, headings: ArrayLike) -> NDArray[np.float64]:
    """Robot-frame bearings ``wrap(b - h)`` of world bearings ``X_world`` ``(m, L)`` seen with headings ``(m,)``."""
    X = np.atleast_2d(np.asarray(X_world, dtype=np.float64))
    h = np.asarray(headings, dtype=np.float64).reshape(-1, 1)
    return wrap(X - h)


def to_world(X_robot: ArrayLike, headings: ArrayLike) -> NDArray[np.float64]:
    """World-frame bearings ``wrap(b + h)`` of robot bearings ``X_robot`` ``(m, L)`` seen with headings ``(m,)``."""
    X = np.atleast_2d(np.asarray(X_robot, dtype=np.float64))
    h = np.asarray(headings, dtype=np.float64).reshape(-1, 1)
    return wrap(X + h)


def choose_reference(X: ArrayLike) -> int:
    """The reference landmark of :func:`heading_invariant` for training rows ``X`` ``(m, L)``: the one seen in the
    most rows (the lowest index on a tie)."""
    a = np.atleast_2d(np.asarray(X, dtype=np.float64))
    if a.shape[1] < 2:
        raise InvalidInputError("heading-invariant features need at least 2 landmarks", field="bearings")
    return int(np.argmax(np.count_nonzero(~np.isnan(a), axis=0)))


def feature_landmarks(n_landmarks: int, reference: int) -> NDArray[np.intp]:
    """``(L - 1,)`` the landmark of each heading-invariant feature (every landmark but the reference, in order)."""
    if not 0 <= reference < n_landmarks:
        raise InvalidInputError(f"reference must be in 0..{n_landmarks - 1}, got {reference}", field="reference")
    return np.array([j for j in range(n_landmarks) if j != reference], dtype=np.intp)


def heading_invariant(X: ArrayLike, reference: int) -> NDArray[np.float64]:
    """Heading-invariant features of bearings ``X`` ``(m, L)`` (either frame, radians, NaN = unseen).

    Returns ``(m, L - 1)``: ``wrap(b_j - b_reference)`` for every landmark ``j`` but
    the reference, NaN where ``j`` is unseen, a whole row of NaN where the reference is
    unseen (see the module docs).  Adding any heading to a row leaves its features
    unchanged up to rounding.
    """
    a = np.atleast_2d(np.asarray(X, dtype=np.float64))
    others = feature_landmarks(a.shape[1], reference)
    return wrap(a[:, others] - a[:, reference : reference + 1])


def invariant_rows(F: ArrayLike) -> NDArray[np.bool_]:
    """``(m,)`` whether each feature row of :func:`heading_invariant` can be scored (it sees the reference and at
    least one other landmark)."""
    f = np.atleast_2d(np.asarray(F, dtype=np.float64))
    return np.asarray(~np.isnan(f).all(axis=1), dtype=np.bool_)
