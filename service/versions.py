"""Model versions: stored snapshots, their metadata, reports and SOM summaries, read from the store.

A version is a trained :class:`~service.snapshot.Snapshot` stored as npz bytes
plus its JSON metadata; activation is recorded by the store.  This module reads
and describes them; which one queries read is the engine's concern.
"""

from __future__ import annotations

from typing import Any

from service import wire
from service.core.errors import InvalidInputError, NotFoundError
from service.core.world import World
from service.snapshot import Snapshot
from service.store import Store
from service.training import warm_graph


def model_info(version: int, meta: dict[str, Any], *, active: bool) -> wire.ModelInfo:
    """The summary of a version (``GET /models`` items, ``model`` events)."""
    return wire.ModelInfo(
        version=version,
        created=float(meta.get("created", 0.0)),
        active=active,
        parts=list(meta.get("parts", [])),
        n_observations=int(meta.get("n_observations", 0)),
        accuracy=dict(meta.get("accuracy", {})),
        uncovered=[int(c) for c in meta.get("uncovered", [])],
        coverage=_coverage(meta),
        accuracy_robot=dict(meta.get("accuracy_robot", {})),
    )


def _coverage(meta: dict[str, Any]) -> float | None:
    """The stored ``coverage`` (0..1), or ``None`` for a version trained before it was recorded."""
    value = meta.get("coverage")
    return None if value is None else float(value)


def train_answer(version: int, meta: dict[str, Any], parts: list[str], *, active: bool) -> wire.TrainAnswer:
    """The answer to a training run that stored ``version`` (its metadata ``meta``, its ``parts``)."""
    return wire.TrainAnswer(
        version=version,
        parts=parts,
        n_observations=int(meta["n_observations"]),
        accuracy=meta["accuracy"],
        active=active,
        uncovered=[int(c) for c in meta.get("uncovered", [])],
        coverage=_coverage(meta),
        notes=dict(meta.get("notes", {})),
        accuracy_robot=dict(meta.get("accuracy_robot", {})),
        geometric=meta.get("report", {}).get("geometric"),
    )


class Versions:
    """The stored versions of ``world``'s models."""

    def __init__(self, store: Store, world: World) -> None:
        self.store = store
        self.world = world

    def add(self, snap: Snapshot, *, activate: bool) -> int:
        """Store ``snap`` as a new version (active when ``activate``) in one transaction; its number."""
        return self.store.add_model(snap.to_npz_bytes(), snap.meta, activate=activate)

    def load(self, version: int) -> Snapshot:
        """The snapshot of ``version``, its graph's distances computed; NotFoundError (404) when there is none,
        InvalidInputError (422) when it was trained for another world."""
        snap = Snapshot.from_npz_bytes(self.store.model_blob(version), version=version)
        if snap.world.n_landmarks != self.world.n_landmarks or snap.world.n_cells != self.world.n_cells:
            raise InvalidInputError(
                f"model version {version} was trained for another world ({snap.world.name})", field="version"
            )
        if snap.graph is not None:
            warm_graph(snap.graph)
        return snap

    def trained_through(self) -> int:
        """The newest observation id any stored version was trained on (its watermark); 0 without versions."""
        return max((int(r.meta.get("watermark", 0)) for r in self.store.list_models()), default=0)

    def listing(self) -> wire.ModelList:
        """Every stored version, oldest first, and which one is active."""
        active = self.store.active_version()
        models = [model_info(r.version, r.meta, active=r.version == active) for r in self.store.list_models()]
        return wire.ModelList(models=models, active=active)

    def report(self, version: int, live: Snapshot | None) -> dict[str, Any]:
        """Held-out accuracy per measure, confusion matrices (rows = true cell), counts per cell, the cells it
        cannot predict (``uncovered``, ``coverage``) and the training ``notes`` of ``version``; with the online
        counts when ``live`` (the active snapshot) is that version."""
        record = self.store.model(version)
        meta = record.meta
        out: dict[str, Any] = {
            "version": version,
            "created": record.created,
            "active": version == self.store.active_version(),
            "parts": meta.get("parts", []),
            "n_observations": meta.get("n_observations", 0),
            "best_metric": meta.get("best_metric"),
            "best_metric_robot": meta.get("best_metric_robot"),
            "accuracy_robot": meta.get("accuracy_robot", {}),
            "watermark": meta.get("watermark", 0),
            "uncovered": meta.get("uncovered", []),
            "coverage": meta.get("coverage"),
            "notes": meta.get("notes", {}),
            **meta.get("report", {}),
        }
        if live is not None and live.version == version:
            out["online_observations"] = live.online
            out["live_counts"] = live.stats.counts.astype(int).tolist()
        return out

    def som_info(self, version: int) -> wire.SomInfo:
        """The SOM part of ``version``: grid, per-neuron counts, centroids and cells (NotFoundError 404 without one)."""
        summary = self.store.model(version).meta.get("som")
        if summary is None:
            raise NotFoundError(f"model version {version} has no SOM part", field="version")
        return wire.SomInfo.model_validate({"version": version, **summary})
