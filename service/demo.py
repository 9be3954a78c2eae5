"""``make demo`` / ``python -m service.demo``: the whole system on one machine, in one command.

What it does, as subprocesses it owns (each in its own session, so a Ctrl-C
reaches only this orchestrator, which then stops them in order):

1. starts the service (``python -m service``: REST on 127.0.0.1, embedded
   SQLite in a fresh demo database, a zenoh peer listening on tcp/127.0.0.1);
2. starts two *survey* robots (they send their true position: online training data);
3. once enough labelled observations are stored, trains the first model
   (``POST /models/train``), then starts two *localizing* robots (bearings only);
4. retrains every ``--retrain-every`` seconds while survey data keeps coming,
   and prints a status line every ``--every`` seconds: observations ingested,
   model version, each robot's recent accuracy (share of its newest 100
   estimates in its true cell, judged by the robot itself, which knows where it is),
   and a warning while the active model leaves cells uncovered (too few labelled
   observations there to predict them);
5. on Ctrl-C, SIGTERM, or after ``--seconds`` (env ``DEMO_SECONDS``) stops the
   robots (SIGTERM: each prints its final score), then the service, and prints
   a summary table.

``--attach URL`` runs only the training / status loop against a service that
is already running (the compose deployment's ``trainer`` uses it).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import IO, Any

from client.errors import BearlocClientError
from client.http import HttpClient
from client.local import free_port
from service import wire

SURVEY_IDS = ("s1", "s2")
LOCALIZE_IDS = ("l1", "l2")
#: how long each child gets to stop after SIGINT/SIGTERM before it is killed, seconds
STOP_TIMEOUT_S = 15.0


def coverage_warning(model: wire.ModelInfo) -> str | None:
    """``WARNING model vN leaves K of its cells uncovered ...`` when ``model`` cannot predict some cells, else
    ``None``: a robot in such a cell is always localized somewhere else, whatever the held-out accuracy says."""
    if not model.uncovered:
        return None
    cells = ", ".join(map(str, model.uncovered[:10])) + (", ..." if len(model.uncovered) > 10 else "")
    share = "" if model.coverage is None else f", coverage {100 * model.coverage:.1f}%"
    return (
        f"WARNING model v{model.version} leaves {len(model.uncovered)} cells uncovered ({cells}{share}): "
        "estimates never land there"
    )


def _log(started: float, message: str) -> None:
    print(f"[{time.monotonic() - started:5.0f}s] {message}", flush=True)


def _port_is_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def pick_port(wanted: int) -> int:
    """``wanted`` when it is free on 127.0.0.1, otherwise any free port (``0`` also means any)."""
    return wanted if wanted and _port_is_free(wanted) else free_port()


@dataclass
class Child:
    """A subprocess the demo started, with the newest JSON status line it printed (robots)."""

    name: str
    role: str
    proc: subprocess.Popen[str]
    report: dict[str, Any] = field(default_factory=dict)
    reader: threading.Thread | None = None

    def follow(self, passthrough: IO[str] | None) -> None:
        """Read the child's stdout in a thread: JSON lines become ``report``, anything else is passed through."""

        def read() -> None:
            assert self.proc.stdout is not None
            for line in self.proc.stdout:
                try:
                    doc = json.loads(line)
                except ValueError:
                    doc = None
                if isinstance(doc, dict):
                    self.report = doc
                elif passthrough is not None and line.strip():
                    print(f"  {self.name}: {line.rstrip()}", file=passthrough, flush=True)

        self.reader = threading.Thread(target=read, name=f"demo-read-{self.name}", daemon=True)
        self.reader.start()

    def stop(self, sig: int | None = signal.SIGINT, timeout: float = STOP_TIMEOUT_S) -> int:
        """Signal the child (once: ``sig=None`` when it was already signalled), wait, kill it after ``timeout``.

        A second signal must not follow the first: Python restores the default
        handlers while it finalises, so a late second SIGINT would kill a child
        that is already exiting cleanly.  Returns the exit status.
        """
        if self.proc.poll() is None:
            if sig is not None:
                self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.reader is not None:
            self.reader.join(timeout=5)
        return int(self.proc.returncode)


