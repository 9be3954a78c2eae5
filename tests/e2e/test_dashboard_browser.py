"""The dashboard in a real headless Chromium: live robots, sites of any shape, switching sites, uncovered cells.

* A trained service, a survey robot and a localizing robot publishing over zenoh
  (in threads of this process); the page follows ``/events``.
* One service with three sites of different shapes (the 3 x 5 m paper room, a
  6 x 4 m lab of 8 x 12 cells with landmarks outside the room and one without
  x/y, a 20 x 2 m corridor): each page load and each switch of the site selector
  is screenshotted and checked from the page's own layout
  (``window.bearlocDashboard.layout``: scale, offsets, the room's rectangle,
  every label's box) and from the canvas's pixels (the room's walls are the only
  ``#222`` pixels; uncovered cells carry the hatch colour).

Screenshots go to the test's ``tmp_path`` and, when ``BEARLOC_SCREENSHOTS`` names
a folder, there too (to look at them).
"""

from __future__ import annotations

import json
import math
import os
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from client.http import HttpClient
from service import wire
from service.core.world import paper_world
from sim_robot.noise import BearingSensor
from sim_robot.publisher import RobotLink
from sim_robot.robot import RobotConfig, SimRobot
from tests.api.servers import ThreadServer, settings_for
from tests.api.test_dashboard_events import CORRIDOR, LAB, LAB_HIDDEN, observations_at
from tests.e2e.cdp import Browser, chromium_binary
from tests.e2e.harness import ServiceThread, survey_observations, wait_for

pytestmark = pytest.mark.skipif(
    chromium_binary() is None, reason="chromium not installed (apt-get install chromium; .ci/system-deps does)"
)

POSITIONS_JS = """JSON.stringify((window.bearlocDashboard && window.bearlocDashboard.state)
  ? window.bearlocDashboard.state.robots.map(r => [r.robot_id, r.truth, r.estimate && r.estimate.position])
  : null)"""

#: what the page drew, read back from the page and its canvas: the layout it exposes, the canvas's CSS box, the
#: bounding box of the room-wall colour (#222) and, per cell asked for in ``window.__cells``, how many pixels of the
#: cell's middle carry the hatch colour
DRAWN_JS = """(() => {
  const d = window.bearlocDashboard, c = document.getElementById('room');
  if (!d || !d.layout || !d.site) return null;
  const g = c.getContext('2d'), img = g.getImageData(0, 0, c.width, c.height).data;
  const near = (i, r, gr, b, tol) => Math.abs(img[i] - r) <= tol && Math.abs(img[i + 1] - gr) <= tol
    && Math.abs(img[i + 2] - b) <= tol;
  let x0 = Infinity, y0 = Infinity, x1 = -1, y1 = -1;
  for (let y = 0; y < c.height; y++) for (let x = 0; x < c.width; x++) {
    if (near((y * c.width + x) * 4, 34, 34, 34, 3)) {
      x0 = Math.min(x0, x); y0 = Math.min(y0, y); x1 = Math.max(x1, x); y1 = Math.max(y1, y);
    }
  }
  const s = d.site, L = d.layout, cw = s.width / s.cols, ch = s.height / s.rows, hatch = {};
  for (const cell of (window.__cells || [])) {
    const row = Math.floor((cell - 1) / s.cols), col = (cell - 1) % s.cols;
    const left = L.room.x + col * cw * L.scale, top = L.room.y + (s.rows - row - 1) * ch * L.scale;
    const w = cw * L.scale, h = ch * L.scale;
    let n = 0;
    for (let y = Math.ceil(top + h / 3); y < top + 2 * h / 3; y++) {
      for (let x = Math.ceil(left + w / 3); x < left + 2 * w / 3; x++) {
        if (near((y * c.width + x) * 4, 140, 149, 159, 12)) n++;
      }
    }
    hatch[cell] = n;
  }
  const css = c.getBoundingClientRect();
  return JSON.stringify({ site: s, layout: L, state_site: d.state ? d.state.site : null,
    robots: d.state ? d.state.robots.map(r => r.robot_id) : [],
    placed_robots: d.state ? d.state.robots.filter(r => r.truth || (r.estimate && r.estimate.position))
      .map(r => r.robot_id) : [], walls: [x0, y0, x1 + 1, y1 + 1],
    css: [css.width, css.height], selector: document.getElementById('site').value, hatch,
    unplaced_text: document.getElementById('unplaced').textContent, errors: d.errors });
})()"""


