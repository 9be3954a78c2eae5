"""The live dashboard: ``GET /`` (a static page, no build step) and its server-sent event streams.

The page lists the sites (``GET /sites``), draws the chosen one's room at its
own aspect ratio, and follows that site's stream, ``GET /events?site=ID`` or
``GET /sites/{site}/events`` (no site: the default one): ``state`` events, each a
JSON document (see :meth:`DashboardHub._build_state`) with the site's id, every
robot's latest estimate (its most probable cells, position, model version), its
latest true position when the service knows it (survey robots send it), the
active model's held-out accuracy per measure, the running accuracy per measure
over the newest labelled observations, and the cells the active model cannot
predict (``coverage.uncovered``).

Where the data comes from, without touching the use cases:

* one :class:`DashboardHub` per site, over that site's engine only, so an
  estimate made by one site's engine can never reach another site's map
  (``Sites.add_listener`` would hand every site's estimates to one function
  that could not tell them apart);
* estimates: ``engine.add_listener`` (the listener only stores the newest
  estimate per robot under a lock; it does no other work on the engine's thread);
* true positions and running accuracy: each refresh reads the labelled
  observations stored since the last one (``store.observation_arrays``) and
  scores them with ``engine.localize`` under every measure, off the event
  loop, at most every :data:`REFRESH_S`; all clients of a site share its hub;
* coverage: the active snapshot's ``classifier.usable_`` (cells with too few
  samples to be predicted), read at each refresh since online updates change it.

In replica mode a replica serves the page and the streams of every site: a
stream of a site another replica owns relays that owner's state documents
(``GET /sites/{site}/dashboard/state``, forwarded like any site route).

Each stream ends after :data:`STREAM_MAX_S` seconds with a ``retry`` hint, and
the browser's ``EventSource`` reconnects at once: uvicorn waits for open
responses before it shuts down, so an endless stream would stall Ctrl-C.
"""

from __future__ import annotations

import asyncio
import json
import math
import threading
import time
from collections import deque
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from anyio import to_thread
from fastapi import APIRouter, Depends, HTTPException, Request, Response
from fastapi.responses import FileResponse, StreamingResponse
from starlette.concurrency import run_in_threadpool

from service import wire
from service.api.deps import get_engine, known_site, site_path
from service.api.forwarding import owner_get
from service.core.errors import BearlocError
from service.engine import Engine
from service.localize import Answer, EstimateFields

router = APIRouter(tags=["dashboard"])

EngineDep = Annotated[Engine, Depends(get_engine)]

STATIC_DIR = Path(__file__).resolve().parent / "static"
#: the only files ``/static/{name}`` serves, with their media types
STATIC_FILES: dict[str, str] = {
    "index.html": "text/html; charset=utf-8",
    "app.js": "text/javascript; charset=utf-8",
    "style.css": "text/css; charset=utf-8",
    "layout.js": "text/javascript; charset=utf-8",
}
#: shortest time between two refreshes of the shared state, seconds
REFRESH_S = 0.25
#: how often a stream checks for a new state, seconds
TICK_S = 0.2
#: a stream ends after this long; EventSource reconnects after ``RETRY_MS``
STREAM_MAX_S = 5.0
RETRY_MS = 500
#: labelled observations the running accuracy is measured over (per measure), and per robot
WINDOW = 300
ROBOT_WINDOW = 100
#: newest labelled observations read and scored per refresh at most (bounds the work after a burst or a restart)
MAX_SCORED = 200
#: most robots a ``state`` event shows (alive ones first, then the most recently seen): robot ids come from
#: clients, and an event carrying every id ever seen would grow without bound and stall every stream
MAX_ROBOTS = 100
#: the most probable cells an estimate shows (``top``): a site may have up to 10,000 cells, and 100 robots' full
#: ``probabilities`` would make every event megabytes; the page shades cells from these
TOP_CELLS = 32


@dataclass
class _RobotView:
    """What the dashboard knows of one robot."""

    estimate: EstimateFields | None = None
    truth: tuple[float, float, int] | None = None
    shown: dict[str, Any] | None = None  # ``estimate`` as a state event shows it (:func:`_compact`)
    shown_of: EstimateFields | None = None  # the estimate ``shown`` was made from
    hits: deque[bool] = field(default_factory=lambda: deque(maxlen=ROBOT_WINDOW))