class Demo:
    """Owns the children and the status loop; see the module docstring."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.started = time.monotonic()
        self.stop = threading.Event()
        self.children: list[Child] = []
        self.service: Child | None = None
        self.url = args.attach or ""
        self.zenoh_endpoint = ""
        self.last_train = 0.0
        self.last_model: wire.ModelInfo | None = None
        self.n_observations = 0
        self.localizers_started = False

    # -- processes ------------------------------------------------------------------------

    def _spawn(
        self, name: str, role: str, cmd: Sequence[str], stdout: IO[str] | int | None, env: dict[str, str]
    ) -> Child:
        proc = subprocess.Popen(
            list(cmd),
            stdout=subprocess.PIPE if stdout is None else stdout,
            stderr=None,
            text=True,
            env=env,
            start_new_session=True,  # Ctrl-C goes to the demo only; it stops the children in order
        )
        child = Child(name, role, proc)
        self.children.append(child)
        return child

    def start_service(self) -> None:
        """Start ``python -m service`` on free loopback ports and wait until ``GET /healthz`` answers."""
        a = self.args
        port, zport = pick_port(a.port), pick_port(a.zenoh_port)
        self.url = f"http://127.0.0.1:{port}"
        self.zenoh_endpoint = f"tcp/127.0.0.1:{zport}"
        db = Path(a.db)
        db.parent.mkdir(parents=True, exist_ok=True)
        for suffix in ("", "-wal", "-shm"):  # the demo always starts from an empty database of its own
            Path(str(db) + suffix).unlink(missing_ok=True)
        log_path = db.with_suffix(".service.log")
        env = {
            **os.environ,
            "BEARLOC_LOG_LEVEL": os.environ.get("BEARLOC_LOG_LEVEL", "warning"),
            "BEARLOC_MODEL__SNAPSHOT_EVERY_S": os.environ.get("BEARLOC_MODEL__SNAPSHOT_EVERY_S", "1.0"),
        }
        cmd = [sys.executable, "-m", "service", "--host", "127.0.0.1", "--port", str(port), "--db", str(db)]
        cmd += ["--zenoh-listen", self.zenoh_endpoint]
        with open(log_path, "w") as service_log:
            self.service = self._spawn("service", "service", cmd, service_log, env)
        deadline = time.monotonic() + 60
        with HttpClient(self.url, timeout=2) as http:
            while not self.stop.is_set():
                if self.service.proc.poll() is not None:
                    raise RuntimeError(f"the service exited with {self.service.proc.returncode}; see {log_path}")
                try:
                    http.get_json("/healthz")
                    break
                except BearlocClientError:
                    if time.monotonic() > deadline:
                        raise RuntimeError(f"the service did not answer within 60 s; see {log_path}") from None
                    time.sleep(0.2)
        _log(self.started, f"service up (pid {self.service.proc.pid}): REST {self.url}, zenoh {self.zenoh_endpoint}")
        _log(self.started, f"database {db} (fresh), service log {log_path}")
        print(f"\n    dashboard:  {self.url}/\n    API docs:   {self.url}/docs\n", flush=True)

    def start_robot(self, robot_id: str, survey: bool, seed: int) -> Child:
        """Start one ``python -m sim_robot`` printing JSON status lines."""
        a = self.args
        cmd = [sys.executable, "-m", "sim_robot", "--id", robot_id, "--seed", str(seed), "--json"]
        cmd += ["--connect", self.zenoh_endpoint, "--rate", str(a.rate), "--speed", str(a.speed)]
        cmd += ["--noise-deg", str(a.noise_deg), "--p-unseen", str(a.p_unseen), "--report-every", "1"]
        if survey:
            cmd.append("--survey")
        child = self._spawn(robot_id, "survey" if survey else "localize", cmd, None, dict(os.environ))
        child.follow(sys.stderr)
        return child

    def stop_all(self) -> list[tuple[str, int]]:
        """Robots first, then the service, all with SIGTERM; returns exit statuses.

        A robot that is running handles SIGTERM and prints its final score; one
        still starting up (no handler yet) just ends, quietly (a SIGINT there
        would raise KeyboardInterrupt in the middle of an import).
        """
        codes = []
        robots = [c for c in self.children if c.role != "service"]
        for child in robots:
            if child.proc.poll() is None:
                child.proc.send_signal(signal.SIGTERM)
        for child in robots:
            codes.append((child.name, child.stop(sig=None)))
        if self.service is not None:
            codes.append(("service", self.service.stop(signal.SIGTERM)))
        return codes

    # -- training and status --------------------------------------------------------------

    def _labelled_observations(self, robots: wire.RobotList) -> int:
        survey = {c.name for c in self.children if c.role == "survey"}
        return sum(r.n_observations for r in robots.robots if not survey or r.robot_id in survey)

    def maybe_train(self, http: HttpClient, robots: wire.RobotList) -> None:
        """Train the first model once ``--train-at`` labelled observations exist, then every ``--retrain-every`` s."""
        now = time.monotonic()
        first = self.last_model is None
        if first and (self._labelled_observations(robots) < self.args.train_at or now - self.last_train < 2.0):
            return
        if not first and (self.args.retrain_every <= 0 or now - self.last_train < self.args.retrain_every):
            return
        self.last_train = now
        try:
            answer = http.train()
        except BearlocClientError as e:  # e.g. not enough labelled data yet: try again next time
            _log(self.started, f"training not possible yet: {e}")
            return
        acc = ", ".join(f"{k} {100 * v:.1f}%" for k, v in sorted(answer.accuracy.items())) or "no held-out report"
        _log(self.started, f"trained model v{answer.version} on {answer.n_observations} observations (held-out: {acc})")
        self.last_model = next((m for m in http.models().models if m.version == answer.version), None)
        warning = None if self.last_model is None else coverage_warning(self.last_model)
        if warning:
            _log(self.started, warning)

    def status_line(self, robots: wire.RobotList, models: wire.ModelList) -> str:
        """Observations ingested, model version, each robot's running accuracy; a warning at the end while the
        active model leaves cells uncovered."""
        self.n_observations = sum(r.n_observations for r in robots.robots)
        active = next((m for m in models.models if m.active), None)
        parts = [f"observations {self.n_observations:6d}", f"model {'v' + str(active.version) if active else '-':>4}"]
        reports = {c.name: c.report for c in self.children if c.role != "service"}
        names = list(reports) if reports else [r.robot_id for r in robots.robots]
        for name in names:
            acc = reports.get(name, {}).get("recent_accuracy")
            parts.append(f"{name} {'  -   ' if acc is None else f'{100 * acc:5.1f}%'}")
        if active is not None and active.uncovered:
            parts.append(f"WARNING {len(active.uncovered)} cells uncovered")
        return "  ".join(parts)

    def loop(self) -> None:
        """Status lines and training until the time is up or a signal arrives."""
        ends = self.started + self.args.seconds if self.args.seconds else math.inf
        next_status = time.monotonic() + self.args.every
        with HttpClient(self.url, api_key=os.environ.get("BEARLOC_API_KEY"), timeout=30) as http:
            while not self.stop.is_set() and time.monotonic() < ends:
                try:
                    robots = http.robots()
                    self.maybe_train(http, robots)
                    if self.last_model is not None and not self.localizers_started and not self.args.attach:
                        self.localizers_started = True
                        started = [
                            self.start_robot(rid, survey=False, seed=100 + i) for i, rid in enumerate(LOCALIZE_IDS)
                        ]
                        pids = " ".join(f"{c.name}={c.proc.pid}" for c in started)
                        _log(
                            self.started,
                            f"started localizing robots {', '.join(LOCALIZE_IDS)} (bearings only); pids: {pids}",
                        )
                    if time.monotonic() >= next_status:
                        next_status += self.args.every
                        _log(self.started, self.status_line(robots, http.models()))
                except BearlocClientError as e:
                    _log(self.started, f"service not answering: {e}")
                for child in self.children:
                    if child.proc.poll() is not None and child.role == "service":
                        _log(self.started, f"the service exited with {child.proc.returncode}; stopping")
                        return
                self.stop.wait(0.25)

    def summary(self, codes: Sequence[tuple[str, int]]) -> str:
        """The closing table: per robot role, sent, estimates, accuracy, mean error; the model; exit statuses."""
        rows = [("robot", "role", "sent", "estimates", "accuracy", "last 100", "mean error", "model")]
        for c in self.children:
            if c.role == "service":
                continue
            r = c.report
            acc, recent, err = r.get("accuracy"), r.get("recent_accuracy"), r.get("mean_error_m")
            rows.append(
                (
                    c.name,
                    c.role,
                    str(r.get("sent", 0)),
                    str(r.get("estimates", 0)),
                    "-" if acc is None else f"{100 * acc:.1f}%",
                    "-" if recent is None else f"{100 * recent:.1f}%",
                    "-" if err is None else f"{err:.2f} m",
                    "-" if r.get("model_version") is None else f"v{r['model_version']}",
                )
            )
        widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
        lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)) for row in rows]
        lines.insert(1, "  ".join("-" * w for w in widths))
        m = self.last_model
        if m is not None:
            acc = ", ".join(f"{k} {100 * v:.1f}%" for k, v in sorted(m.accuracy.items()))
            lines.append(
                f"last trained model v{m.version} on {m.n_observations} observations; held-out accuracy: {acc}"
            )
            warning = coverage_warning(m)
            if warning:
                lines.append(warning)
        lines.append(f"observations ingested: {self.n_observations}")
        lines.append(_stop_line(codes))
        return "\n".join(lines)


def _stopped_cleanly(code: int) -> bool:
    """Whether a child's exit status is a clean stop: 0, or ended by the demo's own SIGTERM / SIGINT."""
    return code in (0, -signal.SIGTERM, -signal.SIGINT)


def _stop_line(codes: Sequence[tuple[str, int]]) -> str:
    """The summary's last line: ``stopped cleanly: ...`` naming every process, or which ones failed and how."""
    names = ", ".join(name for name, _ in codes)
    failed = [f"{name} (exit status {code})" for name, code in codes if not _stopped_cleanly(code)]
    return f"failed to stop cleanly: {', '.join(failed)}" if failed else f"stopped cleanly: {names}"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The demo's options (defaults suit a laptop)."""
    env_seconds = os.environ.get("DEMO_SECONDS", "")
    parser.add_argument(
        "--seconds",
        type=float,
        default=float(env_seconds) if env_seconds else 0.0,
        help="stop by itself after this many seconds (default $DEMO_SECONDS, or run until Ctrl-C)",
    )
    parser.add_argument("--port", type=int, default=8000, help="REST port (default 8000; a free one if taken)")
    parser.add_argument("--zenoh-port", type=int, default=7447, help="zenoh port (default 7447; a free one if taken)")
    parser.add_argument(
        "--db", default="data/demo.db", help="the demo's SQLite file, emptied at start (default data/demo.db)"
    )
    parser.add_argument("--rate", type=float, default=10.0, help="observations per second per robot (default 10)")
    parser.add_argument("--speed", type=float, default=1.0, help="robot speed, m/s (default 1.0)")
    parser.add_argument("--noise-deg", type=float, default=2.0, help="bearing noise std, degrees (default 2)")
    parser.add_argument("--p-unseen", type=float, default=0.05, help="probability a landmark is unseen (default 0.05)")
    parser.add_argument("--train-at", type=int, default=150, help="labelled observations before the first training")
    parser.add_argument("--retrain-every", type=float, default=10.0, help="seconds between retrainings (0: never)")
    parser.add_argument("--every", type=float, default=3.0, help="seconds between status lines (default 3)")
    parser.add_argument("--attach", metavar="URL", default=None, help="no processes: train/report against this service")


