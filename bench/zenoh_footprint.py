"""Benchmark: how much code and data answering one zenoh localize query touches, against the bare echo, same run.

``bench/service_zenoh.py`` times queries/s on a machine whose other processes
(the load generator among them) evict the caches between queries, so a query's
cost there is mostly the cache lines it must fetch again, and its figures move
by ±0.05 from run to run.  This benchmark counts those lines instead, with
valgrind's cache simulator, so a change to the hot path can be judged by one
deterministic number:

* a query worker runs in this process under ``valgrind --tool=callgrind``
  (simulated caches: I1 and D1 32 KiB, LL 1 MiB, 8-way, 64-byte lines) while a
  client process (not under valgrind) sends it ``--queries`` single localize
  queries one at a time, each waiting for its answer;
* before each query the worker reads a 4 MiB buffer, so the query starts with
  cold caches (what the other processes of a loaded machine leave behind);
* only the answering of a query is counted (callgrind collects inside a ctypes
  callback alone: ``--toggle-collect=_CallPythonObject``): for the service,
  ``ZenohNode._answer_localize`` (parse, score, serialise, reply, finalise) on a
  trained cells-only model; for the baseline, the bare echo's reply and finalise
  of ``bench/zenoh_echo.py``;
* printed per query, for both: instructions executed, first-level misses and
  last-level misses (the lines fetched from beyond the simulated 1 MiB cache),
  and the ratio service / echo of each.

No target: it is a diagnostic for ``bench/service_zenoh.py``'s target (lower is
better).  Needs valgrind on the PATH (Debian: ``apt-get install valgrind``);
without it the benchmark says so and exits 0.

``.venv/bin/python -m bench.zenoh_footprint [--queries 200] [--json]``
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any, TypeVar

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script: bench/ is on sys.path and bench/service.py would shadow `service`
    sys.path.insert(0, str(REPO))

#: caches simulated by callgrind: size, associativity, line size (bytes)
CACHES = ("--I1=32768,8,64", "--D1=32768,8,64", "--LL=1048576,8,64")
#: the C function of ctypes' callback trampoline inside which callgrind collects
TOGGLE = "_CallPythonObject"
#: queries answered before counting starts (models built, caches of zenoh and numba filled)
WARMUP = 50
#: bytes read before each query to evict the simulated caches (4 times the last level)
THRASH_BYTES = 4 << 20
#: callgrind events, as its output file names them
EVENTS = ("Ir", "I1mr", "D1mr", "ILmr", "DLmr", "DLmw")
_T = TypeVar("_T")
_CLIENT = """
import json, sys, zenoh
from bench.service_zenoh import _client_config, _survey
port, key, n = int(sys.argv[1]), sys.argv[2], int(sys.argv[3])
body = json.dumps({"bearings": _survey(1, seed=1)[0]["bearings"]}).encode()
with zenoh.open(_client_config(port)) as session:
    for _ in range(n):
        replies = list(session.get(key, payload=body, timeout=120))
        if len(replies) != 1 or replies[0].ok is None:
            raise SystemExit(f"{key}: expected one ok reply, got {replies!r}")
