"""The dashboard's event streams on a real server: a bounded document per site, and each site's data its own.

Two sites on one server (the default ``paper`` and a 6 x 4 m ``lab``): estimates
made by one site's engine must never show in another site's events, whether
the stream is asked for as ``/events?site=ID`` or ``/sites/{site}/events``.
The helpers here (site documents, observations for any site) also serve the
browser test (``tests/e2e/test_dashboard_browser.py``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from service.api.routes_dashboard import MAX_ROBOTS, TOP_CELLS, _compact
from service.core.site import Site
from tests.api.servers import ThreadServer, settings_for, walk

#: a 6 x 4 m lab of 8 x 12 cells: landmarks outside the room on three sides (a long id at the far right, whose
#: label cannot go right of it), one inside, one without x/y
LAB: dict[str, Any] = {
    "id": "lab",
    "width": 6.0,
    "height": 4.0,
    "rows": 8,
    "cols": 12,
    "landmarks": [
        {"id": "tag-1", "x": -0.5, "y": 1.0},
        {"id": "beacon-east-wall", "x": 6.6, "y": 3.5},
        {"id": "tag-3", "x": 3.0, "y": 4.4},
        {"id": "tag-4", "x": 1.5, "y": 0.5},
        {"id": "tag-7", "x": None, "y": None},
    ],
}
#: where ``tag-7`` really is: the robots see it, the site document does not know it
LAB_HIDDEN = {"tag-7": (3.0, -0.8)}
#: a 20 x 2 m corridor of 2 x 20 cells, landmarks beyond both ends and one above the middle
CORRIDOR: dict[str, Any] = {
    "id": "corridor",
    "width": 20.0,
    "height": 2.0,
    "rows": 2,
    "cols": 20,
    "landmarks": [
        {"id": "c-west", "x": -0.6, "y": 1.0},
        {"id": "c-east", "x": 20.6, "y": 1.0},
        {"id": "c-mid", "x": 10.0, "y": 2.5},
    ],
}


def observations_at(
    doc: dict[str, Any],
    robot: str,
    n: int,
    *,
    cells: Sequence[int] | None = None,
    labelled: bool = True,
    hidden: dict[str, tuple[float, float]] | None = None,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """``n`` observations (JSON dicts) of ``robot`` at random spots of the site ``doc`` (only in ``cells`` when given),
    with 0.5 degree noise; bearings to landmarks without x/y come from ``hidden`` positions.  ``labelled``: with the
    true position."""
    placed = {
        **doc,
        "landmarks": [
            {"id": lm["id"], "x": lm["x"], "y": lm["y"]}
            if lm["x"] is not None
            else {"id": lm["id"], "x": (hidden or {})[lm["id"]][0], "y": (hidden or {})[lm["id"]][1]}
            for lm in doc["landmarks"]
        ],
    }
    world = Site.from_document(placed).world
    rng = np.random.default_rng(seed)
    wanted = list(cells) if cells is not None else list(range(1, world.n_cells + 1))
    chosen = rng.choice(wanted, size=n)
    cw, ch = world.cell_size
    xy = np.array(
        [
            (
                ((c - 1) % world.cols + rng.uniform(0.05, 0.95)) * cw,
                ((c - 1) // world.cols + rng.uniform(0.05, 0.95)) * ch,
            )
            for c in chosen
        ]
    )
    bearings = world.bearings(xy) + rng.normal(0.0, np.deg2rad(0.5), size=(n, world.n_landmarks))
    bearings = (bearings + np.pi) % (2 * np.pi) - np.pi
    out = []
    for i in range(n):
        row: dict[str, Any] = {"robot_id": robot, "t": float(i), "bearings": [float(b) for b in bearings[i]]}
        if labelled:
            row["position"] = {"x": float(xy[i, 0]), "y": float(xy[i, 1])}
        out.append(row)
    return out


def states(client: httpx.Client, path: str, *, until: float = 6.0) -> Iterator[dict[str, Any]]:
    """The ``state`` documents of one stream at ``path``, read for at most ``until`` seconds (one stream lasts 5 s)."""
    end = time.monotonic() + until
    with client.stream("GET", path, timeout=30.0) as events:
        assert events.status_code == 200, events.read()
        assert events.headers["content-type"].startswith("text/event-stream")
        for line in events.iter_lines():
            if line.startswith("data: "):
                yield json.loads(line.removeprefix("data: "))
            if time.monotonic() > end:
                return


def first_state(client: httpx.Client, path: str = "/events") -> dict[str, Any]:
    """The first ``state`` document of the stream at ``path``."""
    for doc in states(client, path):
        return doc
    raise AssertionError(f"{path} ended without a state event")


def test_a_state_event_shows_at_most_max_robots_and_counts_them_all(server: ThreadServer, client: httpx.Client) -> None:
    """Robot ids come from clients: an event listing every id ever seen would grow without bound."""
    rows = [{**row, "robot_id": f"r{i}"} for i, row in enumerate(walk(MAX_ROBOTS + 50))]
    assert client.post("/observations", json={"observations": rows}).status_code == 202
    doc = first_state(client)
    robots = doc["robots"]
    assert isinstance(robots, list) and len(robots) == MAX_ROBOTS
    assert doc["n_robots"] == MAX_ROBOTS + 50
    assert doc["site"] == "paper"


@pytest.fixture
def two_sites(tmp_path: Path) -> Iterator[ThreadServer]:
    """A service with the default site ``paper`` and the ``lab``, both empty."""
    with ThreadServer(settings_for(tmp_path / "bearloc.db", sites=[LAB], graph={"enabled": False})) as srv:
        yield srv


def test_each_site_streams_only_its_own_robots_and_estimates(two_sites: ThreadServer) -> None:
    """Estimates of a robot in the lab come from the lab's engine: they show in the lab's streams (both spellings),
    never in paper's, and paper's robot never in the lab's; each document names its site."""
    with httpx.Client(base_url=two_sites.base_url, timeout=60.0) as c:
        survey = observations_at(LAB, "lab-surveyor", 12 * 96, hidden=LAB_HIDDEN)
        assert c.post("/sites/lab/observations", json={"observations": survey}).status_code == 202
        assert c.post("/sites/lab/models/train", json={}).status_code == 200
        # the paper room gets a robot of its own, with observations but no model (so no estimates)
        assert c.post("/observations", json={"observations": walk(5, robot="paper-bot")}).status_code == 202

        for path in ("/events", "/events?site=paper", "/events?site=lab", "/sites/lab/events", "/sites/paper/events"):
            first_state(c, path)  # every hub exists now: estimates made from here on reach their site's hub
        walker = observations_at(LAB, "lab-walker", 20, labelled=False, hidden=LAB_HIDDEN, seed=5)
        assert c.post("/sites/lab/observations", json={"observations": walker}).status_code == 202

        for path in ("/events?site=lab", "/sites/lab/events"):
            doc = next(d for d in states(c, path) if (_robot(d, "lab-walker") or {}).get("estimate"))
            assert doc["site"] == "lab"
            assert _robot(doc, "paper-bot") is None
            estimate = (_robot(doc, "lab-walker") or {})["estimate"]
            assert estimate["model_version"] == 1 and "probabilities" not in estimate
            top = estimate["top"]  # the most probable cells, not all 96: an event stays small on a big site
            assert 0 < len(top) <= TOP_CELLS and top[0][0] == estimate["cell"]
            assert [pr for _, pr in top] == sorted((pr for _, pr in top), reverse=True) and sum(
                pr for _, pr in top
            ) <= 1 + 1e-9
            assert doc["model"]["version"] == 1
            assert (_robot(doc, "lab-surveyor") or {}).get("truth") is not None

        for path in ("/events", "/events?site=paper", "/sites/paper/events"):
            seen = list(states(c, path, until=1.5))
            assert seen and all(d["site"] == "paper" for d in seen)
            assert all(_robot(d, "lab-walker") is None and _robot(d, "lab-surveyor") is None for d in seen), path
            assert all(d["model"] is None and d["coverage"] is None for d in seen)  # the lab's model is not paper's
            assert any(_robot(d, "paper-bot") for d in seen)


