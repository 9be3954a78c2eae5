"""Benchmark: two source trees of the service against one bare echo, zenoh localize rounds interleaved.

For a change to the zenoh path, a ratio against the echo measured in separate
runs moves with the host (its speed changes by the hour on a shared VM).  This
runs both services at once (each ``python -m service`` from its own tree, its
own store, trained over REST on the same survey, ``--sites N`` as in
:mod:`bench.service_zenoh`) beside one blocking echo, and times rounds of 1 s in
the order echo, A, B at every window, so each pair of figures shares the host's
state.  It prints, per window, the echo's median rate and each tree's median
rate, its ratio to the echo and its server CPU per query.

``python -m bench.zenoh_ab TREE_A TREE_B [--sites N] [--windows 1,4,16,64] [--rounds 5] [--metric NAME]``
(a tree is a checkout of this repository, e.g. a ``git worktree`` of an older commit).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import zenoh

from bench.service_rest import extra_site_documents
from bench.service_zenoh import (
    ECHO_KEY,
    WARMUP,
    _client_config,
    _cpu_seconds,
    _survey,
    _timed_gets,
    _train_over_rest,
    _wait_answering,
)
from client.local import free_port, stop_process, wait_healthy
from service import wire


@contextmanager
def _process_in(tree: Path, cmd: list[str], env: dict[str, str]) -> Iterator[subprocess.Popen[bytes]]:
    """``cmd`` run from ``tree`` (``python -m service`` then imports that tree's code: the working folder comes
    first on ``sys.path``), stopped on exit."""
    proc = subprocess.Popen(cmd, cwd=tree, env=env)
    try:
        yield proc
    finally:
        stop_process(proc)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("tree_a", type=Path, help="the first checkout (A)")
    parser.add_argument("tree_b", type=Path, help="the second checkout (B)")
    parser.add_argument("--sites", type=int, default=1, help="sites served and queried round robin (default 1)")
    parser.add_argument("--windows", default="1,4,16,64", help="queries in flight, comma-separated")
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds (default 5)")
    parser.add_argument("--metric", default=None, help="the measure every query names (default: none, auto)")
    args = parser.parse_args(argv)
    windows = tuple(int(w) for w in args.windows.split(","))
    documents = extra_site_documents(args.sites)
    extra = [doc["id"] for doc in documents]
    query: dict[str, Any] = {"bearings": _survey(1, seed=1)[0]["bearings"]}
    if args.metric is not None:
        query["metric"] = args.metric
    body = json.dumps(query).encode()
    keys = (wire.localize_key(), *(wire.localize_key(wire.site_prefix(site)) for site in extra))
    work = Path(tempfile.mkdtemp(prefix="bearloc-ab-"))

    def env_for(tree: Path) -> dict[str, str]:
        env = {
            **os.environ,
            "PYTHONPATH": str(tree),
            "BEARLOC_LOG_LEVEL": "warning",
            "BEARLOC_GRAPH__ENABLED": "false",
            "BEARLOC_ZENOH__MULTICAST_SCOUTING": "false",
        }
        if documents:
            env["BEARLOC_SITES"] = json.dumps(documents)
        return env

    with ExitStack() as stack:
        servers: dict[str, tuple[zenoh.Session, tuple[str, ...], Any]] = {}
        echo_port = free_port()
        echo_cmd = [sys.executable, "-m", "bench.zenoh_echo", "--key", ECHO_KEY, "--listen"]
        here = Path(__file__).resolve().parents[1]
        echo = stack.enter_context(_process_in(here, [*echo_cmd, f"tcp/127.0.0.1:{echo_port}"], env_for(here)))
        servers["echo"] = (stack.enter_context(zenoh.open(_client_config(echo_port))), (ECHO_KEY,) * len(keys), echo)
        for name, tree in (("A", args.tree_a.resolve()), ("B", args.tree_b.resolve())):
            http_port, zenoh_port = free_port(), free_port()
            cmd = [sys.executable, "-m", "service", "--port", str(http_port), "--db", str(work / f"{name}.db")]
            cmd += ["--zenoh-listen", f"tcp/127.0.0.1:{zenoh_port}"]
            proc = stack.enter_context(_process_in(tree, cmd, env_for(tree)))
            wait_healthy(f"http://127.0.0.1:{http_port}", proc, 60.0)
            _train_over_rest(f"http://127.0.0.1:{http_port}", ("", *(f"/sites/{site}" for site in extra)))
            servers[name] = (stack.enter_context(zenoh.open(_client_config(zenoh_port))), keys, proc)
        for session, server_keys, proc in servers.values():
            for key in sorted(set(server_keys)):
                _wait_answering(session, key, body, proc)
        rates: dict[tuple[str, int], list[float]] = {(n, w): [] for n in servers for w in windows}
        cpu: dict[tuple[str, int], list[float]] = {(n, w): [] for n in servers for w in windows}
        for _ in range(args.rounds):
            for w in windows:
                for name, (session, server_keys, proc) in servers.items():
                    before = _cpu_seconds(proc.pid)
                    n, elapsed = _timed_gets(session, server_keys, body, 1.0, w)
                    after = _cpu_seconds(proc.pid)
                    rates[(name, w)].append(n / elapsed)
                    if before is not None and after is not None:
                        cpu[(name, w)].append((after - before) / (n + WARMUP) * 1e6)
    print(f"A = {args.tree_a}, B = {args.tree_b}; {args.sites} site(s); median of {args.rounds} interleaved rounds")
    for w in windows:
        echo_rate = statistics.median(rates[("echo", w)])
        line = f"{w:3d} in flight: echo {echo_rate:7.0f}/s"
        for name in ("A", "B"):
            rate = statistics.median(rates[(name, w)])
            per_query = f"{statistics.median(cpu[(name, w)]):.0f} us" if cpu[(name, w)] else "-"
            line += f"   {name} {rate:7.0f}/s ratio {rate / echo_rate:.2f} (CPU per query {per_query})"
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
