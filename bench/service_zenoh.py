"""Benchmark: the zenoh front door of the deployed service against a bare zenoh echo queryable, same run.

Three processes, as in ``bench/service_rest.py``:

* the service, exactly as deployed: ``python -m service`` (``bearloc serve``)
  with a SQLite file in a temporary folder, its zenoh peer listening on a free
  ``tcp/127.0.0.1`` port, multicast scouting off, REST on another free port;
  before timing, a survey of the paper world is ingested over REST
  (``POST /observations``) and a model trained (``POST /models/train``; cells
  only: ``BEARLOC_GRAPH__ENABLED=false``, like the REST benchmark);
* the baseline, ``python -m bench.zenoh_echo``: a session built from the same
  ``ZenohSettings`` (peer, one loopback listen endpoint, multicast off, same
  channel size and worker-thread model) whose queryable answers every query
  with its payload; its worker blocks on the channel (the bare echo the target
  is measured against);
* for context, a second echo whose worker polls its channel for 300 µs before
  blocking (``--poll-us``; the service's query workers do so with
  ``zenoh.query_poll_us = 300``, off by default): it shows what polling alone
  gives a worker that does nothing on this host;
* this process, the load generator: one client session per server, each
  connected to that server's endpoint only.

1. Queries/s: ``get`` on ``bearloc/localize`` versus ``get`` on the echo key,
   same single-query body, with each of ``--windows`` outstanding queries
   (default 1, 4, 16 and 64: one closed-loop caller up to a crowd of robots).
   Each round lasts ``--seconds`` (1 s) whatever the server's speed, and
   ``--rounds`` (9) rounds are interleaved (echo, service, polled echo, echo,
   ...) so a change in the machine's load lands on all; the median and the best
   round of each are printed with their ratios, and the quartiles of the
   round-by-round ratios (each service round over the echo round just before
   it) show how far one round's ratio strays.  Target: the median service rate
   reaches at least 70 % of the median bare echo rate at every window (its ratio
   to the polled echo is printed too).  On a shared 2-core VM one round's rate
   moves by ±20 %: nine rounds of a second (about two minutes in all) narrow the
   medians enough that a run's verdict no longer turns on one slow round, as it
   did with five of half a second.
2. Ingest: ``--observations`` unlabelled observations published on
   ``bearloc/robot/bench/observation`` through a reliable publisher with
   ``CongestionControl.BLOCK``; the rate counts from the first put until the
   service's SQLite file (opened read-only here) holds every one of them, and
   ``lost`` compares its row count with what was sent.  Target: at least
   5,000 observations/s, none lost.

With ``--sites N`` (default 1: paper alone, all of the above unchanged) the
service serves N sites: ``paper`` and N-1 copies of its document (``site-2``
..., in ``BEARLOC_SITES``; :func:`bench.service_rest.extra_site_documents`),
each with its own survey ingested and trained over REST under
``/sites/{site}/``; the timed gets go round robin over ``bearloc/localize``
(the default site) and every ``bearloc/sites/site-k/localize``, and the ingest
publishes round robin on ``bearloc/robot/bench/observation`` and every
``bearloc/sites/site-k/robot/bench/observation``, counting the rows of every
site's file.  The echoes are the same as ever (their gets rotate over as many
copies of the echo key, so the client does the same work).

Run from the repository root: ``.venv/bin/python -m bench.service_zenoh [--json]``
(or ``python -m bench.service --only zenoh``).  The machine's load matters
(2 shared cores here): compare only numbers printed by the same run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import zenoh

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script: bench/ is on sys.path and bench/service.py would shadow `service`
    sys.path.insert(0, str(REPO))

from bench.service_rest import extra_site_documents  # noqa: E402
from client.local import free_port, stop_process, wait_healthy  # noqa: E402
from service import wire  # noqa: E402
from service.core.world import noisy_bearings, preset  # noqa: E402
from service.settings import ZenohSettings  # noqa: E402
from service.zenoh_config import build_config  # noqa: E402
from sim_robot.survey import survey_observations  # noqa: E402

QUERY_TARGET = 0.70
INGEST_TARGET = 5_000.0
ECHO_KEY = "bench/echo"
#: how long the polled echo polls, microseconds (what ``zenoh.query_poll_us = 300`` gives the service's workers)
ECHO_POLL_US = 300
START_TIMEOUT_S = 60.0
#: gets sent before each timed round (not timed)
WARMUP = 50
#: length of one timed round, seconds (every server, every window)
ROUND_SECONDS = 1.0
#: interleaved timing rounds of every case by default
ROUNDS = 9
#: queries in flight timed by default: one closed-loop caller, then ever more concurrent callers
WINDOWS = (1, 4, 16, 64)


def _windows(text: str) -> tuple[int, ...]:
    """``"1,16"`` -> ``(1, 16)``; each at least 1."""
    values = tuple(int(v) for v in text.split(",") if v.strip())
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"windows must be positive integers, got {text!r}")
    return values


@dataclass
class Rates:
    """Queries/s of every round of one case (server, window), and the server's CPU time per query."""

    rounds: list[float]
    cpu_us: list[float]
    gets: list[int]

    @property
    def median(self) -> float:
        """Median round."""
        return statistics.median(self.rounds)

    @property
    def best(self) -> float:
        """Fastest round."""
        return max(self.rounds)

    @property
    def cpu_us_median(self) -> float:
        """Median over rounds of the server process's CPU time per query, microseconds (all its threads)."""
        return statistics.median(self.cpu_us) if self.cpu_us else math.nan


