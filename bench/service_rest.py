"""REST benchmark: ``POST /localize`` of the real service against a bare FastAPI route, same run, same serving.

Both servers are uvicorn subprocesses on loopback with the same options
(``access_log`` off, default event loop and HTTP parser); the bare one answers a
constant JSON document from ``POST /localize`` without looking at the body.  A
closed-loop client (``connections`` threads, each with its own keep-alive
``httpx.Client``, each sending the next request as soon as the last one is
answered) sends a bounded number of identical single-vector queries.  The
target is a service throughput of at least 70 % of the bare baseline.

Load generator: ``wrk`` (Debian's package; ``.ci/system-deps`` installs it)
when it is on the PATH, otherwise the Python client above.  The Python client
cannot saturate a uvicorn worker on this 2-core machine (it tops out near
1,300 requests/s for both servers), so its ratio mostly measures the client;
``wrk`` (one thread, ``connections`` keep-alive connections, a fixed duration)
drives both servers to their limit and is the figure to quote.

With ``--sites N`` (default 1: the paper site alone, as above) the service
serves N sites: ``paper`` and N-1 copies of its document (``site-2`` ...,
given in ``BEARLOC_SITES``), each its own store file trained on its own survey
before the service starts; the queries go round robin over ``/localize`` (the
default site, paper) and each ``/sites/site-k/localize``.  The bare baseline is
the same route as ever; its load generator rotates over as many (identical)
paths, so both sides cost the client the same.

Run alone: ``.venv/bin/python bench/service_rest.py`` (or via ``bench/service.py``).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

from client.local import free_port, stop_process, wait_healthy

REPO = Path(__file__).resolve().parents[1]
TARGET_RATIO = 0.70


@dataclass(frozen=True)
class Result:
    """Throughput and latency of one closed-loop run."""

    name: str
    requests: int
    seconds: float
    p50_ms: float
    p99_ms: float

    @property
    def rps(self) -> float:
        """Requests answered per second."""
        return self.requests / self.seconds


def serve_bare(port: int) -> None:
    """The baseline: a bare FastAPI app whose ``POST /localize`` returns a constant (uvicorn, same options)."""
    import uvicorn
    from fastapi import FastAPI

    app = FastAPI()
    constant = {"cell": 8, "model_version": 1}

    @app.post("/localize")
    async def localize() -> dict[str, int]:
        return constant

    @app.get("/healthz")
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    uvicorn.run(app, host="127.0.0.1", port=port, log_level="warning", access_log=False, lifespan="on")


def prepare_store(db: Path) -> None:
    """A store with a survey of the paper world and an active trained model (cells only: graph off)."""
    from service import wire
    from service.core.world import paper_world
    from service.engine import Engine
    from service.settings import Settings
    from service.store import Store
    from sim_robot.survey import survey_observations

    settings = Settings(store={"path": db}, zenoh={"enabled": False}, graph={"enabled": False})  # type: ignore[arg-type]
    store = Store(db)
    engine = Engine(store, settings)
    engine.start()
    try:
        engine.observe_many(survey_observations(paper_world(), 40, noise_rad=0.02, seed=0, robot_id="survey"))
        engine.train(wire.TrainRequest())
    finally:
        engine.close()
        store.close()


def extra_site_documents(sites: int) -> list[dict[str, Any]]:
    """The documents of the N-1 sites served besides ``paper`` with ``--sites N``: the paper room under the ids
    ``site-2`` ... ``site-N`` (the same landmarks, so one query body fits every site)."""
    if sites <= 1:
        return []
    from service.core.site import paper_site

    doc = paper_site().to_document()
    return [{**doc, "id": f"site-{k}"} for k in range(2, sites + 1)]


def prepare_extra_sites(db: Path, documents: list[dict[str, Any]]) -> None:
    """Register ``documents`` in the store at ``db`` and train each of those sites on its own survey (seed = its
    position), as :func:`prepare_store` trains paper; the service then finds them in the registry."""
    from service import wire
    from service.settings import Settings
    from service.sites import Sites
    from service.telemetry import Telemetry
    from sim_robot.survey import survey_observations

    entries: list[str | dict[str, Any]] = list(documents)
    settings = Settings(
        store={"path": db},  # type: ignore[arg-type]
        zenoh={"enabled": False},  # type: ignore[arg-type]
        graph={"enabled": False},  # type: ignore[arg-type]
        sites=entries,
    )
    sites = Sites(settings, Telemetry())
    try:
        sites.start()
        for k, doc in enumerate(documents, start=1):
            engine = sites.get(doc["id"])
            engine.observe_many(survey_observations(engine.world, 40, noise_rad=0.02, seed=k, robot_id="survey"))
            engine.train(wire.TrainRequest())
    finally:
        sites.close()


def localize_paths(documents: list[dict[str, Any]]) -> list[str]:
    """The routes the queries go to, round robin: the default site's ``/localize``, then each extra site's."""
    return ["/localize", *(f"/sites/{doc['id']}/localize" for doc in documents)]


def _start(cmd: list[str], port: int, env: dict[str, str]) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen(cmd, cwd=REPO, env=env)
    wait_healthy(f"http://127.0.0.1:{port}", proc)
    return proc


def closed_loop(
    name: str,
    url: str,
    body: dict[str, Any],
    *,
    connections: int,
    requests: int,
    warmup: int,
    paths: tuple[str, ...] = ("/localize",),
) -> Result:
    """``connections`` threads each send ``requests // connections`` requests back to back (to each of ``paths`` in
    turn); latency per request."""
    per = max(1, requests // connections)
    latencies: list[list[float]] = [[] for _ in range(connections)]
    errors: list[str] = []
    barrier = threading.Barrier(connections + 1)

    def worker(k: int) -> None:
        with httpx.Client(base_url=url, timeout=30.0) as c:
            for i in range(max(1, warmup // connections)):
                c.post(paths[i % len(paths)], json=body)
            barrier.wait()
            out = latencies[k]
            for i in range(per):
                path = paths[(k + i) % len(paths)]
                t0 = time.perf_counter()
                r = c.post(path, json=body)
                out.append(time.perf_counter() - t0)
                if r.status_code != 200:
                    errors.append(f"{r.status_code}: {r.text[:200]}")

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(connections)]
    for t in threads:
        t.start()
    barrier.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    seconds = time.perf_counter() - t0
    if errors:
        raise RuntimeError(f"{name}: {len(errors)} failed requests, first: {errors[0]}")
    flat = sorted(x for xs in latencies for x in xs)
    p99 = flat[min(len(flat) - 1, int(0.99 * len(flat)))]
    return Result(name, len(flat), seconds, statistics.median(flat) * 1e3, p99 * 1e3)


_WRK_UNITS = {"us": 1e-3, "ms": 1.0, "s": 1e3}


def _wrk_ms(text: str, label: str) -> float:
    """A latency percentile line of ``wrk --latency`` (e.g. ``     50%  694.00us``) in milliseconds."""
    m = re.search(rf"^\s*{re.escape(label)}\s+([0-9.]+)(us|ms|s)\s*$", text, re.M)
    if m is None:
        raise RuntimeError(f"wrk printed no {label} latency:\n{text}")
    return float(m.group(1)) * _WRK_UNITS[m.group(2)]


def wrk_loop(
    name: str, url: str, body: dict[str, Any], *, connections: int, seconds: float, paths: tuple[str, ...] = ()
) -> Result:
    """``wrk`` posts ``body`` to ``/localize`` over ``connections`` keep-alive connections for ``seconds``; with
    ``paths``, to each of them in turn (a Lua ``request`` function builds every request)."""
    with tempfile.NamedTemporaryFile("w", suffix=".lua", delete=False) as lua:
        lua.write(f'wrk.method = "POST"\nwrk.body = {json.dumps(json.dumps(body))}\n')
        lua.write('wrk.headers["Content-Type"] = "application/json"\n')
        if paths:
            table = ", ".join(json.dumps(p) for p in paths)
            lua.write(f"local paths = {{{table}}}\nlocal i = 0\n")
            lua.write("request = function()\n  i = i % #paths + 1\n")
            lua.write("  return wrk.format(nil, paths[i])\nend\n")
    try:
        cmd = ["wrk", "-t1", f"-c{connections}", f"-d{seconds:g}s", "--latency", "-s", lua.name, url + "/localize"]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True, timeout=seconds + 60).stdout
    finally:
        os.unlink(lua.name)
    if re.search(r"Non-2xx or 3xx responses|Socket errors", out):
        raise RuntimeError(f"{name}: wrk saw failed requests:\n{out}")
    m = re.search(r"^\s*(\d+) requests in ([0-9.]+)(us|ms|s)", out, re.M)
    if m is None:
        raise RuntimeError(f"wrk printed no request count:\n{out}")
    elapsed = float(m.group(2)) * _WRK_UNITS[m.group(3)] / 1e3
    return Result(name, int(m.group(1)), elapsed, _wrk_ms(out, "50%"), _wrk_ms(out, "99%"))


def run(
    *,
    connections: int = 4,
    requests: int = 4000,
    warmup: int = 400,
    rounds: int = 2,
    seconds: float = 8.0,
    sites: int = 1,
    metric: str = "auto",
) -> dict[str, Any]:
    """Benchmark both servers (alternating ``rounds`` times) and print the ratio; returns the figures.

    Every query names ``metric`` (``auto``, as before, is the trained model's best held-out measure: the output
    says which one answered; name ``geometric`` or ``mahalanobis`` to time one measure against the same bare route).

    With ``wrk`` installed each round lasts ``seconds`` per server over
    ``connections * 2`` connections; otherwise each round is ``requests``
    requests from the Python client.  ``sites`` > 1: the service serves that
    many trained sites and the queries go round robin over their routes (see
    the module docs).
    """
    if sites < 1:
        raise ValueError(f"sites must be at least 1, got {sites}")
    documents = extra_site_documents(sites)
    use_wrk = shutil.which("wrk") is not None
    from service.core.world import paper_world

    query = {"bearings": list(map(float, paper_world().bearings((1.3, 2.7)))), "metric": metric}
    env = {**os.environ, "PYTHONPATH": str(REPO), "BEARLOC_LOG_LEVEL": "warning", "BEARLOC_ZENOH__ENABLED": "false"}
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "bench.db"
        prepare_store(db)
        if documents:
            prepare_extra_sites(db, documents)
            env["BEARLOC_SITES"] = json.dumps(documents)
        # one path each (the default) keeps the single-site run exactly as before; else the same number of paths
        svc_paths = tuple(localize_paths(documents)) if documents else ()
        bare_paths = ("/localize",) * len(svc_paths)
        bare_port, svc_port = free_port(), free_port()
        bare = _start([sys.executable, __file__, "--serve-bare", str(bare_port)], bare_port, env)
        svc = _start(
            [sys.executable, "-m", "service", "--port", str(svc_port), "--db", str(db), "--no-zenoh"], svc_port, env
        )
        try:
            results: dict[str, list[Result]] = {"bare": [], "service": []}
            with httpx.Client(base_url=f"http://127.0.0.1:{svc_port}", timeout=30.0) as c:  # the measure auto is
                first = c.post(svc_paths[0] if svc_paths else "/localize", json=query)
                first.raise_for_status()
                answered = first.json()["metric"]
            if documents:  # every site answers before timing starts
                with httpx.Client(base_url=f"http://127.0.0.1:{svc_port}", timeout=30.0) as c:
                    for path in svc_paths:
                        c.post(path, json=query).raise_for_status()
            for _ in range(rounds):
                for name, port, paths in (("bare", bare_port, bare_paths), ("service", svc_port, svc_paths)):
                    url = f"http://127.0.0.1:{port}"
                    if use_wrk:
                        results[name].append(
                            wrk_loop(name, url, query, connections=2 * connections, seconds=seconds, paths=paths)
                        )
                    else:
                        results[name].append(
                            closed_loop(
                                name,
                                url,
                                query,
                                connections=connections,
                                requests=requests,
                                warmup=warmup,
                                paths=paths or ("/localize",),
                            )
                        )
        finally:
            stop_process(bare)
            stop_process(svc)
    best = {name: max(rs, key=lambda r: r.rps) for name, rs in results.items()}
    ratio = best["service"].rps / best["bare"].rps
    if documents:
        print(f"{sites} sites, each trained; the service's queries round robin over {', '.join(svc_paths)}")
    print(f"query metric {metric!r} (answered with {answered})")
    if use_wrk:
        shape = f"{2 * connections} connections, {seconds:g} s x {rounds} rounds"
        print(f"REST POST /localize, wrk, {shape} (best round shown)")
    else:
        print(
            f"REST POST /localize, Python client (wrk not installed: the ratio is client-bound), "
            f"{connections} connections, {requests} requests x {rounds} rounds (best round shown)"
        )
    for r in best.values():
        print(f"  {r.name:8s} {r.rps:8.0f} req/s   p50 {r.p50_ms:6.2f} ms   p99 {r.p99_ms:6.2f} ms")
    verdict = "OK" if ratio >= TARGET_RATIO else "BELOW TARGET"
    print(f"  ratio service/bare = {ratio:.2f} (target >= {TARGET_RATIO:.2f}): {verdict}")
    return {
        "ratio": ratio,
        "load_generator": "wrk" if use_wrk else "python",
        "target": TARGET_RATIO,
        "sites": sites,
        "metric": metric,
        "answered_with": answered,
        **{f"{n}_{k}": getattr(r, k) for n, r in best.items() for k in ("rps", "p50_ms", "p99_ms")},
    }


def main(argv: list[str] | None = None) -> int:
    """Command line: run the benchmark, or (internally) serve the bare baseline."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--serve-bare", type=int, metavar="PORT", help=argparse.SUPPRESS)
    p.add_argument("--connections", type=int, default=4)
    p.add_argument("--requests", type=int, default=4000)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--seconds", type=float, default=8.0, help="duration of one wrk round per server")
    p.add_argument("--sites", type=int, default=1, help="sites served and queried round robin (default 1: paper)")
    p.add_argument(
        "--metric",
        default="auto",
        help="the measure the query names: auto (default, as before), euclidean, naive_bayes, mahalanobis, geometric",
    )
    args = p.parse_args(argv)
    if args.serve_bare:
        serve_bare(args.serve_bare)
        return 0
    run(
        connections=args.connections,
        requests=args.requests,
        rounds=args.rounds,
        seconds=args.seconds,
        sites=args.sites,
        metric=args.metric,
    )
    return 0


if __name__ == "__main__":
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))
    raise SystemExit(main())
