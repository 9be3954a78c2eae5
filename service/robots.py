"""The robot table: every robot the service has stored observations from or seen alive over zenoh.

Kept in memory (restored from the store's per-robot summaries at start) so that
``GET /robots`` and the dashboard never query the observations table.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass

from service import wire


@dataclass
class _Robot:
    last_seen: float | None = None
    n_observations: int = 0
    alive: bool = False


class RobotTable:
    """Last-seen time, observation count and liveliness per robot id; safe to use from any thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._robots: dict[str, _Robot] = {}

    def restore(self, summaries: Iterable[tuple[str, float | None, int]]) -> None:
        """Load ``(robot_id, last_seen, n_observations)`` rows (the store's summaries at start)."""
        with self._lock:
            for robot_id, last_seen, n in summaries:
                self._robots[robot_id] = _Robot(last_seen, n)

    def note_stored(self, robot_ids: Iterable[str]) -> None:
        """Count one stored observation for each id in ``robot_ids`` (repeats allowed), seen now."""
        now = time.time()
        with self._lock:
            for robot_id in robot_ids:
                robot = self._robots.setdefault(robot_id, _Robot())
                robot.last_seen = now
                robot.n_observations += 1

    def set_alive(self, robot_id: str, alive: bool) -> None:
        """Record a robot's liveliness (its zenoh token appeared or went away)."""
        with self._lock:
            self._robots.setdefault(robot_id, _Robot()).alive = alive

    def listing(self) -> wire.RobotList:
        """Every robot, by id."""
        with self._lock:
            return wire.RobotList(
                robots=[
                    wire.RobotInfo(robot_id=k, alive=r.alive, last_seen=r.last_seen, n_observations=r.n_observations)
                    for k, r in sorted(self._robots.items())
                ]
            )
