"""Random walks on the ground, the way the paper's robot collects training data.

A walk moves a fixed ``step`` (metres) per observation in a heading that
drifts by a random turn each step, and reflects off the walls, so consecutive
positions are about one step apart on the ground.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .errors import InvalidInputError
from .world import World


def random_walk(
    world: World,
    n: int,
    step: float,
    rng: np.random.Generator,
    turn_std: float = 0.5,
    start: tuple[float, float] | None = None,
    heading: float | None = None,
) -> NDArray[np.float64]:
    """Positions ``(n, 2)`` (metres) of a reflecting random walk in ``world``.

    Args:
        n: number of positions (one observation per step).
        step: distance travelled between consecutive positions, metres.
        rng: the generator that owns all randomness (reproducible by seed).
        turn_std: std (radians) of the heading change per step.
        start: first position; uniform in the room when ``None``.
        heading: initial heading (radians); uniform when ``None``.
    """
    if n < 1:
        raise InvalidInputError("n must be at least 1", field="n")
    if not step > 0:
        raise InvalidInputError("step must be positive", field="step")
    w, h = world.width, world.height
    pos = np.empty((n, 2))
    p = np.array(start if start is not None else rng.uniform((0, 0), (w, h)), dtype=np.float64)
    th = float(heading if heading is not None else rng.uniform(-np.pi, np.pi))
    turns = rng.normal(0.0, turn_std, size=n)
    for i in range(n):
        pos[i] = p
        th += turns[i]
        q = p + step * np.array((np.cos(th), np.sin(th)))
        # Reflect at walls (fold into the room; flip the heading component).
        for k, lim in ((0, w), (1, h)):
            if q[k] < 0 or q[k] > lim:
                q[k] = -q[k] if q[k] < 0 else 2 * lim - q[k]
                q[k] = min(max(q[k], 0.0), lim)
                th = np.pi - th if k == 0 else -th
        p = q
    return pos
