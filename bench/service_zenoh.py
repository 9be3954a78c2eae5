"""Benchmark: the zenoh front door against a bare zenoh echo queryable, same session config, same run.

1. Queries/s: ``get`` on ``bearloc/localize`` (real Engine, trained model)
   versus ``get`` on a bare echo queryable (a second session built from the
   same :class:`ZenohSettings`, one worker thread that replies with the query's
   payload), same body, same client session; once with one query in flight and
   once with a window of ``--window`` outstanding queries.  Target: the service
   reaches at least 70% of the echo rate.
2. Ingest: a client publishes ``--observations`` observations on
   ``bearloc/robot/bench/observation`` through a reliable publisher with
   ``CongestionControl.BLOCK``; the rate counts from the first put until the
   SQLite store holds every one of them, and ``lost`` compares the store's row
   count with what was sent.  Target: at least 5,000 observations/s, none lost.

Run with ``python bench/service_zenoh.py`` (or through ``bench/service.py``).
The machine's load matters (2 shared cores here): compare only numbers printed
by the same run.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any, cast

import numpy as np
import zenoh

if __package__ in (None, ""):  # run as a script: bench/ is on sys.path and bench/service.py would shadow `service`
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from service import wire
from service.core.world import noisy_bearings, preset
from service.engine import Engine
from service.settings import GraphSettings, Settings, StoreSettings, ZenohSettings
from service.store import Store
from service.zenoh_config import build_config
from service.zenoh_node import ZenohNode

QUERY_TARGET = 0.70
INGEST_TARGET = 5_000.0
ECHO_KEY = "bench/echo"
PLUMBING_PREFIX = "plumbing"


@dataclass
class ZenohBenchResult:
    """Every figure the benchmark prints (rates per second, ratios service / echo)."""

    echo_qps_serial: float
    localize_qps_serial: float
    echo_qps_window: float
    localize_qps_window: float
    plumbing_qps_serial: float
    plumbing_qps_window: float
    window: int
    publish_rate: float
    ingest_rate: float
    sent: int
    stored: int
    lost: int
    estimates_received: int
    synchronous: str

    @property
    def ratio_serial(self) -> float:
        """Localize queries/s over echo queries/s, one query in flight."""
        return self.localize_qps_serial / self.echo_qps_serial

    @property
    def ratio_window(self) -> float:
        """Localize queries/s over echo queries/s, ``window`` queries in flight."""
        return self.localize_qps_window / self.echo_qps_window

    def ok(self) -> bool:
        """Whether every target is met."""
        return min(self.ratio_serial, self.ratio_window) >= QUERY_TARGET and (
            self.ingest_rate >= INGEST_TARGET and self.lost == 0
        )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _client_config(*ports: int) -> zenoh.Config:
    """A peer that connects to every port on loopback and never scouts by multicast."""
    return build_config(
        ZenohSettings(listen=[], connect=[f"tcp/127.0.0.1:{p}" for p in ports], multicast_scouting=False)
    )


def _survey(n_per_cell: int, seed: int) -> list[wire.Observation]:
    """Labelled observations in every cell of the paper world (0.05 rad bearing noise)."""
    world = preset("paper")
    rng = np.random.default_rng(seed)
    xy, _ = world.random_positions(n_per_cell, rng)
    X = noisy_bearings(world, xy, 0.05, rng)
    return [
        wire.Observation(robot_id="survey", bearings=b.tolist(), position=wire.Position(x=float(p[0]), y=float(p[1])))
        for b, p in zip(X, xy, strict=True)
    ]


def _unlabelled_bodies(n: int, seed: int) -> list[bytes]:
    """``n`` observation bodies as a robot sends them (no truth), bearings from random places."""
    world = preset("paper")
    rng = np.random.default_rng(seed)
    xy = rng.uniform((0, 0), (world.width, world.height), size=(n, 2))
    X = noisy_bearings(world, xy, 0.05, rng)
    return [json.dumps({"bearings": b.tolist(), "t": float(i)}).encode() for i, b in enumerate(X)]


class _Echo:
    """A bare zenoh queryable on its own session: one worker replies with each query's payload."""

    def __init__(self, settings: ZenohSettings) -> None:
        self.session = zenoh.open(build_config(settings))
        self.queryable = self.session.declare_queryable(ECHO_KEY, zenoh.handlers.FifoChannel(settings.queue_size))
        self._thread = threading.Thread(target=self._serve, args=(self.queryable.handler,), daemon=True)
        self._thread.start()

    @staticmethod
    def _serve(channel: zenoh.handlers.Handler[zenoh.Query]) -> None:
        while True:
            try:
                query = channel.recv()
            except zenoh.ZError:
                return
            with query:
                payload = query.payload
                query.reply(query.key_expr, payload.to_bytes() if payload is not None else b"")

    def close(self) -> None:
        self.queryable.undeclare()
        self._thread.join(5)
        self.session.close()


