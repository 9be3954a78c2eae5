"""What the robot's bearing sensor reports: noisy bearings, some landmarks unseen.

Built on :func:`service.core.world.noisy_bearings`; this module only converts
to wire conventions (NaN -> ``None``, i.e. ``null`` on the wire) and refuses
to emit a reading in which no landmark was seen, since the wire schema (and
the service) reject all-null bearing vectors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from service.core.world import World, noisy_bearings


@dataclass(frozen=True)
class BearingSensor:
    """A bearing sensor with Gaussian noise and random dropouts.

    Attributes:
        noise_deg: standard deviation of the bearing noise, degrees.
        p_unseen: probability that each landmark is independently not seen.
    """

    noise_deg: float = 2.0
    p_unseen: float = 0.0

    def __post_init__(self) -> None:
        if not self.noise_deg >= 0:
            raise ValueError(f"noise_deg must be >= 0, got {self.noise_deg}")
        if not 0 <= self.p_unseen < 1:
            raise ValueError(f"p_unseen must be in [0, 1), got {self.p_unseen}")

    def read(self, world: World, xy: ArrayLike, rng: np.random.Generator) -> list[float | None] | None:
        """Bearings (radians, wrapped to ``[-pi, pi)``) from position ``xy`` ``(2,)`` metres.

        Returns one entry per landmark, ``None`` where unseen, or ``None`` for
        the whole reading when every landmark happened to be unseen.
        """
        b = noisy_bearings(
            world, np.asarray(xy, dtype=np.float64)[None, :], np.deg2rad(self.noise_deg), rng, self.p_unseen
        )[0]
        if np.all(np.isnan(b)):
            return None
        return [None if np.isnan(v) else float(v) for v in b]
