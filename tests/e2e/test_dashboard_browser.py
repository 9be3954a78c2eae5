"""The dashboard in a real headless Chromium: it loads, robots move between two screenshots, no console errors.

A trained service, a survey robot and a localizing robot publishing over zenoh
(in threads of this process); the page follows ``/events``.  The page exposes
its latest state as ``window.bearlocDashboard`` so the test can read where it
drew the robots.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from client.http import HttpClient
from service.core.world import paper_world
from sim_robot.noise import BearingSensor
from sim_robot.publisher import RobotLink
from sim_robot.robot import RobotConfig, SimRobot
from tests.e2e.cdp import Browser, chromium_binary
from tests.e2e.harness import ServiceThread, survey_observations, wait_for

pytestmark = pytest.mark.skipif(
    chromium_binary() is None, reason="chromium not installed (apt-get install chromium; .ci/system-deps does)"
)

POSITIONS_JS = """JSON.stringify((window.bearlocDashboard && window.bearlocDashboard.state)
  ? window.bearlocDashboard.state.robots.map(r => [r.robot_id, r.truth, r.estimate && r.estimate.position])
  : null)"""


@pytest.fixture()
def live_service(tmp_path: Path) -> Iterator[ServiceThread]:
    """A trained service with a survey robot and a localizing robot walking until the test ends."""
    stop = threading.Event()
    with ServiceThread(tmp_path / "dash.db") as svc:
        with HttpClient(svc.url) as http:
            http.observe(survey_observations(20))
            http.train()
        threads = []
        links = [RobotLink(rid, [svc.zenoh_endpoint]) for rid in ("s1", "l1")]
        try:
            for seed, (link, survey) in enumerate(zip(links, (True, False), strict=True)):
                config = RobotConfig(link.robot_id, speed=1.0, rate=20, survey=survey, seed=seed)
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
        second = wait_for(lambda: (p := both_robots_drawn()) and p != first and p, "the robots move on the page")
        shot2 = browser.screenshot()

        assert shot1[:8] == b"\x89PNG\r\n\x1a\n" and shot1 != shot2
        moved = {a[0] for a, b in zip(first, second, strict=True) if a[1:] != b[1:]}
        assert moved, (first, second)
        assert browser.evaluate("document.getElementById('model').textContent").startswith("model v1")
        assert browser.evaluate("document.getElementById('connection').textContent") in ("live", "reconnecting…")
        assert browser.evaluate("document.querySelectorAll('#robots tbody tr').length") == 3  # s1, l1, surveyor
        assert browser.evaluate("document.querySelectorAll('#measures tbody tr').length") == 3
        # held-out accuracy per measure is filled from the model
        assert "%" in browser.evaluate("document.querySelector('#measures tbody tr td:nth-child(2)').textContent")
        (tmp_path / "shot1.png").write_bytes(shot1)
        (tmp_path / "shot2.png").write_bytes(shot2)
        assert browser.evaluate("window.bearlocDashboard.errors.length") == 0
        assert browser.errors == []
