"""Benchmark: a fleet of simulated robots on 8 sites through one zenoh router, one replica against two.

Everything runs on this machine, loopback only, multicast scouting off:

* PostgreSQL: a throwaway cluster (:class:`tests.pg_cluster.Cluster`: ``initdb``
  in a temporary folder, the server on a free port, stopped at the end);
* the router: ``python -m bench.zenoh_router``, a zenoh session in router mode
  in its own process (the stand-in for the router image);
* the replicas: ``python -m service`` processes, zenoh clients of the router,
  ``store.url`` on the cluster, ``cluster.replica_id`` set; the sites are the
  paper room under 8 ids (``BEARLOC_SITES``), each trained over REST on its own
  survey before the fleet starts;
* the fleet: this process, one zenoh client session of the router driving every
  robot.  Robot ``i`` works in site ``i mod 8`` and publishes an observation
  (noisy bearings of a random place, its own ``t``) every 100 ms on its site's key,
  reliable and ``CongestionControl.BLOCK``; the session listens to every estimate.

Configurations, in one run, in this order: ``sqlite`` (one process on a SQLite
file, no replica mode: the embedded default, for comparison), ``one`` (one
replica owning every site) and ``two`` (two replicas started together, the sites
split between them).  For each:

1. a ramp of ``--step-seconds`` steps, the fleet growing by ``--ramp-factor`` (1.5)
   from ``--start-robots`` until a step is not sustained;
2. ``--refine`` (2) steps between the last sustained fleet and the first that was
   not, each at their geometric mean (so the ratio of two configurations is not a
   power of the ramp factor);
3. a run of ``--seconds`` at the largest fleet that was sustained; a long run not
   sustained is run again with the fleet over the square root of the ramp factor,
   ``--run-tries`` (3) runs at most, and the last one is the configuration's figure.

Sustained: every published observation stored (0 lost), the p99
observation-to-estimate latency under 50 ms, and the fleet kept its schedule (at
least 95 % of 10 Hz per robot).  ``--synchronous`` (``FULL``, the store's default)
sets ``store.synchronous`` everywhere: with PostgreSQL ``FULL`` is
``synchronous_commit = on`` (each commit waits for the WAL's fsync), ``NORMAL`` is
``off`` (a replica's crash loses nothing, the database server's crash its last
commits).

Per configuration it prints the robots, observations/s stored, the latency
p50/p99 (publish to the estimate's arrival, over the estimates received:
estimates are put with ``CongestionControl.DROP``), stored against published and
each replica's CPU (per cent of one core).  ``--json`` prints
``{"one": {"robots", "obs_per_s", "p50_ms", "p99_ms", "lost"}, "two": {...}, "sqlite": {...}}``.
Targets (issue 24): ``two`` at least 1.6x the observations/s of ``one``, p99 under
50 ms at that load, 0 lost.

``python -m bench.fleet [--sites 8] [--seconds 60] [--step-seconds 10] [--start-robots 8] [--refine 2]
[--run-tries 3] [--synchronous FULL|NORMAL] [--no-retrain] [--configs sqlite,one,two] [--json]``
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import zenoh

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from bench.fleet_store import RowCounter, postgres_counter, sqlite_counter  # noqa: E402
from bench.service_rest import extra_site_documents  # noqa: E402
from bench.service_zenoh import _client_config, _cpu_seconds, _process, _train_over_rest  # noqa: E402
from client.local import free_port, wait_healthy  # noqa: E402
from service import wire  # noqa: E402
from service.core.world import noisy_bearings, preset  # noqa: E402
from tests.pg_cluster import Cluster, find_bindir  # noqa: E402

PERIOD_S = 0.1  # 10 Hz per robot
P99_TARGET_MS = 50.0
SCHEDULE_KEPT = 0.95
SPEEDUP_TARGET = 1.6
START_TIMEOUT_S = 90.0
OWNERSHIP_TIMEOUT_S = 30.0
DRAIN_S = 10.0  # how long the stored count may stay unchanged before the rest counts as lost


@dataclass
class Step:
    """One timed stretch of the fleet at one size."""

    robots: int
    seconds: float
    published: int
    stored: int
    estimates: int
    p50_ms: float
    p99_ms: float
    cpu_percent: list[float] = field(default_factory=list)  # per replica, of one core

    @property
    def lost(self) -> int:
        return self.published - self.stored

    @property
    def obs_per_s(self) -> float:
        return self.stored / self.seconds

    @property
    def sustained(self) -> bool:
        return (
            self.lost == 0
            and self.p99_ms < P99_TARGET_MS
            and self.published >= SCHEDULE_KEPT * self.robots * self.seconds / PERIOD_S
        )

    def summary(self) -> dict[str, Any]:
        """What ``--json`` prints for a configuration."""
        return {
            "robots": self.robots,
            "obs_per_s": round(self.obs_per_s, 1),
            "p50_ms": round(self.p50_ms, 2),
            "p99_ms": round(self.p99_ms, 2),
            "lost": self.lost,
        }


# -- the deployment -----------------------------------------------------------------------


@dataclass
class Deployment:
    """What one configuration runs: its replicas' HTTP URLs and processes, the fleet's session, the store's count."""

    urls: list[str]
    pids: list[int]
    session: zenoh.Session
    count: RowCounter


