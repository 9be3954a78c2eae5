"""``python -m service.demo`` (what ``make demo`` runs): two sites, each with its robots and its own model; it ends by
itself with a summary, stops cleanly on Ctrl-C, and ``--attach`` trains every site of a running service."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
from functools import partial
from pathlib import Path

from client.http import HttpClient
from client.local import free_port
from service.core.site import load_site_file
from service.demo import LAB_SITE_FILE
from sim_robot.survey import survey_observations
from tests.e2e.harness import REPO, child_env, start_service_process, wait_for
from tests.e2e.harness import survey_observations as paper_survey

PIDS = re.compile(r"(\w+)=(\d+)")
#: each robot's site and role in the demo: a survey and a localizing robot per site
ROBOTS = {"s1": ("paper", "survey"), "s2": ("lab", "survey"), "l1": ("paper", "localize"), "l2": ("lab", "localize")}


def demo_command(db: Path, *extra: str) -> list[str]:
    quick = ["--port", "0", "--zenoh-port", "0", "--db", str(db), "--train-at", "60", "--every", "1"]
    return [sys.executable, "-m", "service.demo", *quick, *extra]


def started_pids(output: str) -> dict[str, int]:
    pids: dict[str, int] = {}
    for line in output.splitlines():
        if "pids:" in line:
            pids.update({name: int(pid) for name, pid in PIDS.findall(line.split("pids:", 1)[1])})
    return pids


def gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def summary_rows(output: str) -> dict[str, list[str]]:
    """Rows of the closing table (up to the blank line after it), by robot id."""
    lines = output.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("robot ") and "estimates" in line)
    assert lines[start].split()[:3] == ["robot", "site", "role"]
    rows = {}
    for line in lines[start + 2 :]:
        cells = line.split()
        if not cells:
            break
        rows[cells[0]] = cells
    return rows


def status_line(site: str, robot: str) -> re.Pattern[str]:
    """A status line of ``site`` in which ``robot`` has a score."""
    return re.compile(rf"^\[ *\d+s\] {site} +observations +\d+ +model +v\d+ .*\b{robot} +\d+\.\d%", re.MULTILINE)


def seen(pattern: re.Pattern[str], lines: list[str]) -> re.Match[str] | None:
    """Where ``pattern`` occurs in the output read so far."""
    return pattern.search("".join(lines))


def test_demo_seconds_runs_two_sites_and_ends_by_itself_with_a_summary_table(tmp_path: Path) -> None:
    out = subprocess.run(
        demo_command(tmp_path / "demo.db"),
        env=child_env(DEMO_SECONDS="25"),  # room for a slow start and a refused first try
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    text = out.stdout
    assert "dashboard:  http://127.0.0.1:" in text
    assert re.search(r"paper: +http://127\.0\.0\.1:\d+/\?site=paper", text)
    assert re.search(r"lab: +http://127\.0\.0\.1:\d+/\?site=lab", text)
    for site in ("paper", "lab"):
        assert f"{site}: trained model v1 on" in text, text
        assert re.search(rf"^\[ *\d+s\] {site} +observations +\d+ +model +v\d+", text, re.MULTILINE), text
        assert re.search(rf"^last trained model v\d+ of site {site} on \d+ observations", text, re.MULTILINE)
    assert re.search(r"^observations ingested: \d+ \(paper \d+, lab \d+\)$", text, re.MULTILINE)
    rows = summary_rows(text)
    assert set(rows) == set(ROBOTS)
    assert {robot: (rows[robot][1], rows[robot][2]) for robot in rows} == ROBOTS
    last = text.rstrip().splitlines()[-1]
    assert last.startswith("stopped cleanly: ") and last.endswith(", service"), last
    assert set(last.removeprefix("stopped cleanly: ").split(", ")) == {*ROBOTS, "service"}
    pids = started_pids(text)
    assert set(pids) == {*ROBOTS, "service"}
    assert all(gone(pid) for pid in pids.values())


def test_ctrl_c_stops_every_process_it_started_once_estimates_reached_both_sites(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        demo_command(tmp_path / "demo.db", "--retrain-every", "0"),  # one model per site: less CPU, same path
        env=child_env(),
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        for site, robot in (("paper", "l1"), ("lab", "l2")):
            wait_for(partial(seen, status_line(site, robot), lines), f"{robot} scored in {site}", 150)
        proc.send_signal(signal.SIGINT)  # what Ctrl-C sends to the demo (its children run in their own sessions)
        assert proc.wait(timeout=90) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(timeout=10)
    text = "".join(lines)
    assert "stopping (signal)" in text
    rows = summary_rows(text)
    assert set(rows) == set(ROBOTS)
    for robot in ("l1", "l2"):
        assert int(rows[robot][4]) > 0, text  # each localizing robot got estimates back through zenoh, in its site
    pids = started_pids(text)
    assert set(pids) == {*ROBOTS, "service"}
    assert all(gone(pid) for pid in pids.values())


def test_attach_trains_every_site_of_a_running_service(tmp_path: Path) -> None:
    """The compose trainer's mode: no processes of its own; each site ``GET /sites`` lists is trained once it has
    ``--train-at`` observations (labelled here over REST, no robots)."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    serve = [sys.executable, "-m", "service", "--port", str(port), "--db", str(tmp_path / "svc.db"), "--no-zenoh"]
    serve += ["--site", str(LAB_SITE_FILE)]
    env = child_env(BEARLOC_GRAPH__ENABLED="false")  # cells only: training takes a moment
    service = start_service_process(serve, url, env, tmp_path / "service.log")
    try:
        with HttpClient(url, site="paper") as paper, HttpClient(url, site="lab") as lab:
            paper.observe(paper_survey(12))
            lab_world = load_site_file(LAB_SITE_FILE).world
            lab.observe(survey_observations(lab_world, 14, noise_rad=0.02, with_cell=True))
            out = subprocess.run(
                [sys.executable, "-m", "service.demo", "--attach", url, "--train-at", "100", "--every", "1"],
                env=child_env(DEMO_SECONDS="8"),
                cwd=REPO,
                capture_output=True,
                text=True,
                timeout=120,
            )
            assert out.returncode == 0, out.stdout + out.stderr
            text = out.stdout
            for site, http in (("paper", paper), ("lab", lab)):
                assert f"site {site}: dashboard {url}/?site={site}" in text, text
                assert f"{site}: trained model v1 on" in text, text
                assert re.search(rf"^\[ *\d+s\] {site} +observations +\d+ +model +v1\b", text, re.MULTILINE), text
                models = http.models()
                assert [m.version for m in models.models if m.active] == [1]
            assert text.rstrip().splitlines()[-1] == "stopped cleanly: no processes of its own (attached)"
    finally:
        service.terminate()
        service.wait(timeout=30)
