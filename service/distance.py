"""Geodesic distance answers: the shortest path between two bearing vectors on a snapshot's graph part."""

from __future__ import annotations

import numpy as np

from service import wire
from service.core.errors import NotReadyError
from service.localize import wrong_length
from service.snapshot import Snapshot


def geodesic_distance(snap: Snapshot | None, q: wire.DistanceQuery, *, min_observations: int) -> wire.DistanceAnswer:
    """The distance from ``q.a`` to ``q.b`` along the graph of ``snap`` (the active model), with the path's vertices.

    NotReadyError (409) when there is no model or it has no graph part (``min_observations`` is the
    setting the hint names; when training recorded why the part is missing -- e.g. no robot's observations
    were a walk -- the message says so) or the graph does not connect the two vectors; 422 for a
    vector whose length is not the world's.
    """
    if snap is None or snap.graph is None:
        why = _missing_graph_reason(snap)
        if why:
            raise NotReadyError(f"no geodesic graph: the active model has no graph part: {why}")
        raise NotReadyError(
            "no geodesic graph model yet: the active model has no graph part; store unlabelled observations "
            f"(at least graph.min_observations={min_observations}) and POST /models/train"
        )
    a, b = q.radians()
    n = snap.world.n_landmarks
    for name, x in (("a", a), ("b", b)):
        if x.shape[0] != n:
            raise wrong_length(n, x.shape[0], name)
    path = snap.graph.distance(a, b)
    if not np.isfinite(path.distance):
        raise NotReadyError("the graph does not connect these two bearing vectors", field="b")
    vertices = []
    for k, vid in enumerate(path.vertex_ids):
        p = path.positions[k]
        pos = wire.Position(x=float(p[0]), y=float(p[1])) if np.all(np.isfinite(p)) else None
        bearings = [None if np.isnan(v) else float(v) for v in path.bearings[k]]
        vertices.append(wire.PathVertex(id=int(vid), bearings=bearings, position=pos))
    return wire.DistanceAnswer(
        distance=float(path.distance),
        unit="m" if path.unit == "m" else "steps",
        path=vertices,
        model_version=snap.version,
    )


def _missing_graph_reason(snap: Snapshot | None) -> str | None:
    """Why training left the graph part out of ``snap`` (its report's ``graph`` note), if it said."""
    if snap is None:
        return None
    report = snap.meta.get("report")
    note = report.get("graph") if isinstance(report, dict) else None
    return note if isinstance(note, str) and note else None