@dataclass
class ZenohBenchResult:
    """Every figure the benchmark prints (rates per second; ratios service / echo).

    ``echo``, ``echo_polled`` and ``localize`` map each window (queries in flight) to its rounds.
    """

    echo: dict[int, Rates]
    echo_polled: dict[int, Rates]
    localize: dict[int, Rates]
    seconds: float
    publish_rate: float
    ingest_rate: float
    sent: int
    stored: int
    lost: int
    estimates_received: int
    synchronous: str
    sites: int = 1

    def ratios(self) -> dict[int, float]:
        """Median localize rate over median bare echo rate, per window (what the target is about)."""
        return {w: self.localize[w].median / self.echo[w].median for w in self.localize}

    def ratios_to_polled(self) -> dict[int, float]:
        """Median localize rate over median polled echo rate, per window (context)."""
        return {w: self.localize[w].median / self.echo_polled[w].median for w in self.localize}

    def round_ratios(self) -> dict[int, list[float]]:
        """Each localize round over the echo round just before it, per window (how far one round's ratio strays)."""
        return {
            w: [svc / echo for svc, echo in zip(self.localize[w].rounds, self.echo[w].rounds, strict=True)]
            for w in self.localize
        }

    def ok(self) -> bool:
        """Whether every target is met."""
        return min(self.ratios().values()) >= QUERY_TARGET and (self.ingest_rate >= INGEST_TARGET and self.lost == 0)


def _service_polling() -> str:
    """How the service's query workers wait, from the same settings (and environment) the service reads."""
    poll_us = ZenohSettings().query_poll_us
    return f"poll {poll_us} us before blocking" if poll_us else "block at once"


def _client_config(port: int) -> zenoh.Config:
    """A peer that connects to one loopback port, listens nowhere and never scouts by multicast."""
    return build_config(ZenohSettings(listen=[], connect=[f"tcp/127.0.0.1:{port}"], multicast_scouting=False))


def _survey(n_per_cell: int, seed: int) -> list[dict[str, Any]]:
    """Labelled observation documents in every cell of the paper world (0.05 rad bearing noise)."""
    observations = survey_observations(preset("paper"), n_per_cell, noise_rad=0.05, seed=seed, robot_id="survey")
    return [o.model_dump(mode="json", exclude_defaults=True) for o in observations]


def _unlabelled_bodies(n: int, seed: int) -> list[bytes]:
    """``n`` observation bodies as a robot sends them (no truth), bearings from random places."""
    world = preset("paper")
    rng = np.random.default_rng(seed)
    xy = rng.uniform((0, 0), (world.width, world.height), size=(n, 2))
    X = noisy_bearings(world, xy, 0.05, rng)
    return [json.dumps({"bearings": b.tolist(), "t": float(i)}).encode() for i, b in enumerate(X)]


