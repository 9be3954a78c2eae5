"""Survey data: labelled observations as a surveying robot reports them, in one call.

A model needs labelled observations (bearings with the true position) in every
cell before it can localize anything.  Tests, benchmarks and tools that need a
trained model build such a survey here instead of each drawing its own random
positions and noise.
"""

from __future__ import annotations

import numpy as np

from service import wire
from service.core.world import World, noisy_bearings


def survey_observations(
    world: World,
    n_per_cell: int,
    *,
    noise_rad: float,
    seed: int = 0,
    robot_id: str = "surveyor",
    timed: bool = False,
    with_cell: bool = False,
) -> list[wire.Observation]:
    """``n_per_cell`` observations at uniformly random spots of every cell of ``world``, cell after cell.

    Each holds the true bearings to every landmark plus Gaussian noise of
    ``noise_rad`` radians (:func:`~service.core.world.noisy_bearings`) and its
    true position (metres); ``t`` is its index (seconds) when ``timed`` and its
    true 1-based cell is set when ``with_cell``.  One generator seeded with
    ``seed`` draws the positions, then the noise, so a seed always gives the same
    survey.
    """
    rng = np.random.default_rng(seed)
    positions, cells = world.random_positions(n_per_cell, rng)
    bearings = noisy_bearings(world, positions, noise_rad, rng)
    return [
        wire.Observation(
            robot_id=robot_id,
            t=float(i) if timed else None,
            bearings=bearings[i].tolist(),
            position=wire.Position(x=float(positions[i, 0]), y=float(positions[i, 1])),
            cell=int(cells[i]) if with_cell else None,
        )
        for i in range(len(bearings))
    ]
