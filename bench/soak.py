"""Bounded soak: several simulated robots publish at a high rate while HTTP clients localize, on loopback only.

The service runs as its own process (``python -m service``: uvicorn + the zenoh
node, one SQLite file in a temporary folder), seeded with a labelled survey and
a trained model.  Then, for ``--seconds`` (default 300):

* ``--robots`` robot sessions (zenoh clients of the service's listen endpoint,
  ``tcp/127.0.0.1:PORT``, multicast scouting off) each put labelled
  observations on ``bearloc/robot/{id}/observation`` at ``--rate`` per second
  through a reliable, blocking publisher, and count the estimates that come
  back on ``bearloc/robot/{id}/estimate``;
* ``--http-clients`` threads each send ``POST /localize`` one after the other
  (every loop is bounded by the deadline *and* by ``--max-requests``) and time
  every answer;
* the service's resident memory (``/proc/PID/status`` VmRSS) is sampled every
  few seconds.

At the end the robots stop, the service is given time to drain and is stopped
with SIGTERM; the SQLite file is then opened directly to count what was stored
per robot and to run ``PRAGMA integrity_check``.  The table printed at the end
reports throughput, localize latency (p50/p99), errors (target 0),
observations lost = published - stored (target 0) and memory growth between
the first sample after warm-up and the last one (target: flat).

Run: ``python bench/soak.py`` (300 s) or ``python bench/soak.py --seconds 20``.
Nothing leaves 127.0.0.1; every loop stops by itself.
"""

from __future__ import annotations

import argparse
import json
import os
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if __package__ in (None, ""):  # run as a script: bench/service.py must not shadow the `service` package
    sys.path.insert(0, str(REPO))

import httpx  # noqa: E402
import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from client.local import free_port, stop_process  # noqa: E402
from service import wire  # noqa: E402
from service.core.world import noisy_bearings, paper_world  # noqa: E402

WORLD = paper_world()
NOISE_RAD = 0.02
RSS_EVERY_S = 5.0
WARMUP_S = 10.0
DRAIN_S = 30.0


def rss_kib(pid: int) -> int:
    """Resident set size of process ``pid``, KiB (0 when it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def labelled(robot_id: str, n: int, seed: int, t0: float = 0.0) -> list[wire.Observation]:
    """``n`` noisy labelled observations at random spots of the paper world; ``t`` numbers them."""
    rng = np.random.default_rng(seed)
    pos, _ = WORLD.random_positions(max(1, n // WORLD.n_cells + 1), rng)
    pos = pos[rng.permutation(len(pos))[:n]] if len(pos) >= n else pos
    X = noisy_bearings(WORLD, pos, NOISE_RAD, rng)
    return [
        wire.Observation(
            robot_id=robot_id,
            t=t0 + i,
            bearings=X[i].tolist(),
            position=wire.Position(x=float(pos[i, 0]), y=float(pos[i, 1])),
        )
        for i in range(len(X))
    ]


class ServiceProcess:
    """``python -m service`` on free loopback ports, with its own SQLite file."""

    def __init__(self, folder: Path) -> None:
        self.db = folder / "soak.db"
        self.http_port = free_port()
        self.zenoh_port = free_port()
        self.base_url = f"http://127.0.0.1:{self.http_port}"
        env = {
            **os.environ,
            "PYTHONPATH": str(REPO),
            "BEARLOC_LOG_LEVEL": "warning",
            "BEARLOC_ZENOH__LISTEN": json.dumps([f"tcp/127.0.0.1:{self.zenoh_port}"]),
            "BEARLOC_GRAPH__ENABLED": "false",
        }
        cmd = [sys.executable, "-m", "service", "--port", str(self.http_port), "--db", str(self.db)]
        self.proc = subprocess.Popen(cmd, env=env, cwd=REPO)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"service exited with {self.proc.returncode}")
            try:
                if httpx.get(self.base_url + "/healthz", timeout=1).status_code == 200:
                    return
            except httpx.TransportError:
                time.sleep(0.1)
        raise TimeoutError("service never became healthy")

    def stop(self) -> int:
        """SIGTERM, wait for the clean shutdown (kill after 30 s); the exit status."""
        return stop_process(self.proc)


def zenoh_client(port: int) -> zenoh.Session:
    """A zenoh client session of the service's listen endpoint; multicast scouting off."""
    cfg = {
        "mode": "client",
        "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}},
    }
    return zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))