@contextmanager
def _process(cmd: list[str], env: dict[str, str]) -> Iterator[subprocess.Popen[bytes]]:
    proc = subprocess.Popen(cmd, cwd=REPO, env=env)
    try:
        yield proc
    finally:
        stop_process(proc)


def _train_over_rest(url: str, prefixes: tuple[str, ...] = ("",)) -> None:
    """Ingest a survey (20 labelled observations per cell) over REST and train + activate a model, for the
    default site (prefix ``""``) and each ``/sites/{site}`` prefix given (the k-th with survey seed k)."""
    with httpx.Client(base_url=url, timeout=120.0) as http:
        for seed, prefix in enumerate(prefixes):
            r = http.post(f"{prefix}/observations", json={"observations": _survey(20, seed=seed)})
            r.raise_for_status()
            r = http.post(f"{prefix}/models/train", json={})
            r.raise_for_status()


def _wait_answering(session: zenoh.Session, key: str, body: bytes, proc: subprocess.Popen[bytes]) -> None:
    """Until a ``get`` on ``key`` gets an ok reply (the declarations have reached the client)."""
    end = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"server of {key} exited with {proc.returncode}")
        replies = list(session.get(key, payload=body, timeout=2))
        if replies and replies[0].ok is not None:
            return
        time.sleep(0.05)
    raise TimeoutError(key)


def _timed_gets(
    session: zenoh.Session, keys: tuple[str, ...], body: bytes, seconds: float, window: int
) -> tuple[int, float]:
    """Gets on ``keys`` (each in turn) with at most ``window`` outstanding for about ``seconds``;
    ``(gets answered, elapsed s)``.

    After :data:`WARMUP` untimed gets, new gets are sent until ``seconds`` have
    passed, then the outstanding ones are drained (and counted).  Every get must
    get one ok reply.  A round lasts the same time whatever the server's speed,
    so a fast server's round is not a few tens of milliseconds that one
    scheduler hiccup of the shared cores can halve.
    """

    def drain(handler: zenoh.handlers.Handler[zenoh.Reply]) -> None:
        replies = list(handler)
        if len(replies) != 1 or replies[0].ok is None:
            raise RuntimeError(f"{keys}: expected one ok reply, got {replies!r}")

    m = len(keys)
    for i in range(WARMUP):
        drain(session.get(keys[i % m], payload=body, timeout=10))
    pending: deque[zenoh.handlers.Handler[zenoh.Reply]] = deque()
    n = 0
    start = time.perf_counter()
    end = start + seconds
    while True:
        pending.append(session.get(keys[n % m], payload=body, timeout=10))
        n += 1
        if len(pending) >= window:
            drain(pending.popleft())
        if time.perf_counter() >= end:
            break
    while pending:
        drain(pending.popleft())
    return n, time.perf_counter() - start


def _cpu_seconds(pid: int) -> float | None:
    """CPU time used so far by every thread of process ``pid``, seconds (Linux ``schedstat``; ``None`` elsewhere).

    Unlike the rates, this barely depends on what else the machine runs, so it shows
    what one query costs the server itself.
    """
    total = 0
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            try:
                total += int((task / "schedstat").read_text().split()[0])
            except (OSError, ValueError, IndexError):
                continue  # a thread that ended meanwhile
    except OSError:
        return None
    return total / 1e9


def _stored_rows(db: Path) -> int:
    """Rows in the service's observations table, read through a read-only connection."""
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5.0)
    try:
        return int(conn.execute("SELECT COUNT(*) FROM observations").fetchone()[0])
    finally:
        conn.close()