def _env(sites: list[dict[str, Any]], router_port: int, extra: dict[str, str]) -> dict[str, str]:
    """The replicas' environment: zenoh clients of the router, the sites, no graph (cells only, as the other
    service benchmarks), warnings only."""
    return {
        **os.environ,
        "PYTHONPATH": str(REPO),
        "BEARLOC_LOG_LEVEL": "warning",
        "BEARLOC_GRAPH__ENABLED": "false",
        "BEARLOC_SITES": json.dumps(sites),
        "BEARLOC_ZENOH__MODE": "client",
        "BEARLOC_ZENOH__LISTEN": "[]",
        "BEARLOC_ZENOH__CONNECT": json.dumps([f"tcp/127.0.0.1:{router_port}"]),
        "BEARLOC_ZENOH__MULTICAST_SCOUTING": "false",
        **extra,
    }


@contextmanager
def _deployment(
    replicas: list[dict[str, str]], sites: list[dict[str, Any]], router_port: int, workdir: Path, count: RowCounter
) -> Iterator[Deployment]:
    """Start one ``python -m service`` per entry of ``replicas`` (its extra environment), all at once; yield once
    every replica answers and, in replica mode, every site has a live owner."""
    with ExitStack() as stack:
        urls, procs = [], []
        for k, extra in enumerate(replicas):
            port = free_port()
            cmd = [sys.executable, "-m", "service", "--port", str(port), "--db", str(workdir / f"replica-{k}.db")]
            procs.append(stack.enter_context(_process(cmd, _env(sites, router_port, extra))))
            urls.append(f"http://127.0.0.1:{port}")
        for url, proc in zip(urls, procs, strict=True):
            wait_healthy(url, proc, START_TIMEOUT_S)
        if any("BEARLOC_CLUSTER__REPLICA_ID" in extra for extra in replicas):
            _wait_owned(urls[0], len(sites) + 1, len(replicas))
        session = stack.enter_context(zenoh.open(_client_config(router_port)))
        yield Deployment(urls, [p.pid for p in procs], session, count)


def _wait_owned(url: str, n_sites: int, n_replicas: int) -> None:
    """Until ``GET /sites`` shows every site with a live owner, and as many distinct owners as replicas."""
    end = time.monotonic() + OWNERSHIP_TIMEOUT_S
    owners: dict[str, Any] = {}
    while time.monotonic() < end:
        listed = httpx.get(f"{url}/sites", timeout=5.0).json()["sites"]
        owners = {s["id"]: s.get("owner") if s.get("alive") else None for s in listed}
        if len(owners) == n_sites and None not in owners.values() and len(set(owners.values())) == n_replicas:
            return
        time.sleep(0.2)
    raise TimeoutError(f"sites not owned by {n_replicas} replicas within {OWNERSHIP_TIMEOUT_S:.0f} s: {owners}")


# -- the fleet -----------------------------------------------------------------------------


def _bearing_texts(n: int, seed: int) -> list[str]:
    """``n`` JSON arrays of noisy bearings (0.05 rad) of random places in the paper room (every site's room)."""
    world = preset("paper")
    rng = np.random.default_rng(seed)
    xy = rng.uniform((0, 0), (world.width, world.height), size=(n, 2))
    return [json.dumps([round(float(b), 6) for b in row]) for row in noisy_bearings(world, xy, 0.05, rng)]


def _site_prefixes(sites: list[dict[str, Any]]) -> list[str]:
    """Each site's key prefix: the default site's keys (``bearloc``) and every other site's."""
    return [wire.DEFAULT_PREFIX, *(wire.site_prefix(doc["id"]) for doc in sites)]