@pytest.fixture()
def live_service(tmp_path: Path) -> Iterator[ServiceThread]:
    """A trained service with a survey robot, a localizing robot and a localizing robot without a compass
    (robot-frame bearings: its estimates carry a heading) walking until the test ends."""
    stop = threading.Event()
    with ServiceThread(tmp_path / "dash.db") as svc:
        with HttpClient(svc.url) as http:
            http.observe(survey_observations(20))
            http.train()
        threads = []
        links = [RobotLink(rid, [svc.zenoh_endpoint]) for rid in ("s1", "l1", "h1")]
        kinds = ((True, "world"), (False, "world"), (False, "robot"))
        try:
            for seed, (link, (survey, frame)) in enumerate(zip(links, kinds, strict=True)):
                config = RobotConfig(link.robot_id, speed=1.0, rate=20, survey=survey, seed=seed, frame=frame)
                robot = SimRobot(config, paper_world(), BearingSensor(), link)
                thread = threading.Thread(target=robot.run, args=(None, stop), kwargs={"linger_s": 0}, daemon=True)
                thread.start()
                threads.append(thread)
            yield svc
        finally:
            stop.set()
            for thread in threads:
                thread.join(timeout=10)
            for link in links:
                link.close()


def positions(browser: Browser) -> list[Any] | None:
    raw = browser.evaluate(POSITIONS_JS)
    return json.loads(raw) if raw else None


def test_dashboard_draws_live_robots_without_errors(live_service: ServiceThread, tmp_path: Path) -> None:
    page = httpx.get(live_service.url + "/", timeout=10)
    assert page.status_code == 200 and "<canvas" in page.text
    assert httpx.get(live_service.url + "/static/../app.py", timeout=10).status_code == 404

    with Browser(tmp_path / "profile") as browser:
        browser.call("Page.navigate", url=live_service.url + "/")

        def both_robots_drawn() -> list[Any] | None:
            p = positions(browser)
            if not p:
                return None
            p = [row for row in p if row[0] in ("s1", "l1")]  # "surveyor" (the training data) stands still
            by_id = {rid: (truth, est) for rid, truth, est in p}
            ok = by_id.get("s1", (None, None))[0] and by_id["s1"][1] and by_id.get("l1", (None, None))[1]
            return p if ok else None

        first = wait_for(both_robots_drawn, "the page shows s1 (truth + estimate) and l1 (estimate)")
        shot1 = browser.screenshot()

        def moved_on() -> list[Any] | None:
            p = both_robots_drawn()
            return p if p and p != first else None

        second = wait_for(moved_on, "the robots move on the page")
        shot2 = browser.screenshot()

        assert shot1[:8] == b"\x89PNG\r\n\x1a\n" and shot1 != shot2
        moved = {a[0] for a, b in zip(first, second, strict=True) if a[1:] != b[1:]}
        assert moved, (first, second)
        assert browser.evaluate("document.getElementById('model').textContent").startswith("model v1")
        assert browser.evaluate("document.getElementById('connection').textContent") in ("live", "reconnecting…")
        assert browser.evaluate("document.querySelectorAll('#robots tbody tr').length") == 4  # s1, l1, h1, surveyor
        measures = len(wire.MEASURES) + 1  # the cell measures and geometric
        assert browser.evaluate("document.querySelectorAll('#measures tbody tr').length") == measures
        # held-out accuracy per measure is filled from the model
        assert "%" in browser.evaluate("document.querySelector('#measures tbody tr td:nth-child(2)').textContent")
        _keep(tmp_path, "live-1.png", shot1)
        _keep(tmp_path, "live-2.png", shot2)
        assert browser.evaluate("window.bearlocDashboard.errors.length") == 0
        assert browser.errors == []


