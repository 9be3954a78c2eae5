"""Site documents the tests add to a real service with ``POST /sites``: a second room, and one the robots refuse.

* ``lab``: a 6 x 4 m room, 8 rows x 12 columns of 0.5 m cells, five landmarks
  with x/y (one per short wall pair plus one above the far wall), ids
  ``tag-1..tag-5``;
* ``blind``: a 2 x 2 m room whose landmark ``tag-a`` has no known position:
  the service models it, but bearings cannot be simulated there.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from client.http import HttpClient
from service import wire
from service.core.site import Site
from sim_robot.survey import survey_observations

LAB: dict[str, Any] = {
    "id": "lab",
    "width": 6.0,
    "height": 4.0,
    "rows": 8,
    "cols": 12,
    "landmarks": [
        {"id": "tag-1", "x": -0.5, "y": 0.5},
        {"id": "tag-2", "x": -0.5, "y": 3.5},
        {"id": "tag-3", "x": 6.5, "y": 0.5},
        {"id": "tag-4", "x": 6.5, "y": 3.5},
        {"id": "tag-5", "x": 3.0, "y": 4.8},
    ],
}
BLIND: dict[str, Any] = {
    "id": "blind",
    "width": 2.0,
    "height": 2.0,
    "rows": 2,
    "cols": 2,
    "landmarks": [{"id": "tag-a", "x": None, "y": None}, {"id": "tag-b", "x": 1.0, "y": 2.5}],
}


def lab_site() -> Site:
    """The ``lab`` document as a core site."""
    return Site.from_document(LAB)


def add_sites(url: str) -> None:
    """``POST /sites`` of ``lab`` and ``blind`` on the service at ``url`` (201 new, 200 already there)."""
    with HttpClient(url) as http:
        for doc in (LAB, BLIND):
            http.add_site(doc)


def write_site_file(folder: Path, doc: dict[str, Any]) -> Path:
    """``doc`` as ``{folder}/{id}.json``; returns its path."""
    path = folder / f"{doc['id']}.json"
    path.write_text(json.dumps(doc))
    return path


def lab_survey(n_per_cell: int, robot_id: str = "lab-surveyor", seed: int = 0) -> list[wire.Observation]:
    """Labelled observations of every lab cell (noise 0.5 degree)."""
    return survey_observations(
        lab_site().world, n_per_cell, noise_rad=float(np.deg2rad(0.5)), seed=seed, robot_id=robot_id, with_cell=True
    )


def lab_centre_bearings(cell: int) -> dict[str, float]:
    """The true bearings by landmark id at the centre of lab cell ``cell`` (1-based)."""
    site = lab_site()
    centre = site.world.cell_centres()[cell - 1]
    return dict(zip(site.landmark_ids, site.world.bearings(centre).tolist(), strict=True))
