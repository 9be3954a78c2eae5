"""survey_observations: labelled observations in every cell, reproducible by seed."""

from __future__ import annotations

from collections import Counter

import numpy as np

from service.core.world import paper_world
from sim_robot.survey import survey_observations


def test_every_cell_gets_its_share_with_the_truth_and_bearings_near_the_true_ones() -> None:
    world = paper_world()
    obs = survey_observations(world, 4, noise_rad=0.01, seed=1, robot_id="s1", with_cell=True)
    assert len(obs) == 4 * world.n_cells
    assert Counter(o.cell for o in obs) == {c: 4 for c in range(1, world.n_cells + 1)}
    xy = np.array([[o.position.x, o.position.y] for o in obs if o.position is not None])
    assert xy.shape == (len(obs), 2)
    assert world.cell_of(xy).tolist() == [o.cell for o in obs]
    residual = np.array([o.bearings for o in obs]) - world.bearings(xy)
    residual = (residual + np.pi) % (2 * np.pi) - np.pi
    assert 0.005 < float(np.std(residual)) < 0.02  # the requested 0.01 rad of noise
    assert all(o.robot_id == "s1" and o.t is None for o in obs)


def test_the_same_seed_gives_the_same_survey_and_timed_numbers_them() -> None:
    world = paper_world()
    a = survey_observations(world, 2, noise_rad=0.05, seed=7, timed=True)
    b = survey_observations(world, 2, noise_rad=0.05, seed=7, timed=True)
    c = survey_observations(world, 2, noise_rad=0.05, seed=8, timed=True)
    assert a == b
    assert [o.bearings for o in a] != [o.bearings for o in c]
    assert [o.t for o in a] == [float(i) for i in range(len(a))]
    assert all(o.cell is None for o in a)