HEADINGS_JS = """JSON.stringify((() => {
  const d = window.bearlocDashboard;
  if (!d || !d.layout || !d.state) return null;
  const h1 = d.state.robots.find(r => r.robot_id === 'h1');
  return { arrows: d.layout.headings, estimate: h1 && h1.estimate,
           others: d.state.robots.filter(r => r.robot_id !== 'h1').map(r => r.estimate && r.estimate.heading) };
})())"""


def test_dashboard_draws_the_heading_of_a_robot_without_a_compass(live_service: ServiceThread, tmp_path: Path) -> None:
    """h1 sends robot-frame bearings: its estimate (geometric) carries a heading, and the page draws an arrow from
    its ring that way (canvas y points down); the world-frame robots get no arrow."""
    with Browser(tmp_path / "profile") as browser:
        browser.call("Page.navigate", url=live_service.url + "/")

        def arrow_drawn() -> dict[str, Any] | None:
            raw = browser.evaluate(HEADINGS_JS)
            got = json.loads(raw) if raw else None
            if not got or not got["estimate"] or got["estimate"].get("heading") is None:
                return None
            mine = [a for a in got["arrows"] if a["robot"] == "h1"]
            return got if mine and mine[0]["heading"] == got["estimate"]["heading"] else None

        got = wait_for(arrow_drawn, "the page draws h1's heading")
        est = got["estimate"]
        assert est["metric"] == "geometric" and est["heading_std"] is not None
        (arrow,) = [a for a in got["arrows"] if a["robot"] == "h1"]
        (x0, y0), (x1, y1) = arrow["from"], arrow["to"]
        drawn = math.atan2(-(y1 - y0), x1 - x0)  # back to counter-clockwise from +x
        assert abs(math.remainder(drawn - est["heading"], 2 * math.pi)) < 1e-6, (arrow, est)
        assert math.isclose(math.hypot(x1 - x0, y1 - y0), 24.0, rel_tol=1e-9)
        assert {a["robot"] for a in got["arrows"]} == {"h1"}  # world-frame estimates have no heading
        assert all(h is None for h in got["others"])
        _keep(tmp_path, "heading.png", browser.screenshot())
        assert browser.evaluate("window.bearlocDashboard.errors.length") == 0
        assert browser.errors == []


# -- sites of any shape ---------------------------------------------------------------------

#: the lab's survey covers its lower half only: cells 49..96 stay uncovered
LAB_COVERED = range(1, 49)


@pytest.fixture()
def three_sites(tmp_path: Path) -> Iterator[ThreadServer]:
    """paper (default, no data), the lab (half surveyed, trained) and the corridor (a survey robot, no model)."""
    settings = settings_for(tmp_path / "sites.db", sites=[LAB, CORRIDOR], graph={"enabled": False})
    with ThreadServer(settings) as srv, httpx.Client(base_url=srv.base_url, timeout=60.0) as c:
        survey = observations_at(LAB, "lab-surveyor", 15 * len(LAB_COVERED), cells=LAB_COVERED, hidden=LAB_HIDDEN)
        assert c.post("/sites/lab/observations", json={"observations": survey}).status_code == 202
        assert c.post("/sites/lab/models/train", json={}).status_code == 200
        rows = observations_at(CORRIDOR, "corridor-bot", 30, cells=[1, 2, 20, 21, 40])
        assert c.post("/sites/corridor/observations", json={"observations": rows}).status_code == 202
        yield srv


def drawn(browser: Browser, cells: list[int] | None = None) -> dict[str, Any] | None:
    """What the page drew (see :data:`DRAWN_JS`), with the hatch count of ``cells``."""
    browser.evaluate(f"window.__cells = {json.dumps(cells or [])}")
    raw = browser.evaluate(DRAWN_JS)
    return json.loads(raw) if raw else None


