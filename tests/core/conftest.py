"""Shared fixtures of the core tests: the paper's room and its training/test sets."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from service.core.world import World, paper_world


@pytest.fixture(scope="session")
def paper() -> World:
    """The paper's 3 x 5 room with four landmarks."""
    return paper_world()


@pytest.fixture(scope="session")
def paper_train(paper: World) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Noise-free bearings on an 8 x 8 lattice per cell, with their 1-based cells."""
    positions, cells = paper.lattice_positions(8)
    return paper.bearings(positions), cells


@pytest.fixture(scope="session")
def paper_test(paper: World) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Noise-free bearings of 60 random points per cell (seed 7), with their cells."""
    positions, cells = paper.random_positions(60, np.random.default_rng(7))
    return paper.bearings(positions), cells
