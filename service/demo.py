"""``make demo`` / ``python -m service.demo``: the whole system on one machine, in one command.

What it does, as subprocesses it owns (each in its own session, so a Ctrl-C
reaches only this orchestrator, which then stops them in order):

1. starts the service (REST on 127.0.0.1, a fresh SQLite demo database, a zenoh peer on tcp/127.0.0.1)
   serving two *sites*: the paper's room (the default) and the shipped 6 x 4 m lab (``--site FILE``: others);
2. starts, in each site, a *survey* robot (it sends its true position: online training data);
3. once a site's survey has stored ``--train-at`` labelled observations, trains
   that site's first model (``POST /sites/{site}/models/train``), then starts a
   *localizing* robot there (bearings only);
4. retrains each site every ``--retrain-every`` seconds, and prints a status line per site every ``--every``
   seconds: observations, model version, each robot's recent accuracy (share of its newest 100 estimates in
   its true cell, judged by the robot, which knows where it is), a warning while cells are uncovered;
5. on Ctrl-C, SIGTERM, or after ``--seconds`` (env ``DEMO_SECONDS``) stops the
   robots (SIGTERM: each prints its final score), then the service, and prints
   a summary table with each robot's site and each site's model.

``--attach URL`` runs only the training / status loop against a service that
is already running (the compose deployment's ``trainer`` uses it): it trains
every site the service serves (``GET /sites``, read again every few seconds, so
a site added later is found) once that site has ``--train-at`` observations.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from types import FrameType
from typing import IO

from client.coverage import coverage_warning
from client.errors import BearlocClientError
from client.http import HttpClient
from service import wire
from service.demo_children import Child, pick_port, robot_table, stop_line, stopped_cleanly
from service.demo_options import add_arguments
from service.demo_sites import PAPER_SITE, SiteRun, demo_sites

#: the second room the demo serves unless ``--site`` names others: shipped with the package
LAB_SITE_FILE = Path(__file__).parent / "core" / "sites" / "lab.json"
#: seconds between the status loop's polls of each site's robots (training and localizers wait on them)
POLL_S = 0.5
#: how long one training may take (the graph and the SOM of a big site on a busy machine), seconds
TRAIN_TIMEOUT_S = 120.0
#: seconds between readings of ``GET /sites`` in ``--attach`` mode (sites can be added while it runs)
SITES_EVERY_S = 5.0


def _log(started: float, message: str) -> None:
    print(f"[{time.monotonic() - started:5.0f}s] {message}", flush=True)


class Demo:
    """Owns the children, the sites and the status loop; see the module docstring."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.started = time.monotonic()
        self.stop = threading.Event()
        #: set once the demo is stopping its processes (a training cut short then is not reported)
        self.closing = threading.Event()
        self.children: list[Child] = []
        self.service: Child | None = None
        self.url = args.attach or ""
        self.zenoh_endpoint = ""
        #: the sites trained and reported on, in the order they were found (the paper's room first)
        self.sites: dict[str, SiteRun] = {}
        #: the service's default site (the routes without ``/sites/{site}``), from ``GET /sites`` when attached
        self.default_site = PAPER_SITE
        self._clients: dict[str, HttpClient] = {}

    # -- sites ----------------------------------------------------------------------------

    def site(self, site_id: str) -> SiteRun:
        """The run of ``site_id``, added (numbered after the others) the first time it is asked for."""
        run = self.sites.get(site_id)
        if run is None:
            run = self.sites[site_id] = SiteRun(site_id, len(self.sites) + 1)
        return run

    @property
    def last_model(self) -> wire.ModelInfo | None:
        """The default site's newest model (what the one-site demo reported; each site's is ``site(id).last_model``)."""
        run = self.sites.get(self.default_site)
        return None if run is None else run.last_model

    @last_model.setter
    def last_model(self, model: wire.ModelInfo | None) -> None:
        self.site(self.default_site).last_model = model

    @property
    def n_observations(self) -> int:
        """Observations ingested in every site, from the last polls."""
        return sum(run.n_observations for run in self.sites.values())

    def client(self, site_id: str) -> HttpClient:
        """A REST client on the routes of ``site_id`` (one per site, closed by :meth:`close_clients`)."""
        http = self._clients.get(site_id)
        if http is None:
            api_key = os.environ.get("BEARLOC_API_KEY")
            http = self._clients[site_id] = HttpClient(self.url, api_key=api_key, timeout=30, site=site_id)
        return http

    def close_clients(self) -> None:
        """Close every site's REST client."""
        for http in self._clients.values():
            http.close()
        self._clients.clear()

    def discover_sites(self) -> None:
        """``--attach``: take up every site ``GET /sites`` lists (new ones are logged), drop those no longer served."""
        listing = self.client(PAPER_SITE).sites()  # GET /sites is no site's route: any client reaches it
        self.default_site = listing.default
        served = [s.id for s in listing.sites]
        for site_id in served:
            if site_id not in self.sites:
                self.site(site_id)
                _log(self.started, f"site {site_id}: dashboard {self.url.rstrip('/')}/?site={site_id}")
        for site_id in [s for s in self.sites if s not in served]:
            del self.sites[site_id]
            _log(self.started, f"site {site_id} is no longer served; not training it any more")

    # -- processes ------------------------------------------------------------------------

    def _spawn(
        self,
        name: str,
        role: str,
        cmd: Sequence[str],
        stdout: IO[str] | int | None,
        env: dict[str, str],
        site: str | None = None,
    ) -> Child:
        proc = subprocess.Popen(
            list(cmd),
            stdout=subprocess.PIPE if stdout is None else stdout,
            stderr=None,
            text=True,
            env=env,
            start_new_session=True,  # Ctrl-C goes to the demo only; it stops the children in order
        )
        child = Child(name, role, proc, site)
        self.children.append(child)
        return child

    def start_service(self, site_files: Sequence[Path] = ()) -> None:
        """Start ``python -m service`` on free loopback ports serving the paper's room and ``site_files``, and wait
        until ``GET /healthz`` answers."""
        a = self.args
        port, zport = pick_port(a.port), pick_port(a.zenoh_port)
        self.url = f"http://127.0.0.1:{port}"
        self.zenoh_endpoint = f"tcp/127.0.0.1:{zport}"
        db = Path(a.db)
        db.parent.mkdir(parents=True, exist_ok=True)
        # The demo always starts from empty databases of its own: the main one (the paper room's data, the
        # registry of sites) and every other site's file in <stem>.sites/ beside it (service/sites.py).
        site_dbs = db.parent / f"{db.stem}.sites"
        for file in [db, *(sorted(site_dbs.glob("*.db")) if site_dbs.is_dir() else [])]:
            for suffix in ("", "-wal", "-shm"):
                Path(str(file) + suffix).unlink(missing_ok=True)
        log_path = db.with_suffix(".service.log")
        env = {
            **os.environ,
            "BEARLOC_LOG_LEVEL": os.environ.get("BEARLOC_LOG_LEVEL", "warning"),
            "BEARLOC_MODEL__SNAPSHOT_EVERY_S": os.environ.get("BEARLOC_MODEL__SNAPSHOT_EVERY_S", "1.0"),
        }
        cmd = [sys.executable, "-m", "service", "--host", "127.0.0.1", "--port", str(port), "--db", str(db)]
        cmd += ["--zenoh-listen", self.zenoh_endpoint, "--default-site", PAPER_SITE]
        for path in site_files:
            cmd += ["--site", str(path)]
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
        _log(self.started, f"database {db} and {site_dbs}/ (fresh), service log {log_path}")
        _log(self.started, "sites: " + ", ".join(self.sites))
        width = max(len(s) for s in self.sites) + 1
        links = "".join(f"\n      {(s + ':').ljust(width)}  {self.url}/?site={s}" for s in self.sites)
        print(
            f"\n    dashboard:  {self.url}/  (pick the site in its selector, or open one directly:){links}"
            f"\n    API docs:   {self.url}/docs\n",
            flush=True,
        )

    def start_robot(self, run: SiteRun, survey: bool) -> Child:
        """Start one ``python -m sim_robot`` in ``run``'s site (its document from the service), printing JSON lines."""
        a = self.args
        robot_id, seed = (run.survey_id, run.number) if survey else (run.localize_id, 100 + run.number)
        cmd = [sys.executable, "-m", "sim_robot", "--id", robot_id, "--seed", str(seed), "--json"]
        cmd += ["--site", run.id, "--url", self.url]
        rate, speed = (a.survey_rate, a.survey_speed) if survey else (a.rate, a.speed)
        cmd += ["--connect", self.zenoh_endpoint, "--rate", str(rate), "--speed", str(speed)]
        cmd += ["--noise-deg", str(a.noise_deg), "--p-unseen", str(a.p_unseen), "--report-every", "1"]
        if survey:
            cmd.append("--survey")
        child = self._spawn(robot_id, "survey" if survey else "localize", cmd, None, dict(os.environ), run.id)
        child.follow(sys.stderr)
        return child

    def stop_all(self) -> list[tuple[str, int]]:
        """Robots first, then (once trainings in flight are done) the service, all with SIGTERM; returns exit
        statuses.

        A robot that is running handles SIGTERM and prints its final score; one
        still starting up (no handler yet) just ends, quietly (a SIGINT there
        would raise KeyboardInterrupt in the middle of an import).
        """
        self.closing.set()
        codes = []
        robots = [c for c in self.children if c.role != "service"]
        for child in robots:
            if child.proc.poll() is None:
                child.proc.send_signal(signal.SIGTERM)
        for child in robots:
            codes.append((child.name, child.stop(sig=None)))
        if self.service is not None:
            if self.service.proc.poll() is None:
                self.wait_for_training()
            codes.append(("service", self.service.stop(signal.SIGTERM)))
        return codes

    # -- training and status --------------------------------------------------------------

    def _labelled_observations(self, run: SiteRun, robots: wire.RobotList) -> int:
        """The site's survey robots' observations; attached (no robots of its own) every robot's in the site."""
        survey = {c.name for c in self.children if c.role == "survey" and c.site == run.id}
        return sum(r.n_observations for r in robots.robots if not survey or r.robot_id in survey)

    def maybe_train(self, run: SiteRun, robots: wire.RobotList) -> None:
        """Start training the site once it has ``--train-at`` labelled observations, then every ``--retrain-every``
        s after the previous training ended.

        Training runs on a thread of its own (:meth:`train`): with the graph and the SOM it takes seconds, more
        on a busy machine, and the status lines of every site, the localizers' start and the end of
        ``--seconds`` must not wait for it.  One training per site at a time.
        """
        if run.training is not None and run.training.is_alive():
            return
        since = time.monotonic() - run.last_train
        first = run.last_model is None
        if first and (self._labelled_observations(run, robots) < self.args.train_at or since < 2.0):
            return
        if not first and (self.args.retrain_every <= 0 or since < self.args.retrain_every):
            return
        run.training = threading.Thread(target=self.train, args=(run,), name=f"demo-train-{run.id}", daemon=True)
        run.training.start()

    def train(self, run: SiteRun) -> None:
        """Train and activate a model of the site (``POST /sites/{site}/models/train``), log its held-out accuracy
        and coverage, and keep it as the site's ``last_model``; a refusal (too little data yet) is logged and
        tried again later.  Its own client: the status loop's keeps polling meanwhile."""
        api_key = os.environ.get("BEARLOC_API_KEY")
        try:
            with HttpClient(self.url, api_key=api_key, timeout=TRAIN_TIMEOUT_S, site=run.id) as http:
                answer = http.train()
                acc = ", ".join(f"{k} {100 * v:.1f}%" for k, v in sorted(answer.accuracy.items()))
                _log(
                    self.started,
                    f"{run.id}: trained model v{answer.version} on {answer.n_observations} observations "
                    f"(held-out: {acc or 'no held-out report'})",
                )
                model = next((m for m in http.models().models if m.version == answer.version), None)
        except BearlocClientError as e:  # e.g. not enough labelled data yet: try again next time
            if not self.closing.is_set():  # a training cut short by the service stopping is no news
                _log(self.started, f"{run.id}: training not possible yet: {e}")
            return
        finally:
            run.last_train = time.monotonic()
        run.last_model = model
        warning = None if model is None else coverage_warning(model)
        if warning:
            _log(self.started, f"{run.id}: WARNING {warning}")

    def wait_for_training(self, timeout: float = TRAIN_TIMEOUT_S) -> None:
        """Let trainings in flight finish before the service is stopped (it finishes its requests before it exits,
        so stopping it mid-training would only look like a hang and end in a kill)."""
        busy = [run for run in self.sites.values() if run.training is not None and run.training.is_alive()]
        if busy:
            _log(self.started, "waiting for the training of " + ", ".join(run.id for run in busy) + " to finish ...")
        deadline = time.monotonic() + timeout
        for run in busy:
            assert run.training is not None
            run.training.join(max(0.0, deadline - time.monotonic()))

    def status_line(self, robots: wire.RobotList, models: wire.ModelList, site: str | None = None) -> str:
        """One site's status: observations ingested, model version, each of its robots' running accuracy; a
        warning at the end while the active model leaves cells uncovered.  ``site`` starts the line (padded to the
        longest site id) and picks the demo's robots shown; ``None``: no label, every robot the demo started."""
        n_observations = sum(r.n_observations for r in robots.robots)
        active = next((m for m in models.models if m.active), None)
        label = [] if site is None else [site.ljust(max(len(s) for s in [site, *self.sites]))]
        parts = [
            *label,
            f"observations {n_observations:6d}",
            f"model {'v' + str(active.version) if active else '-':>4}",
        ]
        reports = {c.name: c.report for c in self.children if c.role != "service" and site in (None, c.site)}
        names = list(reports) if reports else [r.robot_id for r in robots.robots]
        for name in names:
            acc = reports.get(name, {}).get("recent_accuracy")
            parts.append(f"{name} {'  -   ' if acc is None else f'{100 * acc:5.1f}%'}")
        if active is not None and active.uncovered:
            parts.append(f"WARNING {len(active.uncovered)} cells uncovered")
        return "  ".join(parts)

    def start_localizer(self, run: SiteRun) -> None:
        """Start the site's localizing robot, once (its first model is trained)."""
        run.localizers_started = True
        child = self.start_robot(run, survey=False)
        _log(
            self.started,
            f"{run.id}: started localizing robot {child.name} (bearings only); pids: {child.name}={child.proc.pid}",
        )

    def poll_site(self, run: SiteRun, status_due: bool) -> None:
        """One site's turn of the loop: its robots, training, its localizer when its first model is there, and its
        status line when one is due."""
        http = self.client(run.id)
        robots = http.robots()
        run.n_observations = sum(r.n_observations for r in robots.robots)
        self.maybe_train(run, robots)
        if run.last_model is not None and not run.localizers_started and not self.args.attach:
            self.start_localizer(run)
        if status_due:
            _log(self.started, self.status_line(robots, http.models(), run.id))

    def loop(self) -> None:
        """Status lines and training, site by site, until the time is up or a signal arrives."""
        ends = self.started + self.args.seconds if self.args.seconds else math.inf
        next_status = time.monotonic() + self.args.every
        next_sites = 0.0
        try:
            while not self.stop.is_set() and time.monotonic() < ends:
                status_due = time.monotonic() >= next_status
                if status_due:
                    next_status += self.args.every
                try:
                    if self.args.attach and time.monotonic() >= next_sites:
                        next_sites = time.monotonic() + SITES_EVERY_S
                        self.discover_sites()
                    for run in list(self.sites.values()):
                        try:
                            self.poll_site(run, status_due)
                        except BearlocClientError as e:
                            _log(self.started, f"{run.id}: service not answering: {e}")
                except BearlocClientError as e:
                    _log(self.started, f"service not answering: {e}")
                if self.service is not None and self.service.proc.poll() is not None:
                    _log(self.started, f"the service exited with {self.service.proc.returncode}; stopping")
                    return
                self.stop.wait(POLL_S)
        finally:
            self.close_clients()

    def summary(self, codes: Sequence[tuple[str, int]]) -> str:
        """The closing table: per robot its site, role, sent, estimates, accuracy, mean error; then each site's
        model and observations; the exit statuses last."""
        lines = robot_table(self.children)
        lines.append("")
        for run in self.sites.values():
            m = run.last_model
            if m is None:
                lines.append(f"no model trained for site {run.id} ({run.n_observations} observations)")
                continue
            acc = ", ".join(f"{k} {100 * v:.1f}%" for k, v in sorted(m.accuracy.items())) or "no held-out report"
            lines.append(
                f"last trained model v{m.version} of site {run.id} on {m.n_observations} observations; "
                f"held-out accuracy: {acc}"
            )
            warning = coverage_warning(m)
            if warning:
                lines.append(f"WARNING {warning}")
        per_site = ", ".join(f"{run.id} {run.n_observations}" for run in self.sites.values())
        lines.append(f"observations ingested: {self.n_observations}" + (f" ({per_site})" if per_site else ""))
        lines.append(stop_line(codes))
        return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run the demo; 0 when everything started and stopped cleanly."""
    demo = Demo(args)

    def _stop(signum: int, frame: FrameType | None) -> None:
        demo.stop.set()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    codes: list[tuple[str, int]] | None = None
    try:
        if args.attach:
            _log(demo.started, f"attached to {args.attach}; dashboard {args.attach.rstrip('/')}/")
        else:
            files = [LAB_SITE_FILE] if args.site_files is None else list(args.site_files)
            for site_id in [PAPER_SITE, *demo_sites(files)]:
                demo.site(site_id)
            demo.start_service(files)
            if demo.stop.is_set():
                return 130
            for site_run in demo.sites.values():
                demo.start_robot(site_run, survey=True)
            surveys = ", ".join(f"{r.survey_id} in {r.id}" for r in demo.sites.values())
            _log(demo.started, f"started survey robots {surveys} (they send their true position)")
            _log(demo.started, "pids: " + " ".join(f"{c.name}={c.proc.pid}" for c in demo.children))
            _log(demo.started, "status lines per site: observations stored, active model, its robots' accuracy")
        demo.loop()
    except RuntimeError as e:
        print(f"bearloc demo: {e}", file=sys.stderr)
        codes = demo.stop_all()
        return 1
    finally:
        if codes is None:
            why = "signal" if demo.stop.is_set() else "time is up"
            _log(demo.started, f"stopping ({why}) ...")
            codes = demo.stop_all()
    print()
    print(demo.summary(codes), flush=True)
    return 0 if all(stopped_cleanly(code) for _, code in codes) else 1


def main() -> int:
    """``python -m service.demo``."""
    parser = argparse.ArgumentParser(
        prog="python -m service.demo", description=__doc__.splitlines()[0] if __doc__ else ""
    )
    add_arguments(parser)
    return run(parser.parse_args())


if __name__ == "__main__":
    raise SystemExit(main())