def check_drawing(d: dict[str, Any], doc: dict[str, Any]) -> None:
    """The room of site ``doc`` is drawn at its own aspect ratio, and every label lies inside the canvas."""
    layout, site = d["layout"], d["site"]
    assert site["id"] == doc["id"] == layout["site"] == d["selector"]
    width, height = layout["canvas"]["width"], layout["canvas"]["height"]
    room = layout["room"]
    # one scale for both axes: the room's drawn ratio is the site's
    assert math.isclose(room["w"] / room["h"], doc["width"] / doc["height"], rel_tol=1e-9), (room, doc)
    assert math.isclose(room["w"], doc["width"] * layout["scale"], rel_tol=1e-9)
    assert math.isclose(room["h"], doc["height"] * layout["scale"], rel_tol=1e-9)
    # the walls on the canvas are where the layout says (the pixels, not only the numbers)
    x0, y0, x1, y1 = d["walls"]
    for got, want in ((x0, room["x"]), (y0, room["y"]), (x1, room["x"] + room["w"]), (y1, room["y"] + room["h"])):
        assert abs(got - want) <= 2.0, (d["walls"], room)
    assert math.isclose((x1 - x0) / (y1 - y0), doc["width"] / doc["height"], rel_tol=0.03)
    # the canvas is shown unstretched
    assert math.isclose(d["css"][0] / d["css"][1], width / height, rel_tol=0.01), (d["css"], width, height)
    # every landmark with a position is inside the canvas; the room fits too
    for lm in doc["landmarks"]:
        if lm["x"] is not None:
            px = room["x"] + lm["x"] * layout["scale"]
            py = room["y"] + (doc["height"] - lm["y"]) * layout["scale"]
            assert 0 <= px <= width and 0 <= py <= height, lm
    assert room["x"] >= 0 and room["y"] >= 0 and room["x"] + room["w"] <= width and room["y"] + room["h"] <= height
    # every label's box inside the canvas
    labels = layout["labels"]
    for box in labels:
        assert box["x"] >= 0 and box["y"] >= 0, box
        assert box["x"] + box["w"] <= width and box["y"] + box["h"] <= height, (box, width, height)
    kinds: dict[str, list[str]] = {}
    for box in labels:
        kinds.setdefault(box["kind"], []).append(box["text"])
    n_cells = doc["rows"] * doc["cols"]
    assert sorted(kinds.get("cell", []), key=int) == [str(i) for i in range(1, n_cells + 1)]
    assert layout["hiddenCellLabels"] == 0
    placed = [lm["id"] for lm in doc["landmarks"] if lm["x"] is not None]
    assert kinds["landmark"] == placed
    assert len(kinds["axis"]) == 3 and any(doc["id"] in t for t in kinds["caption"])
    unplaced = [lm["id"] for lm in doc["landmarks"] if lm["x"] is None]
    assert layout["unplaced"] == unplaced
    for lm_id in unplaced:
        assert lm_id in d["unplaced_text"]
    for robot_id in d["placed_robots"] if d["state_site"] == doc["id"] else []:
        assert robot_id in kinds.get("robot", []), (robot_id, kinds.get("robot"))