def test_uncovered_cells_are_the_active_snapshots_unusable_ones(two_sites: ThreadServer) -> None:
    """``coverage.uncovered`` names exactly the cells the lab's classifier cannot predict (too few samples)."""
    with httpx.Client(base_url=two_sites.base_url, timeout=60.0) as c:
        survey = observations_at(LAB, "lab-surveyor", 15 * 40, cells=range(1, 41), hidden=LAB_HIDDEN)
        assert c.post("/sites/lab/observations", json={"observations": survey}).status_code == 202
        assert c.post("/sites/lab/models/train", json={}).status_code == 200
        doc = first_state(c, "/sites/lab/events")
        snap = two_sites.runtime.sites.get("lab").snapshot
        assert snap is not None
        expected = [i + 1 for i, ok in enumerate(snap.classifier.usable_) if not ok]
        assert doc["coverage"] == {"n_cells": 96, "uncovered": expected, "model_version": 1}
        assert set(range(41, 97)) <= set(expected) and len(expected) < 96


def test_a_stream_of_an_unknown_site_is_404(two_sites: ThreadServer) -> None:
    """The site is checked before any stream starts, with the API's one error shape; an id no site can have is an
    unknown site too, as on every ``/sites/{site}/...`` route."""
    with httpx.Client(base_url=two_sites.base_url, timeout=30.0) as c:
        for path in ("/events?site=nowhere", "/sites/nowhere/events"):
            r = c.get(path)
            assert r.status_code == 404, (path, r.text)
            assert "nowhere" in r.json()["detail"][0]["msg"]
        for path in ("/events?site=no%20such", "/sites/no%20such/events", "/sites/no%20such/world"):
            assert c.get(path).status_code == 404, path