class DashboardHub:
    """State shared by every dashboard stream of one site (one engine).

    Thread safety: :meth:`on_event` runs on whatever thread the engine emits
    from; :meth:`refresh` runs in the thread pool; both hold ``_lock`` while
    they touch the views, and :meth:`encoded` reads under it.
    """

    def __init__(self, engine: Engine) -> None:
        self.engine = engine  # the one engine this hub listens to and reads (a site's, never another's)
        self._lock = threading.Lock()
        self._refresh_lock = threading.Lock()
        self._robots: dict[str, _RobotView] = {}
        self._running: dict[str, deque[bool]] = {m: deque(maxlen=WINDOW) for m in wire.ALL_MEASURES}
        self._model: wire.ModelInfo | None = None
        self._after_id = 0
        self._scored_version: int | None = None
        self._last_refresh = 0.0
        self._coverage: dict[str, Any] | None = None
        self._coverage_of: object = None  # the snapshot ``_coverage`` was read from
        self.version = 0
        self._encoded = ""  # the newest state document as JSON, for the streams
        engine.add_listener(self.on_event)

    def on_event(self, kind: str, message: object) -> None:
        """Engine listener: keep the newest estimate per robot, and the newest model."""
        with self._lock:
            if kind == "estimate" and isinstance(message, dict) and message.get("robot_id") is not None:
                self._robots.setdefault(message["robot_id"], _RobotView()).estimate = message  # type: ignore[assignment]
            elif kind == "model" and isinstance(message, wire.ModelInfo):
                self._model = message

    def refresh(self) -> None:
        """Bring the shared state up to date (blocking: store reads, localization); at most every REFRESH_S."""
        with self._refresh_lock:
            now = time.monotonic()
            if now - self._last_refresh < REFRESH_S:
                return
            self._last_refresh = now
            models = self.engine.list_models()
            active = next((m for m in models.models if m.active), None)
            robots = self.engine.robots()
            self._score_new_observations()
            self._compact_estimates()
            coverage = self._read_coverage()
            shown = _newest_robots(robots.robots, MAX_ROBOTS)
            with self._lock:
                self._model = active
                self._coverage = coverage
                self._robots = {r.robot_id: self._robots.get(r.robot_id) or _RobotView() for r in shown}
                self._encoded = json.dumps(self._build_state(robots), allow_nan=False)  # once per version, off the loop
                self.version += 1

    def _compact_estimates(self) -> None:
        """Each robot's newest estimate as an event shows it, made once per estimate and outside ``_lock`` (it is
        O(cells) per robot; the engine's listener must not wait on it)."""
        with self._lock:
            pending = [(v, v.estimate) for v in self._robots.values() if v.estimate is not v.shown_of]
        for view, est in pending:
            view.shown, view.shown_of = (None if est is None else _compact(est)), est

    def _read_coverage(self) -> dict[str, Any] | None:
        """The active snapshot's uncovered cells (``usable_`` False: too few samples to be predicted), 1-based.

        Read from the snapshot rather than the stored version's summary: online
        updates publish new snapshots (more cells usable) without a new version.
        ``None`` before any model is active.  Recomputed only when the snapshot changes.
        """
        snap = self.engine.snapshot
        if snap is None:
            return None
        if snap is self._coverage_of and self._coverage is not None:
            return self._coverage
        usable = snap.classifier.usable_
        uncovered = [int(i) + 1 for i in range(len(usable)) if not usable[i]]
        self._coverage_of = snap
        return {"n_cells": len(usable), "uncovered": uncovered, "model_version": snap.version}

    def _score_new_observations(self) -> None:
        """Truths from the labelled observations stored since the last refresh; score them under every measure."""
        n_landmarks = len(self.engine.site.landmarks)
        arrays = self.engine.store.observation_arrays(
            n_landmarks, after_id=self._after_id, labelled=True, newest=MAX_SCORED
        )  # only the newest rows: the first refresh after a restart must not read the whole history
        if len(arrays) == 0:
            return
        self._after_id = int(arrays.ids[-1])
        with self._lock:
            for i, robot_id in enumerate(arrays.robot_ids):
                x, y = arrays.positions[i]
                if not math.isnan(x):
                    self._robots.setdefault(robot_id, _RobotView()).truth = (float(x), float(y), int(arrays.cells[i]))
        if not self.engine.ready:
            return
        queries = []
        rows = range(len(arrays))
        for i in rows:
            bearings = [None if math.isnan(v) else float(v) for v in arrays.X[i]]
            if all(b is None for b in bearings):
                continue
            frame = "robot" if arrays.robot[i] else "world"
            queries += [
                wire.LocalizeQuery(bearings=bearings, metric=m, frame=frame)  # type: ignore[arg-type]
                for m in (*wire.ALL_MEASURES, "auto")
            ]
        if not queries:
            return
        try:
            estimates = self.engine.localize(queries)
        except BearlocError:
            return  # the model went away or cannot score yet: no running accuracy this time
        k = len(wire.ALL_MEASURES) + 1
        with self._lock:
            for j, i in enumerate(i for i in rows if any(not math.isnan(v) for v in arrays.X[i])):
                truth = int(arrays.cells[i])
                group = estimates[j * k : (j + 1) * k]
                for measure, est in zip(wire.ALL_MEASURES, group, strict=False):
                    self._running[measure].append(_cell(est) == truth)
                auto = group[-1]
                self._robots.setdefault(arrays.robot_ids[i], _RobotView()).hits.append(_cell(auto) == truth)

    def _build_state(self, robots: wire.RobotList) -> dict[str, Any]:
        """The document a ``state`` event carries (caller holds ``_lock``)."""
        info = {r.robot_id: r for r in robots.robots}
        out_robots = []
        for robot_id in sorted(self._robots):
            view = self._robots[robot_id]
            r = info.get(robot_id)
            out_robots.append(
                {
                    "robot_id": robot_id,
                    "alive": bool(r.alive) if r else False,
                    "n_observations": r.n_observations if r else 0,
                    "truth": None
                    if view.truth is None
                    else {"x": view.truth[0], "y": view.truth[1], "cell": view.truth[2]},
                    "estimate": view.shown,
                    "running": _share(view.hits),
                }
            )
        model = self._model
        return {
            "site": self.engine.site.id,
            "time": time.time(),
            "model": None if model is None else model.model_dump(),
            "coverage": self._coverage,
            "n_observations": sum(r.n_observations for r in robots.robots),
            "n_robots": len(robots.robots),
            "robots": out_robots,
            "running": {m: _share(h) for m, h in self._running.items()},
        }

    def encoded(self) -> tuple[int, str]:
        """``(version, the document as JSON)``: encoded once per version for every stream ("" before the first)."""
        with self._lock:
            return self.version, self._encoded