def test_each_site_is_drawn_at_its_aspect_with_every_label_inside(three_sites: ThreadServer, tmp_path: Path) -> None:
    """Load the page for the lab and the corridor, switch sites with the selector; check each drawing by its layout
    and its pixels, and that the lab's uncovered cells are hatched (its covered ones not)."""
    with Browser(tmp_path / "profile") as browser, httpx.Client(base_url=three_sites.base_url, timeout=60.0) as c:
        # the lab, from the URL
        browser.call("Page.navigate", url=three_sites.base_url + "/?site=lab")
        wait_for(lambda: (d := drawn(browser)) and d["state_site"] == "lab" and d, "the lab's first state drawn")
        walker = observations_at(LAB, "lab-walker", 5, cells=[10, 20, 30], labelled=False, hidden=LAB_HIDDEN)
        assert c.post("/sites/lab/observations", json={"observations": walker}).status_code == 202
        snap = three_sites.runtime.sites.get("lab").snapshot
        assert snap is not None
        uncovered = [i + 1 for i, ok in enumerate(snap.classifier.usable_) if not ok]
        assert set(range(49, 97)) <= set(uncovered)
        covered = [cell for cell in (1, 14, 27, 40) if cell not in uncovered]
        probe = [60, 75, 96, *covered]

        def lab_with_robots() -> dict[str, Any] | None:
            d = drawn(browser, probe)
            ok = d and {"lab-walker", "lab-surveyor"} <= set(d["robots"]) and d["layout"]["shaded"]
            return d if ok else None

        lab = wait_for(lab_with_robots, "the lab with its walker, its surveyor and its uncovered cells")
        _keep(tmp_path, "lab.png", browser.screenshot())
        check_drawing(lab, LAB)
        assert lab["layout"]["shaded"] == uncovered
        assert all(lab["hatch"][str(cell)] > 0 for cell in (60, 75, 96)), lab["hatch"]
        assert covered and all(lab["hatch"][str(cell)] == 0 for cell in covered), lab["hatch"]
        assert "of 96 cells covered" in browser.evaluate("document.getElementById('coverage').textContent")
        legend = browser.evaluate("document.querySelector('.legend .hatch').parentElement.textContent")
        assert "uncovered" in legend

        # switch to the corridor with the selector: another room, another shape, none of the lab's robots
        browser.evaluate(
            "(s => { s.value = 'corridor'; s.dispatchEvent(new Event('change')); })(document.getElementById('site'))"
        )

        def corridor_drawn() -> dict[str, Any] | None:
            d = drawn(browser)
            ok = (
                d
                and d["layout"]["site"] == "corridor"
                and d["state_site"] == "corridor"
                and "corridor-bot" in d["robots"]
            )
            return d if ok else None

        corridor = wait_for(corridor_drawn, "the corridor drawn after switching the selector")
        _keep(tmp_path, "corridor.png", browser.screenshot())
        check_drawing(corridor, CORRIDOR)
        assert not {"lab-walker", "lab-surveyor"} & set(corridor["robots"])
        assert corridor["layout"]["shaded"] == []  # no model: nothing is called uncovered
        assert corridor["layout"]["canvas"] != lab["layout"]["canvas"]
        assert "site=corridor" in browser.evaluate("window.location.search")

        # and the paper room (the default), by the selector too
        browser.evaluate(
            "(s => { s.value = 'paper'; s.dispatchEvent(new Event('change')); })(document.getElementById('site'))"
        )
        paper = wait_for(
            lambda: (d := drawn(browser)) and d["layout"]["site"] == "paper" and d["state_site"] == "paper" and d,
            "the paper room drawn after switching back",
        )
        _keep(tmp_path, "paper.png", browser.screenshot())
        check_drawing(paper, paper_doc(c))
        assert paper["robots"] == []

        # a fresh load of the corridor by its URL draws the same frame as the switch did
        browser.call("Page.navigate", url=three_sites.base_url + "/?site=corridor")
        again = wait_for(
            lambda: (d := drawn(browser)) and d["layout"]["site"] == "corridor" and d, "the corridor loaded by URL"
        )
        assert again["layout"]["room"] == corridor["layout"]["room"]
        for d in (lab, corridor, paper, again):
            assert d["errors"] == []
        assert browser.errors == []
        # nothing from outside the service: no CDN, no external script, style or font
        browser.evaluate("1")  # collect the events that arrived meanwhile
        assert any(url.endswith("/static/layout.js") for url in browser.requests), browser.requests
        outside = [u for u in browser.requests if not u.startswith((three_sites.base_url, "data:", "about:"))]
        assert outside == [], outside


def paper_doc(c: httpx.Client) -> dict[str, Any]:
    """The paper room's document, as ``GET /sites`` lists it."""
    listing = c.get("/sites").json()
    doc: dict[str, Any] = next(s for s in listing["sites"] if s["id"] == "paper")
    return doc


def _keep(tmp_path: Path, name: str, png: bytes) -> None:
    """Write a screenshot to ``tmp_path`` and, when ``BEARLOC_SCREENSHOTS`` is set, to that folder too."""
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    (tmp_path / name).write_bytes(png)
    folder = os.environ.get("BEARLOC_SCREENSHOTS")
    if folder:
        Path(folder).mkdir(parents=True, exist_ok=True)
        (Path(folder) / name).write_bytes(png)