def _ingest(
    session: zenoh.Session, dbs: list[Path], bodies: list[bytes], prefixes: tuple[str, ...] = (wire.DEFAULT_PREFIX,)
) -> tuple[float, float, int]:
    """Publish ``bodies`` reliably (BLOCK), round robin on the observation key under each of ``prefixes``;
    ``(publish rate, stored rate, stored)`` once the files ``dbs`` hold them all.

    One file (the default) is counted as ever, through a new read-only connection each poll; several files
    through one read-only connection each, kept open (a connection costs about 1.5 ms to open here: ten of them
    each poll would take a core's worth of CPU from the service being measured)."""
    kept: list[sqlite3.Connection] = []
    if len(dbs) == 1:
        db = dbs[0]

        def rows() -> int:
            return _stored_rows(db)
    else:
        kept = [sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5.0) for db in dbs]

        def rows() -> int:
            return sum(int(c.execute("SELECT COUNT(*) FROM observations").fetchone()[0]) for c in kept)

    before = rows()
    publishers = [
        session.declare_publisher(
            wire.observation_key("bench", prefix),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
            encoding=zenoh.Encoding.APPLICATION_JSON,
        )
        for prefix in prefixes
    ]
    m = len(publishers)
    start = time.perf_counter()
    if m == 1:
        publisher = publishers[0]
        for body in bodies:
            publisher.put(body)
    else:
        for i, body in enumerate(bodies):
            publishers[i % m].put(body)
    published = time.perf_counter()
    stored, last_change, seen = 0, time.perf_counter(), -1
    while stored < len(bodies) and time.perf_counter() - last_change < 10.0:  # give up after 10 s without progress
        stored = rows() - before
        if stored != seen:
            seen, last_change = stored, time.perf_counter()
        time.sleep(0.01)
    done = time.perf_counter()
    for publisher in publishers:
        publisher.undeclare()
    for conn in kept:
        conn.close()
    return len(bodies) / (published - start), stored / (done - start), stored


def measure(
    workdir: Path,
    *,
    seconds: float = ROUND_SECONDS,
    windows: tuple[int, ...] = WINDOWS,
    observations: int = 30_000,
    rounds: int = ROUNDS,
    synchronous: str = "FULL",
    sites: int = 1,
    metric: str | None = None,
) -> ZenohBenchResult:
    """Start both servers, time the interleaved query rounds, then the ingest; see the module docstring.

    ``metric``: the measure every query names (``None``, the default: none, i.e. ``auto``, the body as before)."""
    db = workdir / "bench.db"
    documents = extra_site_documents(sites)
    extra = [doc["id"] for doc in documents]
    dbs = [db, *(workdir / f"{db.stem}.sites" / f"{site}.db" for site in extra)]  # where Sites keeps each one
    http_port, service_port, echo_port, polled_port = free_port(), free_port(), free_port(), free_port()
    env = {
        **os.environ,
        "PYTHONPATH": str(REPO),
        "BEARLOC_LOG_LEVEL": "warning",
        "BEARLOC_GRAPH__ENABLED": "false",
        "BEARLOC_STORE__SYNCHRONOUS": synchronous,
        "BEARLOC_ZENOH__MULTICAST_SCOUTING": "false",
    }
    if documents:
        env["BEARLOC_SITES"] = json.dumps(documents)
    service_cmd = [sys.executable, "-m", "service", "--port", str(http_port), "--db", str(db)]
    service_cmd += ["--zenoh-listen", f"tcp/127.0.0.1:{service_port}"]
    echo_cmd = [sys.executable, "-m", "bench.zenoh_echo", "--key", ECHO_KEY, "--listen"]
    polled_cmd = [*echo_cmd, f"tcp/127.0.0.1:{polled_port}", "--poll-us", str(ECHO_POLL_US)]
    echo_cmd.append(f"tcp/127.0.0.1:{echo_port}")
    query: dict[str, Any] = {"bearings": _survey(1, seed=1)[0]["bearings"]}
    if metric is not None:
        query["metric"] = metric
    body = json.dumps(query).encode()
    localize_keys = (wire.localize_key(), *(wire.localize_key(wire.site_prefix(site)) for site in extra))
    echo_keys = (ECHO_KEY,) * len(localize_keys)
    with (
        _process(service_cmd, env) as service,
        _process(echo_cmd, env) as echo,
        _process(polled_cmd, env) as polled,
    ):
        wait_healthy(f"http://127.0.0.1:{http_port}", service, START_TIMEOUT_S)
        _train_over_rest(f"http://127.0.0.1:{http_port}", ("", *(f"/sites/{site}" for site in extra)))
        with (
            zenoh.open(_client_config(service_port)) as to_service,
            zenoh.open(_client_config(echo_port)) as to_echo,
            zenoh.open(_client_config(polled_port)) as to_polled,
        ):
            servers = {  # in this order: each service round follows an echo round, its pair
                "echo": (to_echo, echo_keys, echo),
                "localize": (to_service, localize_keys, service),
                "echo_polled": (to_polled, echo_keys, polled),
            }
            for session, keys, proc in servers.values():
                for key in sorted(set(keys)):
                    _wait_answering(session, key, body, proc)
            print(f"(service pid {service.pid}, echo pid {echo.pid}, polled echo pid {polled.pid})", flush=True)
            cases = {(name, w): server for w in windows for name, server in servers.items()}
            rates = {case: Rates([], [], []) for case in cases}
            for _ in range(rounds):  # interleaved: every server at every window, then again
                for case, (session, keys, proc) in cases.items():
                    cpu_before = _cpu_seconds(proc.pid)
                    n, elapsed = _timed_gets(session, keys, body, seconds, window=case[1])
                    cpu_after = _cpu_seconds(proc.pid)
                    rates[case].rounds.append(n / elapsed)
                    rates[case].gets.append(n)
                    if cpu_before is not None and cpu_after is not None:  # warm-up gets included: (n + 50)
                        rates[case].cpu_us.append((cpu_after - cpu_before) / (n + WARMUP) * 1e6)

            # room for every estimate, so this channel never pushes back on the client's receive path
            estimates = (
                wire.estimate_key("bench") if not extra else wire.estimate_key("bench", f"{wire.DEFAULT_PREFIX}/**")
            )
            received = to_service.declare_subscriber(estimates, zenoh.handlers.FifoChannel(observations))
            prefixes = (wire.DEFAULT_PREFIX, *(wire.site_prefix(site) for site in extra))
            publish_rate, ingest_rate, stored = _ingest(to_service, dbs, _unlabelled_bodies(observations, 2), prefixes)
            time.sleep(0.5)  # let the last estimates arrive (informational count only)
            n_estimates = 0
            while received.handler.try_recv() is not None:
                n_estimates += 1
            received.undeclare()
    return ZenohBenchResult(
        echo={w: rates[("echo", w)] for w in windows},
        echo_polled={w: rates[("echo_polled", w)] for w in windows},
        localize={w: rates[("localize", w)] for w in windows},
        seconds=seconds,
        publish_rate=publish_rate,
        ingest_rate=ingest_rate,
        sent=observations,
        stored=stored,
        lost=observations - stored,
        estimates_received=n_estimates,
        synchronous=synchronous,
        sites=sites,
    )