class _PrecomputedLocalize:
    """The real engine, except that localize answers one estimate computed up front.

    Served by a second ZenohNode, it shows what the node itself costs per query
    (channel, worker thread, JSON in and out, reply) without the model's arithmetic.
    """

    def __init__(self, engine: Engine, estimate: wire.Estimate) -> None:
        self._engine = engine
        self._estimate = estimate

    def __getattr__(self, name: str) -> Any:
        return getattr(self._engine, name)

    def localize(self, q: wire.LocalizeQuery) -> wire.Estimate:
        return self._estimate

    def localize_batch(self, b: wire.LocalizeBatch) -> wire.EstimateBatch:
        return wire.EstimateBatch(estimates=[self._estimate] * len(b.queries))


def _queries_per_second(session: zenoh.Session, key: str, body: bytes, n: int, window: int) -> float:
    """Rate of ``n`` gets on ``key`` with at most ``window`` outstanding; every get must get one ok reply."""

    def drain(handler: zenoh.handlers.Handler[zenoh.Reply]) -> None:
        replies = list(handler)
        if len(replies) != 1 or replies[0].ok is None:
            raise RuntimeError(f"{key}: expected one ok reply, got {replies!r}")

    for _ in range(50):  # warm up
        drain(session.get(key, payload=body, timeout=10))
    pending: deque[zenoh.handlers.Handler[zenoh.Reply]] = deque()
    start = time.perf_counter()
    for _ in range(n):
        pending.append(session.get(key, payload=body, timeout=10))
        if len(pending) >= window:
            drain(pending.popleft())
    while pending:
        drain(pending.popleft())
    return n / (time.perf_counter() - start)


def _interleaved_best(cases: dict[tuple[str, int], Callable[[], float]], repeat: int) -> dict[tuple[str, int], float]:
    """Best rate of each case over ``repeat`` rounds, each round running every case once in turn.

    Interleaving keeps a change in the machine's load (2 shared cores) from
    landing on one case only, so the ratios compare like with like.
    """
    best = dict.fromkeys(cases, 0.0)
    for _ in range(repeat):
        for case, fn in cases.items():
            best[case] = max(best[case], fn())
    return best


def _ingest(session: zenoh.Session, store: Store, bodies: list[bytes]) -> tuple[float, float, int]:
    """Publish ``bodies`` reliably (BLOCK); ``(publish rate, stored rate, stored)`` once the store has them all."""
    before = store.count_observations()
    publisher = session.declare_publisher(
        wire.observation_key("bench"),
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
        encoding=zenoh.Encoding.APPLICATION_JSON,
    )
    start = time.perf_counter()
    for body in bodies:
        publisher.put(body)
    published = time.perf_counter()
    stored, last_change, seen = 0, time.perf_counter(), -1
    while stored < len(bodies) and time.perf_counter() - last_change < 10.0:  # give up after 10 s without progress
        stored = store.count_observations() - before
        if stored != seen:
            seen, last_change = stored, time.perf_counter()
        time.sleep(0.002)
    done = time.perf_counter()
    publisher.undeclare()
    return len(bodies) / (published - start), stored / (done - start), stored


