"""Test data for the sites tests: the 6 x 4 m lab (8 x 12 cells, 5 landmarks, one with unknown x/y) and its surveys.

The lab's document leaves ``tag-5``'s position unknown (``x``/``y`` null), as a
user would who never measured it; the robots still see it.  Its bearings are
simulated from :data:`LAB_TRUTH`, the same room with ``tag-5`` placed where it
really is, so the cell models learn it from the data alone.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from service.core.site import Site
from service.core.world import World, noisy_bearings
from sim_robot.survey import survey_observations

#: the lab's site document (as a user posts it)
LAB_DOC: dict[str, Any] = {
    "id": "lab",
    "width": 6.0,
    "height": 4.0,
    "rows": 8,
    "cols": 12,
    "landmarks": [
        {"id": "tag-1", "x": -0.5, "y": 1.0},
        {"id": "tag-2", "x": -0.5, "y": 3.0},
        {"id": "tag-3", "x": 6.5, "y": 1.0},
        {"id": "tag-4", "x": 6.5, "y": 3.0},
        {"id": "tag-5", "x": None, "y": None},
    ],
}
LAB_IDS = [lm["id"] for lm in LAB_DOC["landmarks"]]
#: the lab's document with tag-5 placed: the lab as it really is (only the simulation knows where)
LAB_PLACED_DOC: dict[str, Any] = {
    **LAB_DOC,
    "landmarks": [*LAB_DOC["landmarks"][:4], {"id": "tag-5", "x": 3.0, "y": 4.8}],
}
LAB_TRUTH: World = Site.from_document(LAB_PLACED_DOC).world
#: model settings small enough for the lab's 96 cells to train from a few observations each, quickly
LAB_MODEL: dict[str, Any] = {"min_samples": 4}


def lab_survey(n_per_cell: int, *, seed: int = 0, robot: str = "surveyor") -> list[dict[str, Any]]:
    """Labelled lab observations (JSON dicts, array-form bearings): ``n_per_cell`` at random spots of every cell."""
    observations = survey_observations(LAB_TRUTH, n_per_cell, noise_rad=0.02, seed=seed, robot_id=robot, timed=True)
    return [o.model_dump(mode="json", exclude_none=True) for o in observations]


def lab_bearings(n: int, *, seed: int = 7) -> list[list[float | None]]:
    """``n`` noisy lab bearing vectors (array form, radians) at uniformly random spots of the room."""
    rng = np.random.default_rng(seed)
    xy = np.column_stack([rng.uniform(0, LAB_TRUTH.width, n), rng.uniform(0, LAB_TRUTH.height, n)])
    return [[float(v) for v in row] for row in noisy_bearings(LAB_TRUTH, xy, 0.02, rng)]


def by_id(
    bearings: Sequence[float | None] | Mapping[str, float | None], ids: Sequence[str] = LAB_IDS
) -> dict[str, float | None]:
    """The object form of an array-form vector: ``{landmark id: bearing}``, the unseen (``None``) left out (an
    object form as it is)."""
    if isinstance(bearings, Mapping):
        return dict(bearings)
    return {i: b for i, b in zip(ids, bearings, strict=True) if b is not None}


def site_doc(site_id: str, **changes: Any) -> dict[str, Any]:
    """The lab's document under another id, with top-level keys changed."""
    return {**LAB_DOC, "id": site_id, **changes}