def report(r: ZenohBenchResult) -> str:
    """The printed summary: rates, ratios against the echo baseline, targets."""
    mark = {True: "ok", False: "BELOW TARGET"}

    def line(label: str, svc: Rates, echo: Rates, polled: Rates, paired: list[float]) -> str:
        ratio = svc.median / echo.median
        q1, q2, q3 = statistics.quantiles(paired, n=4, method="inclusive") if len(paired) > 1 else paired * 3
        return (
            f"  {label:13s} localize {svc.median:7.0f}/s (best {svc.best:7.0f})  "
            f"echo {echo.median:7.0f}/s (best {echo.best:7.0f})  ratio {ratio:.2f} (best/best "
            f"{svc.best / echo.best:.2f})  [{mark[ratio >= QUERY_TARGET]}, target >= {QUERY_TARGET:.2f}]\n"
            f"  {'':13s} round by round (service / the echo round before it): quartiles "
            f"{q1:.2f} / {q2:.2f} / {q3:.2f}\n"
            f"  {'':13s} polled echo {polled.median:7.0f}/s (best {polled.best:7.0f}): "
            f"localize / polled echo {svc.median / polled.median:.2f}\n"
            f"  {'':13s} server CPU per query (all threads, median): localize {svc.cpu_us_median:5.0f} us, "
            f"echo {echo.cpu_us_median:5.0f} us, polled echo {polled.cpu_us_median:5.0f} us\n"
            f"  {'':13s} gets per round (median): localize {statistics.median(svc.gets):.0f}, "
            f"echo {statistics.median(echo.gets):.0f}, polled echo {statistics.median(polled.gets):.0f}"
        )

    rounds = len(next(iter(r.echo.values())).rounds)
    sites = (
        [f"{r.sites} sites, each trained: gets and observations round robin over the default site's keys and each "
         "bearloc/sites/site-k/ (the echoes unchanged)"]
        if r.sites > 1
        else []
    )  # fmt: skip
    return "\n".join(
        [
            *sites,
            "zenoh queries: bearloc/localize of `python -m service` vs a bare echo queryable process, same config",
            f"  (the service's query workers {_service_polling()}; the polled echo polls {ECHO_POLL_US} us",
            "  before blocking; the bare echo blocks at once);",
            f"  median of {rounds} interleaved rounds of {r.seconds:g} s each:",
            *(
                line(f"{w} in flight:", r.localize[w], r.echo[w], r.echo_polled[w], paired)
                for w, paired in r.round_ratios().items()
            ),
            f"zenoh ingest (reliable, CongestionControl.BLOCK, SQLite synchronous={r.synchronous}):",
            f"  sent {r.sent}, stored {r.stored}, lost {r.lost}; published {r.publish_rate:.0f}/s, "
            f"stored {r.ingest_rate:.0f}/s  [{mark[r.ingest_rate >= INGEST_TARGET and r.lost == 0]}, "
            f"target >= {INGEST_TARGET:.0f}/s and none lost]",
            f"  estimates received by the publisher: {r.estimates_received} (estimates are put with DROP)",
        ]
    )


