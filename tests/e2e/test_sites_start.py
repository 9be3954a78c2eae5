"""Sites across restarts and at start-up: what the registry keeps, and where sites come from.

A site added over REST, its models and its data survive a restart of the
service on the same store; ``default_site`` picks the site of the routes
without a prefix; ``bearloc serve --site FILE`` (repeatable) and the ``sites``
setting (files or documents) add sites on start; a different document under
an id already registered stops the service with one line naming what differs
(exit status 2, as in ``test_serve_start.py``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import httpx
import pytest

from client.local import stop_process
from service.cli import main
from service.commands import serve
from service.core.site import Site
from service.sites import Sites
from service.telemetry import Telemetry
from tests.api.servers import ThreadServer, settings_for
from tests.e2e.harness import REPO, child_env, free_port, start_service_process
from tests.site_data import LAB_DOC, LAB_MODEL, lab_bearings, lab_survey, site_doc


def _settings(db: Path, **overrides: Any) -> Any:
    return settings_for(db, model=LAB_MODEL, **overrides)


def _queries() -> dict[str, Any]:
    return {"queries": [{"bearings": b} for b in lab_bearings(20, seed=2)]}


def test_a_restart_keeps_the_sites_added_over_rest_their_models_and_data(tmp_path: Path) -> None:
    db = tmp_path / "bearloc.db"
    with ThreadServer(_settings(db)) as srv, httpx.Client(base_url=srv.base_url, timeout=60) as c:
        assert c.post("/sites", json=LAB_DOC).status_code == 201
        assert c.post("/sites", json=site_doc("empty", rows=2, cols=2)).status_code == 201
        assert c.post("/sites/lab/observations", json={"observations": lab_survey(6)}).status_code == 202
        assert c.post("/sites/lab/models/train", json={}).status_code == 200
        assert c.post("/sites/lab/models/train", json={"activate": False}).status_code == 200
        before = {p: c.get(p).content for p in ("/sites", "/sites/lab/models", "/sites/lab/models/1/report")}
        answers = c.post("/sites/lab/localize", json=_queries()).content
        stored = c.get("/sites/lab/observations", params={"limit": 1000}).json()
    with ThreadServer(_settings(db)) as srv, httpx.Client(base_url=srv.base_url, timeout=60) as c:
        assert {p: c.get(p).content for p in before} == before
        assert c.post("/sites/lab/localize", json=_queries()).content == answers
        assert c.get("/sites/lab/observations", params={"limit": 1000}).json() == stored
        assert c.get("/models").json() == {"models": [], "active": None}  # paper's data is paper's own
    # default_site: the routes without a prefix now act on the lab
    with ThreadServer(_settings(db, default_site="lab")) as srv, httpx.Client(base_url=srv.base_url, timeout=60) as c:
        assert c.get("/sites").json()["default"] == "lab"
        assert c.post("/localize", json=_queries()).content == answers
        assert c.get("/world").json()["name"] == "lab"
        assert c.get("/models").content == before["/sites/lab/models"]
        assert c.delete("/sites/lab", params={"purge": "true"}).status_code == 409  # the default site stays
        assert c.delete("/sites/empty").status_code == 204
    with ThreadServer(_settings(db)) as srv, httpx.Client(base_url=srv.base_url, timeout=60) as c:
        assert [s["id"] for s in c.get("/sites").json()["sites"]] == ["paper", "lab"]  # the deletion persisted


def _serve(*args: str, port: int | None = None, **env: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "service", "--port", str(port or free_port()), "--no-zenoh", *args],
        env=child_env(**env), cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def _refused(done: subprocess.CompletedProcess[str], *says: str) -> None:
    """Exit status 2, every one of ``says`` on one line of stderr, and no traceback."""
    assert done.returncode == 2, done.stderr
    lines = [line for line in done.stderr.splitlines() if all(s in line for s in says)]
    assert len(lines) == 1, done.stderr
    assert "Traceback" not in done.stderr


def _sites_of(cmd: list[str], tmp_path: Path, **env: str) -> dict[str, Any]:
    """Start the service process ``cmd``, read GET /sites, stop it cleanly."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    full = [sys.executable, "-m", "service", "--port", str(port), "--no-zenoh", *cmd]
    proc = start_service_process(full, url, child_env(**env), tmp_path / f"serve-{port}.log")
    try:
        body: dict[str, Any] = httpx.get(url + "/sites", timeout=10).json()
    finally:
        assert stop_process(proc, 30) in (0, -15)  # uvicorn re-raises the SIGTERM that stopped it cleanly
    return body