def run(args: argparse.Namespace) -> int:
    """Run the demo; 0 when everything started and stopped cleanly."""
    demo = Demo(args)

    def _stop(signum: int, frame: FrameType | None) -> None:
        demo.stop.set()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    codes: list[tuple[str, int]] = []
    try:
        if args.attach:
            _log(demo.started, f"attached to {args.attach}; dashboard {args.attach.rstrip('/')}/")
        else:
            demo.start_service()
            if demo.stop.is_set():
                return 130
            for i, rid in enumerate(SURVEY_IDS):
                demo.start_robot(rid, survey=True, seed=i + 1)
            _log(demo.started, f"started survey robots {', '.join(SURVEY_IDS)} (they send their true position)")
            _log(demo.started, "pids: " + " ".join(f"{c.name}={c.proc.pid}" for c in demo.children))
            _log(demo.started, "status lines: observations stored, active model, each robot's accuracy (last 100)")
        demo.loop()
    except RuntimeError as e:
        print(f"bearloc demo: {e}", file=sys.stderr)
        codes = demo.stop_all()
        return 1
    finally:
        if not codes:
            why = "signal" if demo.stop.is_set() else "time is up"
            _log(demo.started, f"stopping ({why}) ...")
            codes = demo.stop_all()
    print()
    print(demo.summary(codes), flush=True)
    return 0 if all(_stopped_cleanly(code) for _, code in codes) else 1


def main() -> int:
    """``python -m service.demo``."""
    parser = argparse.ArgumentParser(
        prog="python -m service.demo", description=__doc__.splitlines()[0] if __doc__ else ""
    )
    add_arguments(parser)
    return run(parser.parse_args())


if __name__ == "__main__":
    raise SystemExit(main())
