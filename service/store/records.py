"""What goes into the store and what comes back out: plain frozen records, no SQL."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class NewObservation:
    """An observation about to be stored: bearings in radians (NaN = unseen), label already resolved.

    Attributes:
        robot_id: who saw it.
        t: the robot's own time stamp, seconds, or ``None``.
        bearings: ``(n_landmarks,)`` radians, wrapped, NaN where unseen.
        position: true ``(x, y)`` metres, or ``None``.
        cell: 1-based true cell (given, or derived from ``position``), or ``None`` (unlabelled).
        source: the front door it came through ("rest" | "zenoh" | ...).
        frame: ``"world"`` (absolute bearings) or ``"robot"`` (from the robot's heading).
        heading: the true heading, radians, world frame (a robot-frame survey), or ``None``.
    """

    robot_id: str
    t: float | None
    bearings: NDArray[np.float64]
    position: tuple[float, float] | None
    cell: int | None
    source: str
    frame: str = "world"
    heading: float | None = None


@dataclass(frozen=True)
class StoredObservation:
    """One stored observation as read back.

    Attributes:
        id: row id (increasing with storage order).
        robot_id: who saw it.
        t: the robot's own time stamp, seconds, or ``None``.
        received: server wall-clock time of storage, seconds since the epoch.
        bearings: ``n_landmarks`` radians, ``None`` for an unseen landmark.
        position: true ``(x, y)`` metres, or ``None``.
        cell: 1-based true cell, or ``None`` (unlabelled).
        source: the front door it came through.
        frame: ``"world"`` or ``"robot"``.
        heading: the true heading sent with it, radians, or ``None``.
    """

    id: int
    robot_id: str
    t: float | None
    received: float
    bearings: list[float | None]
    position: tuple[float, float] | None
    cell: int | None
    source: str
    frame: str = "world"
    heading: float | None = None


@dataclass(frozen=True)
class ObservationArrays:
    """Observations as arrays for training or replay.

    Attributes:
        ids: ``(m,)`` row ids, increasing.
        X: ``(m, n_landmarks)`` radians, NaN where unseen.
        cells: ``(m,)`` 1-based labels, 0 where unlabelled.
        positions: ``(m, 2)`` metres, NaN where unknown.
        robot_ids: ``m`` robot names, one per row.
        t: ``(m,)`` robot time, seconds, NaN where the observation carried none.
        robot: ``(m,)`` whether the bearings are robot-frame (else world-frame).
        headings: ``(m,)`` the true heading sent with a robot-frame row, radians, NaN where none.
    """

    ids: NDArray[np.int64]
    X: NDArray[np.float64]
    cells: NDArray[np.int64]
    positions: NDArray[np.float64]
    robot_ids: list[str]
    t: NDArray[np.float64]
    robot: NDArray[np.bool_]
    headings: NDArray[np.float64]

    def subset(self, mask: NDArray[np.bool_]) -> ObservationArrays:
        """The rows where ``mask`` ``(m,)`` is true."""
        return ObservationArrays(
            ids=self.ids[mask],
            X=self.X[mask],
            cells=self.cells[mask],
            positions=self.positions[mask],
            robot_ids=[r for r, keep in zip(self.robot_ids, mask.tolist(), strict=True) if keep],
            t=self.t[mask],
            robot=self.robot[mask],
            headings=self.headings[mask],
        )

    def __len__(self) -> int:
        return int(self.ids.shape[0])


@dataclass(frozen=True)
class ModelRecord:
    """One stored model version's header (the npz blob is read separately: it may be large).

    Attributes:
        version: the version number (increasing, never reused).
        created: when it was trained, seconds since the epoch.
        meta: the JSON metadata stored with it.
    """

    version: int
    created: float
    meta: dict[str, Any]


@dataclass(frozen=True)
class RobotSummary:
    """What the store knows about one robot.

    Attributes:
        robot_id: its name.
        last_seen: server time of its newest stored observation, seconds since the epoch.
        n_observations: how many of its observations are stored.
    """

    robot_id: str
    last_seen: float
    n_observations: int


@dataclass(frozen=True)
class SiteRecord:
    """A registered site.

    Attributes:
        site_id: its id.
        document: its site document (:meth:`service.core.site.Site.to_document`).
        file: the file of its data, relative to the main store's folder (``""``: the main store itself).
    """

    site_id: str
    document: dict[str, Any]
    file: str