@dataclass
class RobotStats:
    """What one simulated robot did."""

    robot_id: str
    published: int = 0
    estimates: int = 0
    errors: int = 0


def run_robot(port: int, stats: RobotStats, rate: float, until: float, seed: int, survey: bool) -> None:
    """Publish observations at ``rate``/s until ``until`` (monotonic); count estimates back.

    A ``survey`` robot sends its true position too (labelled: online training data),
    the others only bearings (they want to be localized).
    """
    exclude = None if survey else {"position"}
    pool = [o.model_dump_json(exclude_none=True, exclude=exclude) for o in labelled(stats.robot_id, 500, seed)]
    with zenoh_client(port) as session:

        def on_estimate(_sample: zenoh.Sample) -> None:
            stats.estimates += 1  # one robot, one callback thread: a plain counter is enough

        sub = session.declare_subscriber(wire.estimate_key(stats.robot_id), on_estimate)
        pub = session.declare_publisher(
            wire.observation_key(stats.robot_id),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        period = 1.0 / rate
        next_at = time.monotonic()
        k = 0
        while time.monotonic() < until:
            body = pool[k % len(pool)]
            # a unique t per put, so "stored" can be matched to "published"
            doc = json.loads(body)
            doc["t"] = float(k)
            try:
                pub.put(json.dumps(doc))
                stats.published += 1
            except zenoh.ZError:
                stats.errors += 1
            k += 1
            next_at += period
            pause = next_at - time.monotonic()
            if pause > 0:
                time.sleep(pause)
        time.sleep(2.0)  # let the last estimates come back before undeclaring
        sub.undeclare()
        pub.undeclare()


@dataclass
class HttpStats:
    """What one HTTP localize client did."""

    latencies_s: list[float] = field(default_factory=list)
    errors: int = 0


def run_http(base_url: str, stats: HttpStats, until: float, max_requests: int, seed: int) -> None:
    """``POST /localize`` back to back until ``until`` or ``max_requests``; time each answer."""
    rng = np.random.default_rng(seed)
    pos, _ = WORLD.random_positions(4, rng)
    bodies = [json.dumps({"bearings": b.tolist()}) for b in noisy_bearings(WORLD, pos, NOISE_RAD, rng)]
    headers = {"content-type": "application/json"}
    with httpx.Client(base_url=base_url, timeout=10) as c:
        for k in range(max_requests):
            if time.monotonic() >= until:
                break
            started = time.perf_counter()
            try:
                r = c.post("/localize", content=bodies[k % len(bodies)], headers=headers)
                ok = r.status_code == 200
            except httpx.HTTPError:
                ok = False
            stats.latencies_s.append(time.perf_counter() - started)
            if not ok:
                stats.errors += 1


def stored_per_robot(db: Path) -> tuple[dict[str, int], str]:
    """Rows per robot in the service's SQLite file, and ``PRAGMA integrity_check``."""
    with sqlite3.connect(db) as conn:
        rows = dict(conn.execute("SELECT robot_id, COUNT(DISTINCT t) FROM observations GROUP BY robot_id").fetchall())
        check = str(conn.execute("PRAGMA integrity_check").fetchone()[0])
    return {str(k): int(v) for k, v in rows.items()}, check


def _rss_at(samples: list[tuple[float, int]], fraction: float) -> int:
    """The RSS sample (KiB) at ``fraction`` of the run (0 when there is none)."""
    if not samples:
        return 0
    return samples[min(len(samples) - 1, max(0, round(fraction * len(samples)) - 1))][1]


def main(argv: list[str] | None = None) -> int:
    """Run the soak and print its table; exit 1 when an error or a lost observation was seen."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=300.0, help="how long robots and clients run (default 300)")
    p.add_argument("--robots", type=int, default=4, help="simulated robots publishing (default 4)")
    p.add_argument("--rate", type=float, default=250.0, help="observations per second per robot (default 250)")
    p.add_argument("--http-clients", type=int, default=2, help="threads sending POST /localize (default 2)")
    p.add_argument("--max-requests", type=int, default=2_000_000, help="bound on requests per HTTP client")
    p.add_argument(
        "--surveyors",
        type=int,
        default=1,
        help="how many of the robots send labelled (survey) observations; the rest send bearings only (default 1)",
    )
    args = p.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="bearloc-soak-") as tmp:
        svc = ServiceProcess(Path(tmp))
        try:
            with httpx.Client(base_url=svc.base_url, timeout=60) as c:
                seed = [o.model_dump(mode="json", exclude_none=True) for o in labelled("surveyor", 600, 99)]
                assert c.post("/observations", json={"observations": seed}).status_code == 202
                trained = c.post("/models/train", json={})
                assert trained.status_code == 200, trained.text
            started = time.monotonic()
            until = started + args.seconds
            robots = [RobotStats(f"soak-{i}") for i in range(args.robots)]
            clients = [HttpStats() for _ in range(args.http_clients)]
            threads = [
                threading.Thread(
                    target=run_robot, args=(svc.zenoh_port, r, args.rate, until, i, i < args.surveyors), daemon=True
                )
                for i, r in enumerate(robots)
            ] + [
                threading.Thread(
                    target=run_http, args=(svc.base_url, h, until, args.max_requests, 100 + i), daemon=True
                )
                for i, h in enumerate(clients)
            ]
            for t in threads:
                t.start()
            rss: list[tuple[float, int]] = []
            while time.monotonic() < until:
                time.sleep(min(RSS_EVERY_S, max(0.0, until - time.monotonic())))
                rss.append((time.monotonic() - started, rss_kib(svc.proc.pid)))
            for t in threads:
                t.join(timeout=60)
            published = sum(r.published for r in robots)
            drain_until = time.monotonic() + DRAIN_S
            with httpx.Client(base_url=svc.base_url, timeout=10) as c:
                while time.monotonic() < drain_until:  # wait until the node has stored every published sample
                    metrics = c.get("/metrics").text
                    done = sum(
                        float(line.rpartition(" ")[2])
                        for line in metrics.splitlines()
                        if line.startswith("bearloc_observations_ingested_total{") and 'source="zenoh"' in line
                    )
                    if done >= published:
                        break
                    time.sleep(0.5)
        finally:
            status = svc.stop()
        stored, integrity = stored_per_robot(svc.db)

    lost = sum(max(0, r.published - stored.get(r.robot_id, 0)) for r in robots)
    lat = np.array([x for h in clients for x in h.latencies_s]) * 1e3
    http_errors = sum(h.errors for h in clients)
    robot_errors = sum(r.errors for r in robots)
    after_warmup = [kib for t, kib in rss if t >= min(WARMUP_S, args.seconds / 2)] or [kib for _, kib in rss]
    growth = (after_warmup[-1] - after_warmup[0]) / 1024 if after_warmup else float("nan")
    rows = [
        ("load duration (s)", f"{args.seconds:.0f}"),
        ("robots x rate (obs/s)", f"{args.robots} x {args.rate:g} ({min(args.surveyors, args.robots)} labelled)"),
        ("observations published", f"{published}"),
        ("observations stored", f"{sum(stored.get(r.robot_id, 0) for r in robots)}"),
        ("ingest throughput (obs/s)", f"{published / args.seconds:.0f}"),
        ("estimates received", f"{sum(r.estimates for r in robots)}"),
        ("observations lost", f"{lost}"),
        ("localize requests (HTTP)", f"{lat.size}"),
        ("localize throughput (req/s)", f"{lat.size / args.seconds:.0f}"),
        ("localize p50 (ms)", f"{np.percentile(lat, 50):.2f}" if lat.size else "n/a"),
        ("localize p99 (ms)", f"{np.percentile(lat, 99):.2f}" if lat.size else "n/a"),
        ("errors (HTTP + zenoh put)", f"{http_errors + robot_errors}"),
        ("service RSS after warm-up -> end (MiB)", f"{after_warmup[0] / 1024:.1f} -> {after_warmup[-1] / 1024:.1f}"),
        (
            "service RSS at 25/50/75/100% (MiB)",
            " / ".join(f"{_rss_at(rss, f) / 1024:.0f}" for f in (0.25, 0.5, 0.75, 1)),
        ),
        ("memory growth (MiB)", f"{growth:+.1f}"),
        ("PRAGMA integrity_check", integrity),
        ("service exit status (SIGTERM)", f"{status}"),
    ]
    width = max(len(k) for k, _ in rows)
    print(f"| {'metric':<{width}} | value |")
    print(f"|{'-' * (width + 2)}|-------|")
    for k, v in rows:
        print(f"| {k:<{width}} | {v} |")
    return 0 if lost == 0 and http_errors + robot_errors == 0 and integrity == "ok" else 1


if __name__ == "__main__":
    raise SystemExit(main())