"""


@dataclass(frozen=True)
class Footprint:
    """Per query: instructions, first-level misses (code, data), last-level misses (code, data read + write)."""

    instructions: float
    l1_code: float
    l1_data: float
    ll_code: float
    ll_data: float

    @property
    def ll_lines(self) -> float:
        """Lines fetched from beyond the last simulated level, code and data."""
        return self.ll_code + self.ll_data


def _totals(out_file: Path) -> dict[str, int]:
    """The collected event totals of a callgrind output file."""
    events: list[str] = []
    for line in out_file.read_text().splitlines():
        if line.startswith("events:"):
            events = line.split()[1:]
        elif line.startswith(("summary:", "totals:")) and events:
            return dict(zip(events, map(int, line.split()[1:]), strict=False))
    raise RuntimeError(f"no totals in {out_file}")


def _footprint(totals: dict[str, int], queries: int) -> Footprint:
    t = {e: totals.get(e, 0) / queries for e in EVENTS}
    return Footprint(t["Ir"], t["I1mr"], t["D1mr"], t["ILmr"], t["DLmr"] + t["DLmw"])


class _Counted:
    """Runs a query's answering where callgrind counts it, after evicting the caches; stops after ``n`` counted."""

    def __init__(self, n: int) -> None:
        import numpy as np

        self._buffer = np.ones(THRASH_BYTES // 8)
        self._left_to_warm = WARMUP
        self._left = n
        self.done = threading.Event()

    def __call__(self, fn: Callable[[], _T]) -> _T:
        if self._left_to_warm > 0 or self._left <= 0:
            self._left_to_warm -= 1
            return fn()
        self._buffer.sum()  # outside the callback: not counted
        result: list[_T] = []
        ctypes.CFUNCTYPE(None)(lambda: result.append(fn()))()
        if not result:  # ctypes printed the callback's exception
            raise RuntimeError("the counted call failed")
        self._left -= 1
        if self._left == 0:
            self.done.set()
        return result[0]


def _serve_counted(kind: str, queries: int, workdir: Path) -> None:
    """The process callgrind runs: a query worker of ``kind`` (``service`` or ``echo``) and its client."""
    import zenoh

    from bench.zenoh_echo import DEFAULT_KEY as ECHO_KEY
    from client.local import free_port
    from service import wire
    from service.channel_poll import PollingReceiver
    from service.settings import Settings
    from service.zenoh_config import build_config

    counted = _Counted(queries)
    port = free_port()
    settings = Settings(
        store={"path": workdir / f"{kind}.db"},  # type: ignore[arg-type]
        graph={"enabled": False},  # type: ignore[arg-type]
        zenoh={"listen": [f"tcp/127.0.0.1:{port}"], "multicast_scouting": False, "query_poll_us": 0},  # type: ignore[arg-type]
    )
    if kind == "service":
        from service.core.world import paper_world
        from service.sites import Sites
        from service.telemetry import Telemetry
        from service.zenoh_node import ZenohNode
        from sim_robot.survey import survey_observations

        sites = Sites(settings, Telemetry())
        sites.start()
        engine = sites.default
        engine.observe_many(survey_observations(paper_world(), 20, noise_rad=0.05, seed=0, robot_id="survey"))
        engine.train(wire.TrainRequest())
        node = ZenohNode(settings.zenoh, sites)
        answer = node._workers._answer_localize  # the localize worker's answering of a group, counted

        def counted_answer(*args: Any) -> int:
            return counted(lambda: answer(*args))

        node._workers._answer_localize = counted_answer  # type: ignore[method-assign,assignment]
        node.start()
        key = wire.localize_key()

        def stop() -> None:
            node.close()
            sites.close()
    else:
        session = zenoh.open(build_config(settings.zenoh))
        queryable = session.declare_queryable(ECHO_KEY, zenoh.handlers.FifoChannel(settings.zenoh.queue_size))

        def echo(query: zenoh.Query) -> None:  # what bench.zenoh_echo.serve does with each query
            with query:
                payload = query.payload
                query.reply(query.key_expr, payload.to_bytes() if payload is not None else b"", encoding=_JSON)

        def serve(receiver: PollingReceiver[zenoh.Query]) -> None:
            while True:
                try:
                    (query,) = receiver.take(1)
                except zenoh.ZError:
                    return
                counted(partial(echo, query))

        _JSON = zenoh.Encoding.APPLICATION_JSON
        worker = threading.Thread(target=serve, args=(PollingReceiver(queryable.handler),), daemon=True)
        worker.start()
        key = ECHO_KEY

        def stop() -> None:
            queryable.undeclare()
            worker.join(10)
            session.close()

    env = {**os.environ, "PYTHONPATH": str(REPO)}
    client = subprocess.Popen(
        [sys.executable, "-c", _CLIENT, str(port), key, str(WARMUP + queries + 10)], cwd=REPO, env=env
    )
    try:
        if not counted.done.wait(1800):
            raise TimeoutError(f"{kind}: {queries} queries not answered")
    finally:
        client.kill()
        client.wait()
        stop()


def measure(kind: str, queries: int, workdir: Path) -> Footprint:
    """Run :func:`_serve_counted` for ``kind`` under callgrind; its footprint per query."""
    out = workdir / f"callgrind.{kind}"
    cmd = [
        "valgrind",
        "--tool=callgrind",
        "--collect-atstart=no",
        f"--toggle-collect={TOGGLE}",
        "--cache-sim=yes",
        *CACHES,
        f"--callgrind-out-file={out}",
        sys.executable,
        "-m",
        "bench.zenoh_footprint",
        "--serve",
        kind,
        "--queries",
        str(queries),
        "--workdir",
        str(workdir),
    ]
    log = workdir / f"valgrind.{kind}.log"
    with log.open("wb") as f:
        done = subprocess.run(cmd, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=f, stderr=f)
    if done.returncode != 0:
        raise RuntimeError(f"{kind} under callgrind exited {done.returncode}:\n{log.read_text()[-3000:]}")
    return _footprint(_totals(out), queries)


def report(service: Footprint, echo: Footprint, queries: int) -> str:
    """The printed table: per query, service, echo and their ratio."""
    rows = [
        ("instructions", service.instructions, echo.instructions),
        ("L1 misses, code", service.l1_code, echo.l1_code),
        ("L1 misses, data", service.l1_data, echo.l1_data),
        ("LL misses, code", service.ll_code, echo.ll_code),
        ("LL misses, data", service.ll_data, echo.ll_data),
        ("LL misses, all", service.ll_lines, echo.ll_lines),
    ]
    lines = [
        "zenoh localize worker vs bare echo worker: cache footprint per query under callgrind",
        f"  ({queries} queries each, one at a time, caches evicted before each; I1/D1 32 KiB, LL 1 MiB, 64-byte lines)",
        f"  {'':18s} {'service':>10s} {'echo':>10s} {'service / echo':>15s}",
    ]
    lines += [f"  {name:18s} {s:10.0f} {e:10.0f} {s / e:15.2f}" for name, s, e in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--queries", type=int, default=200, help="queries counted per worker (default 200)")
    parser.add_argument("--json", action="store_true", help="also print the figures as one JSON line")
    parser.add_argument("--serve", choices=["service", "echo"], help=argparse.SUPPRESS)  # the process under valgrind
    parser.add_argument("--workdir", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.serve:
        _serve_counted(args.serve, args.queries, args.workdir)
        return 0
    if shutil.which("valgrind") is None:
        print("bench.zenoh_footprint: valgrind is not installed (apt-get install valgrind): skipped")
        return 0
    with tempfile.TemporaryDirectory(prefix="bearloc-footprint-") as tmp:
        service = measure("service", args.queries, Path(tmp))
        echo = measure("echo", args.queries, Path(tmp))
    print(report(service, echo, args.queries))
    if args.json:
        print(json.dumps({"service": asdict(service), "echo": asdict(echo), "queries": args.queries}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
