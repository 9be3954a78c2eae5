"""An endless reflecting random walk, drawn chunk by chunk from :func:`service.core.walk.random_walk`.

The core walk produces a fixed number of positions; a robot runs until it is
stopped, so :class:`Walker` asks the core for ``chunk`` positions at a time and
starts each chunk where the last one ended, heading the way the robot was last
moving, so the path has no seam.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from service.core.walk import random_walk
from service.core.world import World


class Walker:
    """Positions of a robot walking at ``step`` metres per observation, reflecting at the walls.

    Args:
        world: the room it walks in.
        step: distance between consecutive positions, metres (speed / rate).
        rng: owns all randomness (a seed gives the same walk).
        turn_std: std of the heading change per step, radians.
        chunk: how many positions to draw from the core walk at once.
    """

    def __init__(
        self, world: World, step: float, rng: np.random.Generator, turn_std: float = 0.5, chunk: int = 256
    ) -> None:
        if chunk < 2:
            raise ValueError("chunk must be at least 2")
        self.world = world
        self.step = step
        self._rng = rng
        self._turn_std = turn_std
        self._chunk = chunk
        self._buffer: NDArray[np.float64] = np.empty((0, 2))
        self._next = 0
        self._start: tuple[float, float] | None = None
        self._heading: float | None = None

    def _refill(self) -> None:
        path = random_walk(
            self.world, self._chunk + 1, self.step, self._rng, self._turn_std, start=self._start, heading=self._heading
        )
        if self._start is not None:
            path = path[1:]  # the first point of a continuation repeats the last position handed out
        self._buffer, self._next = path, 0
        last, before = path[-1], path[-2]
        self._start = (float(last[0]), float(last[1]))
        self._heading = float(np.arctan2(last[1] - before[1], last[0] - before[0]))

    def next_position(self) -> NDArray[np.float64]:
        """The robot's next position, ``(2,)`` metres, inside the room."""
        if self._next >= len(self._buffer):
            self._refill()
        p = self._buffer[self._next]
        self._next += 1
        return p
