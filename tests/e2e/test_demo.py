"""``python -m service.demo`` (what ``make demo`` runs): ends by itself with a summary, and stops cleanly on Ctrl-C."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path

from tests.e2e.harness import REPO, child_env, wait_for

PIDS = re.compile(r"(\w+)=(\d+)")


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
    """Rows of the closing table, by robot id."""
    lines = output.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("robot ") and "estimates" in line)
    rows = {}
    for line in lines[start + 2 :]:
        cells = line.split()
        if not cells or cells[0] in ("last", "observations", "exit"):
            break
        rows[cells[0]] = cells
    return rows


def test_demo_seconds_ends_by_itself_with_a_summary_table(tmp_path: Path) -> None:
    env = child_env(DEMO_SECONDS="14")
    out = subprocess.run(
        demo_command(tmp_path / "demo.db"), env=env, cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stdout + out.stderr
    text = out.stdout
    assert "dashboard:  http://127.0.0.1:" in text
    assert "trained model v1 on" in text
    assert re.search(r"observations +\d+ +model +v1", text)  # status lines while it runs
    rows = summary_rows(text)
    assert set(rows) == {"s1", "s2", "l1", "l2"}
    assert [rows[r][1] for r in ("s1", "s2", "l1", "l2")] == ["survey", "survey", "localize", "localize"]
    assert text.rstrip().splitlines()[-1] == "stopped cleanly: s1, s2, l1, l2, service"
    pids = started_pids(text)
    assert set(pids) == {"service", "s1", "s2", "l1", "l2"}
    assert all(gone(pid) for pid in pids.values())


def test_ctrl_c_stops_every_process_it_started(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        demo_command(tmp_path / "demo.db"),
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
        wait_for(lambda: re.search(r"  l1 +\d+\.\d%  l2 +\d+\.\d%", "".join(lines)), "both localizers scored", 120)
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
    assert set(rows) == {"s1", "s2", "l1", "l2"}
    for robot in ("l1", "l2"):
        assert int(rows[robot][3]) > 0  # the localizing robots got estimates back through zenoh
    pids = started_pids(text)
    assert set(pids) == {"service", "s1", "s2", "l1", "l2"}
    assert all(gone(pid) for pid in pids.values())