def measure(
    workdir: Path,
    *,
    queries: int = 1500,
    window: int = 16,
    observations: int = 30_000,
    repeat: int = 5,
    synchronous: str = "FULL",
) -> ZenohBenchResult:
    """Run both measurements with a fresh store under ``workdir``; see the module docstring."""
    service_port, echo_port, plumbing_port = _free_port(), _free_port(), _free_port()
    settings = Settings(
        store=StoreSettings(path=workdir / "bench.db", synchronous=synchronous),  # type: ignore[arg-type]
        graph=GraphSettings(enabled=False),
        zenoh=ZenohSettings(listen=[f"tcp/127.0.0.1:{service_port}"]),
    )
    echo_settings = settings.zenoh.model_copy(update={"listen": [f"tcp/127.0.0.1:{echo_port}"]})
    plumbing_settings = settings.zenoh.model_copy(
        update={"listen": [f"tcp/127.0.0.1:{plumbing_port}"], "prefix": PLUMBING_PREFIX}
    )
    store = Store(settings.store.path, synchronous=settings.store.synchronous)
    engine = Engine(store, settings)
    engine.start()
    engine.observe_many(_survey(20, seed=0))
    engine.train(wire.TrainRequest())
    node = ZenohNode(settings.zenoh, engine).start()
    echo = _Echo(echo_settings)
    one = engine.localize(wire.LocalizeQuery(bearings=_survey(1, seed=1)[0].bearings))
    plumbing = ZenohNode(plumbing_settings, cast(Engine, _PrecomputedLocalize(engine, one))).start()
    n_estimates = 0
    try:
        with zenoh.open(_client_config(service_port, echo_port, plumbing_port)) as client:
            tokens = client.liveliness().declare_subscriber(
                wire.service_liveliness_key(), zenoh.handlers.FifoChannel(4), history=True
            )
            tokens.handler.recv()  # the service's declarations have reached the client
            plumbing_tokens = client.liveliness().declare_subscriber(
                wire.service_liveliness_key(PLUMBING_PREFIX), zenoh.handlers.FifoChannel(4), history=True
            )
            plumbing_tokens.handler.recv()
            body = json.dumps({"bearings": _survey(1, seed=1)[0].bearings}).encode()
            while not list(client.get(ECHO_KEY, payload=body, timeout=10)):
                time.sleep(0.05)  # the echo queryable's declaration has reached the client

            plumbing_key = wire.localize_key(PLUMBING_PREFIX)
            cases = [(k, w) for w in (1, window) for k in (ECHO_KEY, wire.localize_key(), plumbing_key)]
            best = _interleaved_best(
                {case: partial(_queries_per_second, client, case[0], body, queries, case[1]) for case in cases}, repeat
            )
            echo_serial, localize_serial, plumbing_serial = (
                best[(k, 1)] for k in (ECHO_KEY, wire.localize_key(), plumbing_key)
            )
            echo_window, localize_window, plumbing_window = (
                best[(k, window)] for k in (ECHO_KEY, wire.localize_key(), plumbing_key)
            )

            # room for every estimate, so this channel never pushes back on the client's receive path
            received = client.declare_subscriber(wire.estimate_key("bench"), zenoh.handlers.FifoChannel(observations))
            publish_rate, ingest_rate, stored = _ingest(client, store, _unlabelled_bodies(observations, 2))
            time.sleep(0.5)  # let the last estimates arrive (informational count only)
            while received.handler.try_recv() is not None:
                n_estimates += 1
            received.undeclare()
    finally:
        echo.close()
        plumbing.close()
        node.close()
        engine.close()
        store.close()
    return ZenohBenchResult(
        echo_qps_serial=echo_serial,
        localize_qps_serial=localize_serial,
        echo_qps_window=echo_window,
        localize_qps_window=localize_window,
        plumbing_qps_serial=plumbing_serial,
        plumbing_qps_window=plumbing_window,
        window=window,
        publish_rate=publish_rate,
        ingest_rate=ingest_rate,
        sent=observations,
        stored=stored,
        lost=observations - stored,
        estimates_received=n_estimates,
        synchronous=synchronous,
    )