def _compact(est: EstimateFields) -> dict[str, Any]:
    """An estimate as a state event shows it: every field but ``probabilities`` and ``neuron_probabilities``, plus
    ``top``, the :data:`TOP_CELLS` most probable cells as ``[cell, P]`` pairs, most probable first, zeros left out
    (``None`` for a model without cells)."""
    out: dict[str, Any] = {k: v for k, v in est.items() if k not in ("probabilities", "neuron_probabilities")}
    probs = est["probabilities"]
    if probs is None:
        out["top"] = None
        return out
    p = np.asarray(probs, dtype=np.float64)
    best = np.argsort(-p, kind="stable")[:TOP_CELLS]  # most probable first; of equal ones the lower cell
    out["top"] = [[int(i) + 1, float(p[i])] for i in best if p[i] > 0]
    return out


def _cell(answer: Answer) -> int | None:
    """The most probable cell of an answer (``None`` for a refusal)."""
    return None if isinstance(answer, BearlocError) else answer["cell"]


def _share(hits: deque[bool]) -> dict[str, float | int | None]:
    """``{"n": len, "accuracy": share of True}`` (accuracy ``None`` when empty)."""
    n = len(hits)
    return {"n": n, "accuracy": (sum(hits) / n) if n else None}


_HUBS_LOCK = threading.Lock()


def hub_for(request: Request, engine: Engine) -> DashboardHub:
    """The hub of ``engine``'s site, created (and registered as that engine's listener) on first use.

    The app keeps one hub per site id (``app.state.dashboard_hubs``).  A site
    deleted and added again has a new engine, so a hub over another engine is
    replaced; hubs of sites no longer served are dropped, so there are never
    more hubs than sites.
    """
    state = request.app.state
    site_id = engine.site.id
    with _HUBS_LOCK:
        hubs: dict[str, DashboardHub] | None = getattr(state, "dashboard_hubs", None)
        if hubs is None:
            hubs = state.dashboard_hubs = {}
        hub = hubs.get(site_id)
        if hub is None or hub.engine is not engine:
            served = set(request.app.state.runtime.sites.ids())
            for gone in [k for k in hubs if k not in served]:
                del hubs[gone]
            hub = hubs[site_id] = DashboardHub(engine)
    return hub