def test_serve_site_files_and_the_sites_setting_add_sites(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "lab.json").write_text(json.dumps(LAB_DOC))
    (tmp_path / "hall.toml").write_text(
        'id = "hall"\nwidth = 10.0\nheight = 3.0\nrows = 3\ncols = 10\n[[landmarks]]\nid = "door"\nx = 0.0\ny = -1.0\n'
    )
    db = str(tmp_path / "b.db")
    body = _sites_of(
        ["--db", db, "--site", str(tmp_path / "lab.json"), "--site", str(tmp_path / "hall.toml")], tmp_path
    )
    assert [s["id"] for s in body["sites"]] == ["paper", "lab", "hall"] and body["default"] == "paper"
    assert body["sites"][1] == LAB_DOC
    # registered: served on the next start without the flags (in this process, through the same flag parsing);
    # the setting adds a file and a document
    monkeypatch.setenv("BEARLOC_SITES", json.dumps([str(tmp_path / "lab.json"), site_doc("store", rows=2, cols=2)]))
    parser = argparse.ArgumentParser()
    serve.add_arguments(parser)
    settings = serve.settings_from_args(parser.parse_args(["--db", db, "--default-site", "hall", "--no-zenoh"]))
    with ThreadServer(settings) as srv:
        body = httpx.get(srv.base_url + "/sites", timeout=10).json()
    assert [s["id"] for s in body["sites"]] == ["paper", "lab", "hall", "store"] and body["default"] == "hall"


def _refused_here(
    caplog: pytest.LogCaptureFixture, capsys: pytest.CaptureFixture[str], args: list[str], *says: str
) -> None:
    """``bearloc serve args`` run in this process (fast: no interpreter to start) returns 2, and one line it
    logged or printed says all of ``says``."""
    caplog.clear()
    assert main(["serve", "--port", str(free_port()), "--no-zenoh", *args]) == 2
    lines = [r.getMessage() for r in caplog.records] + capsys.readouterr().err.splitlines()
    assert sum(all(s in line for s in says) for line in lines) == 1, lines


def test_another_document_under_a_registered_id_stops_the_service_naming_what_differs(
    tmp_path: Path,
    caplog: pytest.LogCaptureFixture,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    db = tmp_path / "b.db"
    sites = Sites(_settings(db, sites=[LAB_DOC]), Telemetry())  # registers the lab, as a first start would
    sites.close()
    changed = tmp_path / "lab.json"
    changed.write_text(json.dumps(site_doc("lab", rows=6)))
    # the command itself, as the container runs it: exit status 2, one line, no traceback
    _refused(_serve("--db", str(db), "--site", str(changed)), "site 'lab'", "rows: 8 != 6")
    moved = {**LAB_DOC, "landmarks": [*LAB_DOC["landmarks"][:4], {"id": "tag-5", "x": 1.0, "y": 2.0}]}
    monkeypatch.setenv("BEARLOC_SITES", json.dumps([moved]))
    _refused_here(caplog, capsys, ["--db", str(db)], "site 'lab'", "landmarks:", "'x': 1.0")
    monkeypatch.setenv("BEARLOC_SITES", json.dumps([site_doc("paper")]))
    _refused_here(caplog, capsys, ["--db", str(db)], "site 'paper'", "width: 3.0 != 6.0")
    monkeypatch.delenv("BEARLOC_SITES")
    # the registry is untouched: the lab is served as it was
    again = Sites(_settings(db), Telemetry())
    try:
        assert again.get("lab").site == Site.from_document(LAB_DOC)
    finally:
        again.close()


def test_a_bad_site_file_or_an_unknown_default_site_stops_the_service(
    tmp_path: Path,
    caplog: pytest.LogCaptureFixture,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    db = str(tmp_path / "b.db")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(site_doc("bad", rows=0)))
    _refused_here(caplog, capsys, ["--db", db, "--site", str(bad)], str(bad), "at rows")
    _refused_here(caplog, capsys, ["--db", db, "--site", str(tmp_path / "no.toml")], "cannot read site file")
    (tmp_path / "broken.toml").write_text("id = ")
    _refused_here(caplog, capsys, ["--db", db, "--site", str(tmp_path / "broken.toml")], "not valid TOML")
    _refused_here(caplog, capsys, ["--db", db, "--default-site", "lab"], "default_site 'lab' is not a site")
    _refused_here(caplog, capsys, ["--db", db, "--default-site", "a b"], "default_site")
    monkeypatch.setenv("BEARLOC_SITES", json.dumps([{"id": "x"}]))
    _refused_here(caplog, capsys, ["--db", db], "width must be a finite number")
