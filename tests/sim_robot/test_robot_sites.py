"""``bearloc robot --site`` / ``--site-file``: a simulated robot working in a second site of a real service.

The service serves the shipped ``paper`` site (its default) and, added with
``POST /sites``, ``lab`` (6 x 4 m, 8 x 12 cells, five placed landmarks) and
``blind`` (a landmark without x/y).  A robot in ``lab`` publishes on
``bearloc/sites/lab/robot/{id}/observation``: its observations are stored in
``lab`` and never in the default site, and its estimates come back on
``lab``'s estimate keys.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from client.http import HttpClient
from client.local import free_port
from service import wire
from tests.e2e.harness import REPO, ServiceThread, child_env, wait_for
from tests.site_docs import BLIND, LAB, add_sites, lab_site, lab_survey, write_site_file


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceThread]:
    with ServiceThread(tmp_path_factory.mktemp("robot-sites") / "bearloc.db") as svc:
        add_sites(svc.url)
        yield svc


def robot_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "sim_robot", *args]


def run_robot(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(robot_cmd(*args), env=child_env(), cwd=REPO, capture_output=True, text=True, timeout=90)


def robot_entry(http: HttpClient, robot_id: str) -> wire.RobotInfo | None:
    """``robot_id``'s entry in the client's site's ``GET /robots``, if any."""
    return next((r for r in http.robots().robots if r.robot_id == robot_id), None)


