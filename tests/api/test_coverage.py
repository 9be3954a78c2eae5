"""Coverage: a model says which cells it cannot predict (issue 20 item 7, "no silent bad answers").

A short survey of a 6 x 4 m lab (8 x 12 cells, five landmarks) that covers only
its first row of cells -- 12 of 96 -- trained with a good held-out accuracy (the
held-out rows come from the same 12 cells) and no warning, and then a robot
anywhere else was always wrong.  Now the train answer, ``GET /models`` and the
report list the 84 uncovered cells with ``coverage`` 0.125, and training logs a
warning.  A real uvicorn server on a loopback port over a real SQLite file.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from service.core.world import World, noisy_bearings
from tests.api.servers import ThreadServer, settings_for, survey
from tests.site_data import LAB_PLACED_DOC

#: the lab: 6 x 4 m, 8 rows x 12 columns of 0.5 m cells, five placed landmarks
LAB_DOC = LAB_PLACED_DOC
LAB = World(6.0, 4.0, 8, 12, np.array([(lm["x"], lm["y"]) for lm in LAB_DOC["landmarks"]]), "lab")
SURVEYED = list(range(1, 13))  # the first row of cells
UNCOVERED = list(range(13, 97))


def lab_settings(db: Path) -> Any:
    """A test server's settings with the lab as its default site (graph off: the cell part is the point)."""
    return settings_for(db, sites=[LAB_DOC], default_site="lab", graph={"enabled": False})


def short_survey(cells: list[int], per_cell: int = 20, seed: int = 0) -> list[dict[str, Any]]:
    """Labelled lab observations (JSON dicts) at random spots of ``cells`` only, 1 degree of noise."""
    rng = np.random.default_rng(seed)
    rows = []
    for cell in cells:
        x0, y0, x1, y1 = LAB.cell_bounds(cell)
        xy = rng.uniform((x0, y0), (x1, y1), size=(per_cell, 2))
        for p, b in zip(xy, noisy_bearings(LAB, xy, np.deg2rad(1.0), rng), strict=True):
            rows.append({"robot_id": "surveyor", "bearings": list(map(float, b)), "position": {"x": p[0], "y": p[1]}})
    return rows


def test_a_survey_of_12_of_96_cells_names_the_84_uncovered_ones_everywhere(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with ThreadServer(lab_settings(tmp_path / "lab.db")) as srv, httpx.Client(base_url=srv.base_url) as c:
        assert c.get("/world").json()["rows"] == 8
        assert c.post("/observations", json={"observations": short_survey(SURVEYED)}).status_code == 202
        with caplog.at_level(logging.WARNING):
            r = c.post("/models/train", json={})
        assert r.status_code == 200, r.text
        trained = r.json()
        assert trained["parts"] == ["cells", "robot_cells", "geometric"]
        assert trained["uncovered"] == UNCOVERED and trained["coverage"] == 0.125
        assert "84 of 96 cells" in trained["notes"]["cells"]
        assert max(trained["accuracy"].values()) > 0.5  # the held-out rows come from the same 12 cells
        warned = [rec.getMessage() for rec in caplog.records if rec.levelno == logging.WARNING]
        assert any("coverage 12.5%" in m and "84 of 96 cells" in m for m in warned), warned

        listed = c.get("/models").json()["models"]
        assert [(m["uncovered"], m["coverage"]) for m in listed] == [(UNCOVERED, 0.125)]
        report = c.get(f"/models/{trained['version']}/report").json()
        assert report["uncovered"] == UNCOVERED and report["coverage"] == 0.125
        assert report["notes"] == trained["notes"]
        # what the robot then saw: no estimate in an uncovered cell, ever
        rng = np.random.default_rng(5)
        xy = rng.uniform((0, 0.5), (6.0, 4.0), size=(50, 2))  # anywhere but the surveyed first row
        queries = [{"bearings": list(map(float, b))} for b in noisy_bearings(LAB, xy, np.deg2rad(1.0), rng)]
        answers = c.post("/localize", json={"queries": queries}).json()["estimates"]
        assert all(a["cell"] in SURVEYED for a in answers)


def test_a_full_survey_covers_every_cell_and_says_nothing(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    with ThreadServer(lab_settings(tmp_path / "lab.db")) as srv, httpx.Client(base_url=srv.base_url) as c:
        c.post("/observations", json={"observations": short_survey(list(range(1, 97)), per_cell=12)})
        with caplog.at_level(logging.WARNING):
            trained = c.post("/models/train", json={}).json()
        assert trained["uncovered"] == [] and trained["coverage"] == 1.0 and "cells" not in trained["notes"]
        assert not [r for r in caplog.records if "coverage" in r.getMessage()]
        assert c.get("/models").json()["models"][0]["coverage"] == 1.0


def test_a_som_only_model_covers_no_cell(tmp_path: Path) -> None:
    """Unlabelled data alone gives a SOM-only model: its cell part predicts no cell, so coverage 0, all uncovered."""
    from tests.api.servers import walk

    settings = settings_for(tmp_path / "db.sqlite", graph={"som_rows": 3, "som_cols": 3})
    with ThreadServer(settings) as srv, httpx.Client(base_url=srv.base_url, timeout=60) as c:
        c.post("/observations", json={"observations": walk(400)})
        r = c.post("/models/train", json={})
        assert r.status_code == 200, r.text
        trained = r.json()
        assert trained["parts"] == ["graph", "som"]
        assert trained["coverage"] == 0.0 and trained["uncovered"] == list(range(1, 16))
        info = c.get("/models").json()["models"][0]
        assert info["coverage"] == 0.0 and len(info["uncovered"]) == 15


def test_partial_coverage_in_the_paper_room_too(tmp_path: Path) -> None:
    """Three of the paper room's 15 cells left out of the survey: exactly those are uncovered."""
    rows = [o for o in survey(20, seed=2) if o["position"]["y"] >= 1.0]  # the bottom row of cells (1-3) left out
    with ThreadServer(settings_for(tmp_path / "db.sqlite")) as srv, httpx.Client(base_url=srv.base_url) as c:
        c.post("/observations", json={"observations": rows})
        trained = c.post("/models/train", json={}).json()
        assert trained["uncovered"] == [1, 2, 3] and trained["coverage"] == pytest.approx(12 / 15)