def run_fleet(dep: Deployment, prefixes: list[str], robots: int, seconds: float, tag: str) -> Step:
    """Drive ``robots`` robots for ``seconds`` and measure; robot ids start with ``tag`` (one tag per step)."""
    session = dep.session
    arrivals: list[tuple[float, bytes]] = []
    listener = session.declare_subscriber(
        f"{wire.DEFAULT_PREFIX}/**/estimate", lambda s: arrivals.append((time.perf_counter(), s.payload.to_bytes()))
    )
    ids = [f"{tag}-{i}" for i in range(robots)]
    publishers = [
        session.declare_publisher(
            wire.observation_key(rid, prefixes[i % len(prefixes)]),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
            encoding=zenoh.Encoding.APPLICATION_JSON,
        )
        for i, rid in enumerate(ids)
    ]
    texts = _bearing_texts(512, seed=robots)
    sent: dict[tuple[str, float], float] = {}
    before = dep.count(tag)
    cpu0 = [_cpu_seconds(pid) or 0.0 for pid in dep.pids]
    start = time.perf_counter() + 0.2
    end = start + seconds
    j = 0
    while True:
        rnd, r = divmod(j, robots)
        due = start + (rnd + r / robots) * PERIOD_S
        if due >= end:
            break
        now = time.perf_counter()
        if due > now:
            time.sleep(min(due - now, 0.002))
            continue
        t = round(rnd * PERIOD_S, 3)
        body = f'{{"bearings":{texts[j % len(texts)]},"t":{t}}}'.encode()
        sent[(ids[r], t)] = time.perf_counter()
        publishers[r].put(body)
        j += 1
    elapsed = time.perf_counter() - start
    cpu1 = [_cpu_seconds(pid) or 0.0 for pid in dep.pids]
    stored = _drained(dep, tag, before, j)
    listener.undeclare()
    for publisher in publishers:
        publisher.undeclare()
    latencies = []
    for arrived, body in arrivals:
        estimate = json.loads(body)
        started = sent.get((estimate.get("robot_id"), estimate.get("t")))
        if started is not None:
            latencies.append(1e3 * (arrived - started))
    p50, p99 = (float(np.percentile(latencies, q)) for q in (50, 99)) if latencies else (float("inf"),) * 2
    cpu = [100.0 * (b - a) / elapsed for a, b in zip(cpu0, cpu1, strict=True)]
    return Step(robots, elapsed, j, stored, len(latencies), p50, p99, cpu)


def _drained(dep: Deployment, tag: str, before: int, published: int) -> int:
    """The rows of this step once all are stored, or once the count has not moved for :data:`DRAIN_S`."""
    stored, seen, last = 0, -1, time.monotonic()
    while stored < published and time.monotonic() - last < DRAIN_S:
        stored = dep.count(tag) - before
        if stored != seen:
            seen, last = stored, time.monotonic()
        time.sleep(0.05)
    return stored


def ramp_and_run(dep: Deployment, prefixes: list[str], args: argparse.Namespace, name: str) -> tuple[list[Step], Step]:
    """The ramp (growing by ``--ramp-factor`` until a step is not sustained), then the long run at the largest
    sustained fleet."""
    steps: list[Step] = []
    robots = args.start_robots
    while robots <= args.max_robots:
        step = run_fleet(dep, prefixes, robots, args.step_seconds, f"{name}-ramp{len(steps)}")
        steps.append(step)
        print(f"  {name} ramp: {_line(step)}", flush=True)
        if not step.sustained:
            break
        robots = max(robots + 1, round(robots * args.ramp_factor))
    good = [s.robots for s in steps if s.sustained]
    if good and not steps[-1].sustained:  # between the last sustained fleet and the first that was not
        low, high = max(good), steps[-1].robots
        for _ in range(args.refine):
            mid = round(math.sqrt(low * high))
            if mid in (low, high):
                break
            step = run_fleet(dep, prefixes, mid, args.step_seconds, f"{name}-refine{len(steps)}")
            steps.append(step)
            print(f"  {name} refine: {_line(step)}", flush=True)
            low, high = (mid, high) if step.sustained else (low, mid)
        good.append(low)
    robots = max(good) if good else args.start_robots
    for attempt in range(max(1, args.run_tries)):  # a fleet held for 10 s may not hold for the whole run
        final = run_fleet(dep, prefixes, robots, args.seconds, f"{name}-run{attempt}")
        print(f"  {name} run:  {_line(final)}", flush=True)
        if final.sustained:
            break
        robots = max(1, round(robots / math.sqrt(args.ramp_factor)))
    return steps, final