def test_survey_robot_with_site_stores_its_observations_in_that_site_only(service: ServiceThread) -> None:
    """``--site lab --survey``: the document from GET /sites/lab, the observations in lab, none in the default."""
    cmd = robot_cmd("--id", "lab-s1", "--site", "lab", "--survey", "--url", service.url)
    cmd += ["--connect", service.zenoh_endpoint, "--rate", "50", "--speed", "2", "--json", "--report-every", "0.2"]
    proc = subprocess.Popen(cmd, env=child_env(), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with HttpClient(service.url, site="lab") as lab:
            seen = wait_for(
                lambda: (r := robot_entry(lab, "lab-s1")) is not None and r.alive and r.n_observations >= 50 and r,
                "lab lists lab-s1 alive with 50 observations",
            )
            assert seen
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    final = json.loads(out.splitlines()[-1])
    assert final["final"] and final["robot_id"] == "lab-s1" and final["survey"]
    with HttpClient(service.url, site="lab") as lab, HttpClient(service.url) as default:
        wait_for(
            lambda: (r := robot_entry(lab, "lab-s1")) is not None and r.n_observations == final["sent"],
            "every observation stored in lab",
        )
        rows = lab.get_json("/observations?robot=lab-s1&limit=10000")["observations"]
        assert robot_entry(default, "lab-s1") is None
        assert default.get_json("/observations?robot=lab-s1")["observations"] == []
    world = lab_site().world
    assert len(rows) == final["sent"]
    for row in rows:  # positions in the 6 x 4 room, cells of its 96, five bearings each
        x, y = row["position"]["x"], row["position"]["y"]
        assert 0 <= x <= 6 and 0 <= y <= 4 and len(row["bearings"]) == 5
        assert row["cell"] == int(world.cell_of((x, y))[0])


def test_localizing_robot_with_site_file_gets_estimates_on_the_sites_keys(
    service: ServiceThread, tmp_path: Path
) -> None:
    """``--site-file lab.json`` (no service URL needed): estimates come from lab's model on lab's estimate keys
    (the default site has no model at all, so every estimate is lab's)."""
    with HttpClient(service.url, site="lab") as lab:
        lab.observe(lab_survey(20))
        assert lab.train().version == 1
    with HttpClient(service.url) as default:
        assert default.models().active is None
    site_file = write_site_file(tmp_path, LAB)
    done = run_robot(
        "--id", "lab-l1", "--site-file", str(site_file), "--connect", service.zenoh_endpoint,
        "--steps", "100", "--rate", "40", "--speed", "2", "--noise-deg", "0.5", "--json", "--report-every", "0.2",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    final = json.loads(done.stdout.splitlines()[-1])
    assert final["sent"] == 100 and final["final"] and not final["survey"]
    assert final["estimates"] > 50  # estimates came back on bearloc/sites/lab/robot/lab-l1/estimate
    assert final["model_version"] == 1
    assert final["mean_error_m"] < 1.0
    with HttpClient(service.url, site="lab") as lab:
        rows = lab.get_json("/observations?robot=lab-l1&limit=100")["observations"]
    assert rows and all(r["position"] is None and len(r["bearings"]) == 5 for r in rows)


def test_the_coverage_warning_reads_the_robots_own_sites_model(service: ServiceThread, tmp_path: Path) -> None:
    """A robot in site ``half`` (the lab's room, surveyed in its lower 48 cells only) warns about *that* site's model
    (read on ``bearloc/sites/half/models``), not about the default site's (which has none)."""
    half = {**LAB, "id": "half"}
    with HttpClient(service.url) as default:
        default.add_site(half)
    with HttpClient(service.url, site="half") as http:
        http.observe([o for o in lab_survey(20) if o.cell is not None and o.cell <= 48])
        assert http.train().version == 1
    done = run_robot(
        "--id", "half-l1", "--site-file", str(write_site_file(tmp_path, half)), "--connect", service.zenoh_endpoint,
        "--steps", "60", "--rate", "40", "--speed", "2", "--json", "--report-every", "0.2",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    final = json.loads(done.stdout.splitlines()[-1])
    assert final["estimates"] > 30 and final["model_version"] == 1
    assert final["warning"] is not None and "model v1 leaves 48 cells uncovered" in final["warning"]


def test_a_site_with_unplaced_landmarks_is_refused_with_one_line(service: ServiceThread, tmp_path: Path) -> None:
    """From the service or from a file, a landmark without x/y cannot be simulated: one line, exit 2, no
    zenoh session opened (the endpoint is a closed port in client mode, which would fail differently)."""
    nowhere = ["--mode", "client", "--connect", f"tcp/127.0.0.1:{free_port()}", "--steps", "1"]
    for source in (["--site", "blind", "--url", service.url], ["--site-file", str(write_site_file(tmp_path, BLIND))]):
        done = run_robot("--id", "r", *source, *nowhere)
        assert done.returncode == 2, done.stderr
        assert done.stderr.count("\n") == 1 and "Traceback" not in done.stderr
        assert "site 'blind' cannot be simulated: landmark tag-a has no x/y" in done.stderr


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--site", "nope"], "cannot get site 'nope'"),
        (["--site", "no/slash"], "site id must be"),
        (["--site", "paper", "--site-file", "LAB"], "but the site file"),
        (["--site-file", "MISSING"], "cannot read site file"),
        (["--site-file", "BAD"], "site file"),
        (["--world", "paper", "--site", "lab"], "--world is the old name"),
        (["--site-file", "LAB4"], "site file's site 'lab' is not the service's: rows 4 != 8"),
        (["--site-file", "ELSEWHERE"], "cannot check site 'elsewhere' of the site file at http"),
    ],
)
def test_site_option_errors_are_one_line_and_exit_2(
    service: ServiceThread, tmp_path: Path, args: list[str], says: str
) -> None:
    lab4 = tmp_path / "lab4"
    lab4.mkdir()
    files = {
        "LAB": str(write_site_file(tmp_path, LAB)),
        "LAB4": str(write_site_file(lab4, {**LAB, "rows": 4})),
        "ELSEWHERE": str(write_site_file(tmp_path, {**LAB, "id": "elsewhere"})),
        "MISSING": str(tmp_path / "missing.json"),
        "BAD": str(tmp_path / "bad.toml"),
    }
    (tmp_path / "bad.toml").write_text("id = 'x'\nwidth = -1\n")
    argv = [files.get(a, a) for a in args]
    done = run_robot("--id", "r", *argv, "--url", service.url, "--steps", "1", "--wait-service", "0")
    assert done.returncode == 2, done.stderr
    assert says in done.stderr and done.stderr.count("\n") == 1, done.stderr
    assert "Traceback" not in done.stderr


def test_a_site_file_can_place_landmarks_the_service_knows_by_id_only(service: ServiceThread, tmp_path: Path) -> None:
    """The service's ``blind`` has ``tag-a`` without x/y; a site file of the same room and ids that places it lets a
    robot survey ``blind`` (with ``--url`` the layouts are checked equal, positions aside)."""
    placed = {**BLIND, "landmarks": [{"id": "tag-a", "x": 1.0, "y": -0.5}, BLIND["landmarks"][1]]}
    site_file = write_site_file(tmp_path, placed)
    done = run_robot(
        "--id", "blind-s", "--site-file", str(site_file), "--url", service.url, "--survey",
        "--connect", service.zenoh_endpoint, "--steps", "20", "--rate", "50", "--json",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    with HttpClient(service.url, site="blind") as blind:
        stored = wait_for(
            lambda: (r := robot_entry(blind, "blind-s")) is not None and r.n_observations == 20,
            "the 20 observations stored in blind",
        )
    assert stored


def test_old_world_option_still_walks_the_paper_room(service: ServiceThread) -> None:
    """``--world paper`` (the old option, now hidden) is the paper room on the default site's keys."""
    done = run_robot(
        "--id", "old-w", "--world", "paper", "--survey", "--connect", service.zenoh_endpoint,
        "--steps", "20", "--rate", "50", "--json",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    with HttpClient(service.url) as default:

        def all_twenty() -> list[dict[str, Any]] | None:
            rows: list[dict[str, Any]] = default.get_json("/observations?robot=old-w&limit=100")["observations"]
            return rows if len(rows) == 20 else None

        rows = wait_for(all_twenty, "the 20 observations stored in the default site")
    assert all(len(r["bearings"]) == 4 for r in rows)