def report(r: ZenohBenchResult) -> str:
    """The printed summary: rates, ratios against the echo baseline, targets."""
    mark = {True: "ok", False: "BELOW TARGET"}
    return "\n".join(
        [
            "zenoh queries (bearloc/localize vs bare echo queryable, same config, same run):",
            f"  1 in flight:  localize {r.localize_qps_serial:8.0f}/s  echo {r.echo_qps_serial:8.0f}/s  "
            f"ratio {r.ratio_serial:.2f}  [{mark[r.ratio_serial >= QUERY_TARGET]}, target >= {QUERY_TARGET:.2f}]",
            f"  {r.window} in flight: localize {r.localize_qps_window:8.0f}/s  echo {r.echo_qps_window:8.0f}/s  "
            f"ratio {r.ratio_window:.2f}  [{mark[r.ratio_window >= QUERY_TARGET]}, target >= {QUERY_TARGET:.2f}]",
            "  the node's own cost (same node code, localize answers a precomputed estimate):",
            f"    1 in flight:  {r.plumbing_qps_serial:8.0f}/s  ratio to echo "
            f"{r.plumbing_qps_serial / r.echo_qps_serial:.2f}",
            f"    {r.window} in flight: {r.plumbing_qps_window:8.0f}/s  ratio to echo "
            f"{r.plumbing_qps_window / r.echo_qps_window:.2f}",
            f"zenoh ingest (reliable, CongestionControl.BLOCK, SQLite synchronous={r.synchronous}):",
            f"  sent {r.sent}, stored {r.stored}, lost {r.lost}; published {r.publish_rate:.0f}/s, "
            f"stored {r.ingest_rate:.0f}/s  [{mark[r.ingest_rate >= INGEST_TARGET and r.lost == 0]}, "
            f"target >= {INGEST_TARGET:.0f}/s and none lost]",
            f"  estimates received by the publisher: {r.estimates_received} (estimates are put with DROP)",
        ]
    )


def run(
    *,
    queries: int = 1500,
    window: int = 16,
    observations: int = 30_000,
    repeat: int = 5,
    synchronous: str = "FULL",
) -> dict[str, object]:
    """Measure in a temporary folder, print the report, return every figure (ratios and ``ok`` included)."""
    with tempfile.TemporaryDirectory(prefix="bearloc-bench-") as tmp:
        result = measure(
            Path(tmp),
            queries=queries,
            window=window,
            observations=observations,
            repeat=repeat,
            synchronous=synchronous,
        )
    print(report(result))
    return {
        **asdict(result),
        "ratio_serial": result.ratio_serial,
        "ratio_window": result.ratio_window,
        "ok": result.ok(),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=1500, help="gets per case and round (default 1500)")
    parser.add_argument("--window", type=int, default=16, help="outstanding gets in the windowed test (default 16)")
    parser.add_argument("--observations", type=int, default=30_000, help="observations published (default 30000)")
    parser.add_argument("--repeat", type=int, default=5, help="interleaved timing rounds, best kept (default 5)")
    parser.add_argument("--synchronous", choices=["FULL", "NORMAL"], default="FULL", help="SQLite synchronous")
    parser.add_argument("--json", action="store_true", help="also print the figures as one JSON line")
    args = parser.parse_args(argv)
    figures = run(
        queries=args.queries,
        window=args.window,
        observations=args.observations,
        repeat=args.repeat,
        synchronous=args.synchronous,
    )
    if args.json:
        print(json.dumps(figures))
    return 0 if figures["ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
