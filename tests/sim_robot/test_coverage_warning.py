"""Warnings for people: the simulated robot and the demo say when the active model leaves cells uncovered.

A model that cannot predict some cells localizes a robot there somewhere else,
always; the robot's status lines and final report, and the demo's status lines
and summary, say so (issue 20 item 7).  The live test runs ``python -m
sim_robot`` against a real service over zenoh on loopback, trained on a survey
that leaves the paper room's bottom row of cells (1-3) out.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from collections.abc import Iterator

import pytest

from client.coverage import coverage_warning
from client.http import HttpClient
from service import wire
from service.demo import Demo
from sim_robot.cli import format_report, json_report
from sim_robot.robot import RobotConfig, SimRobot
from sim_robot.tracker import AccuracyReport
from tests.e2e.harness import REPO, ServiceThread, child_env, survey_observations

PARTIAL = wire.ModelInfo(
    version=3, created=0.0, active=True, parts=["cells"], n_observations=240, uncovered=[1, 2, 3], coverage=0.8
)
FULL = wire.ModelInfo(version=4, created=0.0, active=True, parts=["cells"], n_observations=300, coverage=1.0)
REPORT = AccuracyReport(
    sent=10, estimates=9, hits=0, accuracy=0.0, recent_accuracy=0.0, mean_error_m=1.5, unknown=0, model_version=3
)


def test_the_warning_names_the_uncovered_cells_and_the_coverage() -> None:
    text = coverage_warning(PARTIAL)
    assert text is not None
    assert "model v3 leaves 3 cells uncovered (coverage 80.0%): 1, 2, 3" in text
    assert coverage_warning(FULL) is None
    many = PARTIAL.model_copy(update={"uncovered": list(range(13, 97)), "coverage": 0.125})
    long = coverage_warning(many)
    assert long is not None and "84 cells uncovered (coverage 12.5%): 13, 14" in long and ", ..." in long


def test_status_lines_carry_the_warning_and_keep_their_format() -> None:
    plain = format_report("r1", False, REPORT)
    assert plain.endswith("model v3") and "WARNING" not in plain
    warned = format_report("r1", False, REPORT, coverage_warning(PARTIAL))
    assert warned.startswith(plain) and "WARNING model v3 leaves 3 cells uncovered" in warned
    doc = json.loads(json_report("r1", False, REPORT, final=True, warning=coverage_warning(PARTIAL)))
    assert doc["final"] and doc["model_version"] == 3 and "3 cells uncovered" in doc["warning"]
    assert json.loads(json_report("r1", False, REPORT))["warning"] is None


class _FakeLink:
    """A link that only answers the model list (the robot asks once per model version)."""

    def __init__(self, listing: wire.ModelList | None) -> None:
        self.listing = listing
        self.asked = 0

    def models(self) -> wire.ModelList | None:
        self.asked += 1
        return self.listing


def test_the_robot_asks_once_per_model_version() -> None:
    from service.core.world import paper_world
    from sim_robot.noise import BearingSensor

    link = _FakeLink(wire.ModelList(models=[PARTIAL], active=3))
    robot = SimRobot(RobotConfig("r1"), paper_world(), BearingSensor(), link)  # type: ignore[arg-type]
    assert robot.check_model() is None and link.asked == 0  # no estimate yet: no version to ask about
    robot.tracker.model_version = 3
    assert "3 cells uncovered" in (robot.check_model() or "")
    robot.check_model()
    assert link.asked == 1
    link.listing = wire.ModelList(models=[PARTIAL, FULL], active=4)
    robot.tracker.model_version = 4  # a retrained model covers everything: the warning goes
    assert robot.check_model() is None and link.asked == 2


def _demo() -> Demo:
    return Demo(argparse.Namespace(attach="http://127.0.0.1:9", seconds=0.0, every=1.0))


def test_the_demo_warns_in_its_status_line_and_summary() -> None:
    demo = _demo()
    robots = wire.RobotList(robots=[])
    line = demo.status_line(robots, wire.ModelList(models=[PARTIAL], active=3))
    assert line.endswith("WARNING 3 cells uncovered")
    assert "WARNING" not in demo.status_line(robots, wire.ModelList(models=[FULL], active=4))
    demo.last_model = PARTIAL
    summary = demo.summary([("service", 0)]).splitlines()
    at = next(i for i, s in enumerate(summary) if s.startswith("last trained model v3"))
    assert summary[at + 1].startswith("WARNING model v3 leaves 3 cells uncovered (coverage 80.0%): 1, 2, 3")
    assert summary[-1] == "stopped cleanly: service"
    demo.last_model = FULL
    assert "WARNING" not in demo.summary([("service", 0)])


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceThread]:
    with ServiceThread(tmp_path_factory.mktemp("coverage") / "bearloc.db") as svc:
        yield svc


def test_a_localizing_robot_warns_when_the_model_leaves_cells_uncovered(service: ServiceThread) -> None:
    rows = [o for o in survey_observations(20, robot_id="trainer") if o.cell not in (1, 2, 3)]
    with HttpClient(service.url) as http:
        http.observe(rows)
        trained = http.train()
    assert trained.uncovered == [1, 2, 3] and math.isclose(trained.coverage or 0.0, 12 / 15)
    cmd = [sys.executable, "-m", "sim_robot", "--id", "loc-cov", "--steps", "60", "--rate", "40", "--speed", "4"]
    cmd += ["--json", "--connect", service.zenoh_endpoint, "--url", service.url, "--report-every", "0.2"]
    out = subprocess.run(cmd, env=child_env(), cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    lines = [json.loads(line) for line in out.stdout.splitlines()]
    final = lines[-1]
    assert final["final"] and final["model_version"] == trained.version
    assert f"model v{trained.version} leaves 3 cells uncovered" in final["warning"]
    assert final["sent"] == 60 and final["estimates"] > 0  # the rest of the report as before