def _line(s: Step) -> str:
    cpu = " / ".join(f"{c:.0f} %" for c in s.cpu_percent)
    return (
        f"{s.robots:5d} robots  {s.obs_per_s:8.1f} obs/s  p50 {s.p50_ms:6.2f} ms  p99 {s.p99_ms:7.2f} ms  "
        f"stored {s.stored}/{s.published} (lost {s.lost})  estimates {s.estimates}  CPU per replica {cpu}"
        f"{'' if s.sustained else '  [not sustained]'}"
    )


# -- the run ---------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--sites", type=int, default=8, help="sites (the paper room under as many ids; default 8)")
    parser.add_argument("--seconds", type=float, default=60.0, help="the run at the largest sustained fleet")
    parser.add_argument("--step-seconds", type=float, default=10.0, help="each ramp step")
    parser.add_argument("--start-robots", type=int, default=8, help="the ramp's first fleet")
    parser.add_argument("--max-robots", type=int, default=4096, help="the ramp stops here")
    parser.add_argument("--ramp-factor", type=float, default=1.5, help="each ramp step's fleet over the last's")
    parser.add_argument(
        "--refine", type=int, default=2, help="steps between the last sustained fleet and the first not (geometric)"
    )
    parser.add_argument(
        "--run-tries",
        type=int,
        default=3,
        help="long runs at most: one not sustained is run again with the fleet over the ramp factor's square root",
    )
    parser.add_argument(
        "--synchronous",
        choices=["FULL", "NORMAL"],
        default="FULL",
        help="store.synchronous of every configuration (PostgreSQL: synchronous_commit on / off)",
    )
    parser.add_argument(
        "--no-retrain", action="store_true", help="replicas without background retraining (graph.rebuild_every null)"
    )
    parser.add_argument("--configs", default="sqlite,one,two", help="which configurations, in order")
    parser.add_argument("--json", action="store_true", help="also print the summary as one JSON line")
    args = parser.parse_args(argv)
    configs = [c for c in args.configs.split(",") if c]
    documents = extra_site_documents(args.sites)
    prefixes = _site_prefixes(documents)
    site_routes = ("", *(f"/sites/{doc['id']}" for doc in documents))
    results: dict[str, Step] = {}
    every = {"BEARLOC_STORE__SYNCHRONOUS": args.synchronous}  # every configuration's environment
    if args.no_retrain:
        every["BEARLOC_GRAPH__REBUILD_EVERY"] = "null"
    with tempfile.TemporaryDirectory(prefix="bearloc-fleet-") as tmp, ExitStack() as stack:
        workdir = Path(tmp)
        router_port = free_port()
        router = [sys.executable, "-m", "bench.zenoh_router", "--listen", f"tcp/127.0.0.1:{router_port}"]
        stack.enter_context(_process(router, dict(os.environ, PYTHONPATH=str(REPO))))
        cluster: Cluster | None = None
        trained_pg = False
        for name in configs:
            print(f"== {name}", flush=True)
            if name == "sqlite":
                replicas: list[dict[str, str]] = [dict(every)]  # SQLite at the deployment's --db file
                count = sqlite_counter(workdir / "replica-0.db", [doc["id"] for doc in documents])
            else:
                if cluster is None:
                    bindir = find_bindir()
                    if bindir is None:
                        raise SystemExit("PostgreSQL server binaries not found under /usr/lib/postgresql/*/bin")
                    cluster = Cluster(bindir)
                    stack.callback(cluster.destroy)
                    cluster.start()
                url = cluster.url()
                n = {"one": 1, "two": 2}[name]
                replicas = [
                    {"BEARLOC_STORE__URL": url, "BEARLOC_CLUSTER__REPLICA_ID": chr(ord("a") + k), **every}
                    for k in range(n)
                ]
                count = postgres_counter(url, [doc["id"] for doc in documents])
            with _deployment(replicas, documents, router_port, workdir, count) as dep:
                if name == "sqlite" or not trained_pg:
                    _train_over_rest(dep.urls[0], site_routes)
                    trained_pg = trained_pg or name != "sqlite"
                _, results[name] = ramp_and_run(dep, prefixes, args, name)
                count.close()
    print()
    for name, step in results.items():
        print(f"{name:>6}: {_line(step)}")
    if "one" in results and "two" in results:
        speedup = results["two"].obs_per_s / results["one"].obs_per_s
        ok = speedup >= SPEEDUP_TARGET and results["two"].sustained
        print(
            f"two / one = {speedup:.2f}x (target >= {SPEEDUP_TARGET}x, p99 < {P99_TARGET_MS:.0f} ms, 0 lost): "
            f"{'OK' if ok else 'NOT MET'}"
        )
    if args.json:
        print(json.dumps({name: step.summary() for name, step in results.items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