@router.get("/", include_in_schema=False)
def index() -> FileResponse:
    """The dashboard page."""
    return FileResponse(STATIC_DIR / "index.html", media_type=STATIC_FILES["index.html"])


@router.get("/static/{name}", include_in_schema=False)
def static(name: str) -> FileResponse:
    """One of the dashboard's own files (:data:`STATIC_FILES`); nothing else is served from disk."""
    media_type = STATIC_FILES.get(name)
    if media_type is None:
        raise HTTPException(status_code=404, detail=f"no static file {name!r}")
    return FileResponse(STATIC_DIR / name, media_type=media_type, headers={"Cache-Control": "no-cache"})


@router.get(
    "/events",
    summary="Live dashboard state of one site as server-sent events (event: state, data: JSON); ?site=ID",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}}, 404: {"description": "no such site"}},
)
async def events(request: Request) -> Response:
    """The ``state`` events of ``?site=ID`` (else the default site) while something changes; ends after STREAM_MAX_S
    (EventSource reconnects).  404 naming an unknown site (an id no site can have included, as in a path).

    ``site`` is read from the query string by hand, not declared: the stream runs for seconds, and a declared
    parameter would have the REST fuzzer open one stream per malformed query string it makes up.
    ``/sites/{site}/events`` is the same stream with a declared (path) parameter.
    """
    return _site_stream(request, request.query_params.get("site"))


@router.get(
    "/sites/{site}/events",
    dependencies=[Depends(site_path)],
    summary="Live dashboard state of one site as server-sent events (the same stream as /events?site=ID)",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}}, 404: {"description": "no such site"}},
)
async def site_events(request: Request, site: Annotated[str, Depends(known_site)]) -> Response:
    """The ``state`` events of ``{site}``: :func:`events` with the site in the path."""
    return _site_stream(request, site)


@router.get(
    "/sites/{site}/dashboard/state",
    dependencies=[Depends(site_path)],
    summary="The site's current dashboard state document (what a state event carries), as JSON",
    responses={404: {"description": "no such site"}},
)
async def site_state(request: Request, engine: EngineDep) -> Response:
    """The newest ``state`` document of ``{site}`` (refreshed first).  In replica mode a replica that does not own
    the site forwards this to the owner, and relays these documents as its own event stream."""
    return Response(content=await _refreshed(hub_for(request, engine)) or "null", media_type="application/json")


async def _refreshed(hub: DashboardHub) -> str:
    """The hub's newest state document, refreshed first (off the event loop)."""
    await run_in_threadpool(hub.refresh)
    return hub.encoded()[1]


def _site_stream(request: Request, site: str | None) -> StreamingResponse:
    """The event stream of ``site`` (``None``: the default site): from its hub where this process serves it, else
    (replica mode) the owner's state documents relayed through :func:`owner_get`, polled every TICK_S."""
    runtime = request.app.state.runtime
    sites, cluster = runtime.sites, runtime.cluster
    site_id = runtime.settings.default_site if site is None else site
    if cluster is not None and not sites.owns(site_id) and sites.document(site_id) is not None:
        path = f"/sites/{site_id}/dashboard/state"

        async def relayed() -> str:
            answer = await to_thread.run_sync(owner_get, cluster, site_id, path)
            return answer[1].decode() if answer is not None and answer[0] == 200 else ""

        return _stream(request, relayed)
    return _stream(request, partial(_refreshed, hub_for(request, sites.get(site))))


def _stream(request: Request, state: Callable[[], Awaitable[str]]) -> StreamingResponse:
    """An event stream: a ``retry`` hint, then each new state document ``state()`` gives (``""``: none now), for at
    most STREAM_MAX_S.  A document is new when its text differs from the last one sent (each carries its time)."""

    async def stream() -> AsyncIterator[str]:
        yield f"retry: {RETRY_MS}\n\n"
        sent = ""
        ends = time.monotonic() + STREAM_MAX_S
        while time.monotonic() < ends:
            if await request.is_disconnected():
                return
            text = await state()
            if text and text != sent:
                sent = text
                yield f"event: state\ndata: {text}\n\n"
            await asyncio.sleep(TICK_S)

    return StreamingResponse(
        stream(), media_type="text/event-stream", headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"}
    )


def _newest_robots(robots: Sequence[wire.RobotInfo], limit: int) -> list[wire.RobotInfo]:
    """At most ``limit`` of ``robots``: the alive ones first, then the most recently seen."""
    ranked = sorted(robots, key=lambda r: (not r.alive, -(r.last_seen or 0.0), r.robot_id))
    return ranked[:limit]
