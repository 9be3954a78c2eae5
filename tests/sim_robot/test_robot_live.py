"""Simulated robots talking to a real service over zenoh on loopback."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from client.http import HttpClient
from service.core.world import paper_world
from sim_robot.noise import BearingSensor
from sim_robot.publisher import RobotLink
from sim_robot.robot import RobotConfig, SimRobot
from tests.e2e.harness import REPO, ServiceThread, child_env, free_port, survey_observations, wait_for


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceThread]:
    with ServiceThread(tmp_path_factory.mktemp("robots") / "bearloc.db") as svc:
        yield svc


def alive(svc: ServiceThread, robot_id: str) -> bool | None:
    robots = {r.robot_id: r for r in svc.runtime.engine.robots().robots}
    return robots[robot_id].alive if robot_id in robots else None


def test_survey_robot_feeds_labelled_observations_and_announces_itself(service: ServiceThread) -> None:
    stop = threading.Event()
    with RobotLink("surv", [service.zenoh_endpoint]) as link:
        assert link.wait_for_service(10)
        robot = SimRobot(
            RobotConfig("surv", speed=1.0, rate=50, survey=True, seed=1), paper_world(), BearingSensor(), link
        )
        walker = threading.Thread(target=robot.run, args=(None, stop), kwargs={"linger_s": 0})
        walker.start()
        try:
            wait_for(lambda: alive(service, "surv"), "the service sees surv's liveliness token")
            wait_for(lambda: robot.steps >= 150, "the robot walks 150 steps")
        finally:
            stop.set()
            walker.join()
    sent = robot.tracker.sent
    wait_for(lambda: alive(service, "surv") is False, "the token is withdrawn when the robot closes")
    with HttpClient(service.url) as http:
        stored = wait_for(
            lambda: [r for r in http.robots().robots if r.robot_id == "surv" and r.n_observations == sent],
            f"all {sent} observations stored",
        )
        assert stored
        rows = http.get_json("/observations?robot=surv&limit=1000")["observations"]
    world = paper_world()
    assert len(rows) == sent
    for row in rows:
        assert row["position"] is not None
        assert row["cell"] == int(world.cell_of((row["position"]["x"], row["position"]["y"]))[0])


def test_localizing_robot_cli_scores_its_estimates(service: ServiceThread, tmp_path: Path) -> None:
    with HttpClient(service.url) as http:
        http.observe(survey_observations(20, robot_id="trainer"))
        http.train()
    cmd = [
        sys.executable,
        "-m",
        "sim_robot",
        "--id",
        "loc1",
        "--steps",
        "100",
        "--rate",
        "40",
        "--speed",
        "4",
        "--json",
    ]
    cmd += ["--connect", service.zenoh_endpoint, "--url", service.url, "--report-every", "0.2"]
    out = subprocess.run(cmd, env=child_env(), cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    lines = [json.loads(line) for line in out.stdout.splitlines()]
    final = lines[-1]
    assert final["final"] and final["robot_id"] == "loc1" and not final["survey"]
    assert final["sent"] == 100
    assert final["estimates"] > 50  # estimates came back over zenoh and matched the robot's own observations
    assert final["accuracy"] > 0.6
    assert final["mean_error_m"] < 1.0
    assert final["model_version"] == 1
    with HttpClient(service.url) as http:
        rows = http.get_json("/observations?robot=loc1&limit=100")["observations"]
    assert rows and all(r["position"] is None and r["cell"] is None for r in rows)  # no truth on the wire


def test_robot_cli_refuses_a_bad_id_and_an_unreachable_world(tmp_path: Path) -> None:
    bad = subprocess.run(
        [sys.executable, "-m", "sim_robot", "--id", "no spaces", "--steps", "1"],
        env=child_env(), cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert bad.returncode == 2 and "robot_id" in bad.stderr
    unreachable = subprocess.run(
        [sys.executable, "-m", "sim_robot", "--id", "r", "--url", "http://127.0.0.1:9", "--steps", "1"],
        env=child_env(), cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert unreachable.returncode == 2 and "cannot get the world" in unreachable.stderr


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--connect", "garbage"], "cannot open a zenoh session"),
        (["--mode", "client", "--connect", "tcp/127.0.0.1:9"], "router or service up"),
        (["--zenoh-user", "u"], "username and password go together"),
        (["--steps", "-5"], "--steps"),
        (["--speed", "inf"], "speed"),
    ],
)
def test_robot_cli_start_up_errors_are_one_line_and_exit_2(args: list[str], says: str) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "sim_robot", "--id", "r", "--steps", "1", *args],
        env=child_env(), cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 2 and says in done.stderr, done.stderr
    assert "Traceback" not in done.stderr


def test_waiting_for_the_service_ends_when_the_robot_is_stopped() -> None:
    """No service anywhere: the wait would last an hour, but a stop (Ctrl-C) ends it at once."""
    stop = threading.Event()
    with RobotLink("waiter", [f"tcp/127.0.0.1:{free_port()}"]) as link:
        threading.Timer(0.3, stop.set).start()
        assert link.wait_for_service(3600.0, stop) is False


def test_robots_in_the_robot_frame_survey_with_their_heading_and_localize_without_one(tmp_path: Path) -> None:
    """``--frame robot``: the survey robot sends robot-frame bearings with its heading, the service learns the
    geometric and robot-frame cell parts from them, and a localizing robot that knows no heading is placed."""
    with ServiceThread(tmp_path / "bearloc.db") as svc:
        runs = []
        for config in (
            RobotConfig("rsurv", speed=3.0, rate=200, survey=True, seed=2, frame="robot"),
            RobotConfig("rloc", speed=3.0, rate=100, seed=3, frame="robot"),
        ):
            with RobotLink(config.robot_id, [svc.zenoh_endpoint]) as link:
                assert link.wait_for_service(10)
                robot = SimRobot(config, paper_world(), BearingSensor(noise_deg=1.0), link)
                runs.append(robot.run(600 if config.survey else 60, threading.Event(), linger_s=5.0))
            if config.survey:
                with HttpClient(svc.url) as http:
                    wait_for(lambda: http.robots().robots and http.robots().robots[0].n_observations == 600, "stored")
                    trained = http.train()
                assert trained.parts == ["robot_cells", "geometric"] and trained.geometric is not None
                assert trained.geometric["headings"] == "given" and trained.geometric["n_determined"] == 4
        final = runs[-1]
        assert final.estimates > 40 and final.accuracy > 0.7 and final.mean_error_m < 0.5
        with HttpClient(svc.url) as http:
            surveyed = http.get_json("/observations?robot=rsurv&limit=5")["observations"]
            localized = http.get_json("/observations?robot=rloc&limit=5")["observations"]
        assert all(r["frame"] == "robot" and r["heading"] is not None for r in surveyed)
        assert all(r["frame"] == "robot" and r["heading"] is None and r["position"] is None for r in localized)