def run(
    *,
    seconds: float = ROUND_SECONDS,
    windows: tuple[int, ...] = WINDOWS,
    observations: int = 30_000,
    rounds: int = ROUNDS,
    synchronous: str = "FULL",
    sites: int = 1,
    metric: str | None = None,
) -> dict[str, object]:
    """Measure in a temporary folder, print the report, return every figure (ratios and ``ok`` included);
    ``sites`` > 1 serves and spreads the load over that many sites (see the module docs)."""
    if sites < 1:
        raise ValueError(f"sites must be at least 1, got {sites}")
    with tempfile.TemporaryDirectory(prefix="bearloc-bench-") as tmp:
        result = measure(
            Path(tmp),
            seconds=seconds,
            windows=windows,
            observations=observations,
            rounds=rounds,
            synchronous=synchronous,
            sites=sites,
            metric=metric,
        )
    print(f"localize queries name metric {metric!r}" if metric else "localize queries name no metric (auto)")
    print(report(result))
    return {
        **asdict(result),
        "metric": metric or "auto",
        "ratios": result.ratios(),
        "ratios_to_polled": result.ratios_to_polled(),
        "round_ratios": result.round_ratios(),
        "ok": result.ok(),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument(
        "--seconds", type=float, default=ROUND_SECONDS, help=f"length of each round, s (default {ROUND_SECONDS})"
    )
    parser.add_argument(
        "--windows",
        type=_windows,
        default=WINDOWS,
        help=f"queries in flight, comma-separated (default {','.join(map(str, WINDOWS))})",
    )
    parser.add_argument("--observations", type=int, default=30_000, help="observations published (default 30000)")
    parser.add_argument("--rounds", type=int, default=ROUNDS, help=f"interleaved timing rounds (default {ROUNDS})")
    parser.add_argument("--synchronous", choices=["FULL", "NORMAL"], default="FULL", help="SQLite synchronous")
    parser.add_argument("--sites", type=int, default=1, help="sites served and loaded round robin (default 1: paper)")
    parser.add_argument("--json", action="store_true", help="also print the figures as one JSON line")
    parser.add_argument(
        "--metric",
        default=None,
        help="the measure each localize query names (default: none, i.e. auto, the body as before); e.g. geometric",
    )
    args = parser.parse_args(argv)
    figures = run(
        seconds=args.seconds,
        windows=args.windows,
        observations=args.observations,
        rounds=args.rounds,
        synchronous=args.synchronous,
        sites=args.sites,
        metric=args.metric,
    )
    if args.json:
        print(json.dumps(figures))
    return 0 if figures["ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