def test_each_site_shows_at_most_max_robots(two_sites: ThreadServer) -> None:
    """The bound holds per site: the lab's many robots fill the lab's event, not paper's."""
    with httpx.Client(base_url=two_sites.base_url, timeout=60.0) as c:
        rows = [
            {**row, "robot_id": f"b{i}"}
            for i, row in enumerate(observations_at(LAB, "x", MAX_ROBOTS + 20, hidden=LAB_HIDDEN))
        ]
        assert c.post("/sites/lab/observations", json={"observations": rows}).status_code == 202
        lab = first_state(c, "/events?site=lab")
        assert len(lab["robots"]) == MAX_ROBOTS and lab["n_robots"] == MAX_ROBOTS + 20
        assert first_state(c, "/events")["n_robots"] == 0


def _robot(doc: dict[str, Any], robot_id: str) -> dict[str, Any] | None:
    """The robot ``robot_id`` of a state document, or ``None``."""
    return next((r for r in doc["robots"] if r["robot_id"] == robot_id), None)


def test_an_estimate_shows_its_most_probable_cells_only() -> None:
    """On a 10,000-cell site an event shows :data:`TOP_CELLS` cells per robot, most probable first, not 10,000."""
    probs = [0.0] * 10_000
    for cell, pr in ((7, 0.5), (9_999, 0.3), (42, 0.1), (43, 0.1)):
        probs[cell - 1] = pr
    est: Any = {"cell": 7, "probabilities": probs, "neuron_probabilities": [1.0], "robot_id": "r", "position": None}
    shown = _compact(est)
    assert shown["top"] == [[7, 0.5], [9_999, 0.3], [42, 0.1], [43, 0.1]]  # zeros left out, ties by cell
    assert "probabilities" not in shown and "neuron_probabilities" not in shown and shown["cell"] == 7
    spread: Any = {**est, "probabilities": [1e-4] * 10_000}
    assert [c for c, _ in _compact(spread)["top"]] == list(range(1, TOP_CELLS + 1))
    assert _compact({**est, "probabilities": None})["top"] is None  # type: ignore[typeddict-item]


def test_a_site_deleted_and_added_again_streams_from_its_new_engine(two_sites: ThreadServer) -> None:
    """A hub follows one engine: after ``DELETE /sites/x`` and a new ``POST /sites`` under the same id, the stream
    shows the new site's (empty) state, not the robots of the one deleted; the hubs never outnumber the sites."""
    doc = {**CORRIDOR, "id": "annex"}
    with httpx.Client(base_url=two_sites.base_url, timeout=60.0) as c:
        assert c.post("/sites", json=doc).status_code == 201
        rows = observations_at(doc, "old-bot", 5)
        assert c.post("/sites/annex/observations", json={"observations": rows}).status_code == 202
        assert [r["robot_id"] for r in first_state(c, "/sites/annex/events")["robots"]] == ["old-bot"]
        assert c.delete("/sites/annex", params={"purge": "true"}).status_code == 204
        assert c.post("/sites", json={**doc, "width": 30.0}).status_code == 201
        again = first_state(c, "/sites/annex/events")
        assert again["site"] == "annex" and again["robots"] == [] and again["n_robots"] == 0
        assert c.delete("/sites/annex", params={"purge": "true"}).status_code == 204
        first_state(c, "/events?site=lab")  # a new hub prunes the hubs of sites no longer served
        assert set(two_sites.app.state.dashboard_hubs) <= set(two_sites.runtime.sites.ids())
