"""Benchmark: a REST localize forwarded by a replica that does not own the site, against the owner's own answer.

Two replicas (``python -m service`` with ``cluster.replica_id`` a and b) on one
throwaway PostgreSQL cluster, zenoh clients of a router-mode session in its own
process (:mod:`bench.zenoh_router`), serving the paper room under ``--sites``
ids, each site trained over REST.  For a site owned by one replica, one query at
a time (``POST /sites/{site}/localize``, keep-alive connections) goes to the
owner and to the other replica in alternating rounds; the other replica forwards
it over zenoh (``get P/sites/{site}/rest``).  It prints each one's latency
p50/p99 and the difference of the p50s; issue 24's target: at most 2 ms more at
p50 than the owner's.

``python -m bench.forwarding [--sites 2] [--queries 2000] [--rounds 5] [--json]``
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from bench.fleet import _deployment  # noqa: E402
from bench.fleet_store import postgres_counter  # noqa: E402
from bench.service_rest import extra_site_documents  # noqa: E402
from bench.service_zenoh import _process, _survey, _train_over_rest  # noqa: E402
from client.local import free_port  # noqa: E402
from tests.pg_cluster import Cluster, find_bindir  # noqa: E402

TARGET_MS = 2.0


def _timed(client: httpx.Client, path: str, body: bytes, n: int) -> list[float]:
    """``n`` sequential POSTs of ``body`` to ``path``, each one's latency in ms (every answer must be 200)."""
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        r = client.post(path, content=body, headers={"content-type": "application/json"})
        out.append(1e3 * (time.perf_counter() - t0))
        if r.status_code != 200:
            raise RuntimeError(f"{path}: {r.status_code} {r.text[:200]}")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--sites", type=int, default=2, help="sites (the paper room under as many ids; default 2)")
    parser.add_argument("--queries", type=int, default=2000, help="queries per replica per round")
    parser.add_argument("--rounds", type=int, default=5, help="rounds, owner and forwarder alternating")
    parser.add_argument("--json", action="store_true", help="also print the figures as one JSON line")
    args = parser.parse_args(argv)
    bindir = find_bindir()
    if bindir is None:
        raise SystemExit("PostgreSQL server binaries not found under /usr/lib/postgresql/*/bin")
    documents = extra_site_documents(max(args.sites, 2))
    body = json.dumps({"bearings": _survey(1, seed=1)[0]["bearings"], "metric": "mahalanobis"}).encode()
    with tempfile.TemporaryDirectory(prefix="bearloc-forwarding-") as tmp, ExitStack() as stack:
        router_port = free_port()
        router = [sys.executable, "-m", "bench.zenoh_router", "--listen", f"tcp/127.0.0.1:{router_port}"]
        stack.enter_context(_process(router, dict(os.environ, PYTHONPATH=str(REPO))))
        cluster = Cluster(bindir)
        stack.callback(cluster.destroy)
        cluster.start()
        url = cluster.url()
        replicas = [{"BEARLOC_STORE__URL": url, "BEARLOC_CLUSTER__REPLICA_ID": rid} for rid in ("a", "b")]
        count = postgres_counter(url, [doc["id"] for doc in documents])
        with _deployment(replicas, documents, router_port, Path(tmp), count) as dep:
            _train_over_rest(dep.urls[0], ("", *(f"/sites/{doc['id']}" for doc in documents)))
            listed = httpx.get(f"{dep.urls[0]}/sites", timeout=5.0).json()["sites"]
            owner_of = {s["id"]: s["owner"] for s in listed}
            site = next(s for s in ("paper", *(doc["id"] for doc in documents)) if owner_of.get(s) == "a")
            path = f"/sites/{site}/localize"
            owner, forwarder = (stack.enter_context(httpx.Client(base_url=u, timeout=30.0)) for u in dep.urls)
            for client in (owner, forwarder):
                _timed(client, path, body, 200)  # warm-up
            direct: list[float] = []
            forwarded: list[float] = []
            for _ in range(args.rounds):
                direct += _timed(owner, path, body, args.queries)
                forwarded += _timed(forwarder, path, body, args.queries)
            same = owner.post(path, content=body).content == forwarder.post(path, content=body).content
    d50, d99 = np.percentile(direct, [50, 99])
    f50, f99 = np.percentile(forwarded, [50, 99])
    print(f"site {site} (owner a); {args.rounds} rounds of {args.queries} sequential queries on each replica")
    print(f"  owner      p50 {d50:6.2f} ms  p99 {d99:6.2f} ms")
    print(f"  forwarded  p50 {f50:6.2f} ms  p99 {f99:6.2f} ms  (answer byte-identical: {same})")
    extra = f50 - d50
    ok = extra <= TARGET_MS and same
    print(f"  forwarding costs {extra:.2f} ms at p50 (target <= {TARGET_MS:.0f} ms): {'OK' if ok else 'NOT MET'}")
    if args.json:
        figures = {"owner_p50_ms": d50, "owner_p99_ms": d99, "forwarded_p50_ms": f50, "forwarded_p99_ms": f99}
        print(json.dumps({k: round(float(v), 3) for k, v in figures.items()} | {"identical": same}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
