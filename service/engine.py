"""One site's use cases: both front doors (REST and zenoh) call only these.

A facade over parts with one job each: :class:`~service.localize.Localizer` (answers from the active
snapshot), :class:`~service.training.Trainer` (a new version from the store),
:class:`~service.online.OnlineUpdates` (labelled observations folded in, published as snapshots),
:class:`~service.retraining.Retrainer` (background training), :class:`~service.versions.Versions`
(stored models) and :class:`~service.robots.RobotTable`.  It holds the one mutable reference every query
reads without a lock: the active :class:`Localizer`, whose snapshot is immutable and swapped whole.

Model versions and online updates: a trained version ``v`` records the id of
the newest observation it saw (its *watermark*); the active model is "version
``v`` plus every labelled observation stored after its watermark", and
``model_version`` in an estimate names the trained version the answer came from.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import Any, Literal

from service import wire
from service.core.errors import BearlocError, NotReadyError
from service.core.site import Site, paper_site
from service.core.world import World
from service.distance import geodesic_distance
from service.ingest import UnstoredTally, prepare
from service.localize import Answer, EstimateFields, Localizer, estimate_json
from service.online import OnlineUpdates
from service.retraining import Retrainer
from service.robots import RobotTable
from service.settings import Settings
from service.snapshot import ClassifierOptions, Snapshot
from service.store import NewObservation, Store, StoreReadOnlyError
from service.telemetry import Telemetry
from service.training import Trainer
from service.versions import Versions, model_info, train_answer

log = logging.getLogger(__name__)

#: ``fn(kind, message)``: ``"estimate"`` with an :class:`EstimateFields`, ``"model"`` with a :class:`wire.ModelInfo`
Listener = Callable[[str, Any], None]
OnInvalid = Literal["raise", "skip"]
OnReadOnly = Literal["raise", "answer"]


class Engine:
    """Localize, observe, train and manage model versions over one :class:`Store`.

    Call :meth:`start` once (loads the active model, starts the snapshot
    publisher) and :meth:`close` when done.
    """

    def __init__(
        self, store: Store, settings: Settings, telemetry: Telemetry | None = None, site: Site | None = None
    ) -> None:
        self.store = store
        self.settings = settings
        self.telemetry = telemetry or Telemetry()
        self.site = site or paper_site()
        self.world: World = self.site.world
        m = settings.model
        options = ClassifierOptions(reg=m.reg, min_samples=m.min_samples, priors=m.priors)
        self._trainer = Trainer(store, settings, self.world, options)
        self._versions = Versions(store, self.world)
        self._online = OnlineUpdates(m, self._swap)
        self._retrainer = Retrainer(settings.graph.rebuild_every, self._train_in_background)
        self._robots = RobotTable()
        self._unstored = UnstoredTally(self.telemetry)
        self._active: Localizer | None = None
        self._listeners: list[Listener] = []
        self._trained_through = 0  # newest observation id any stored version was trained on

    # -- life cycle -------------------------------------------------------------------------

    def start(self) -> None:
        """Restore the active model (version + replayed observations) and the robot table; start publishing."""
        self._robots.restore((r.robot_id, r.last_seen, r.n_observations) for r in self.store.robot_summaries())
        self._trained_through = self._versions.trained_through()
        self.telemetry.set_model_version(self.site.id, 0)
        active = self.store.active_version()
        if active is not None:
            with self._online.lock:
                self._install(self._versions.load(active))
        self._online.start()

    def close(self) -> None:
        """Wait for a background training run, publish what is pending and stop (the store's owner closes it)."""
        self._retrainer.close()
        self._online.close()

    @property
    def snapshot(self) -> Snapshot | None:
        """The model every query is answered from (``None`` before any version is active)."""
        active = self._active
        return None if active is None else active.snapshot

    @property
    def ready(self) -> bool:
        """Whether a model is active, i.e. localize can answer."""
        return self._active is not None

    @property
    def retraining(self) -> bool:
        """Whether a background training run is in progress right now."""
        return self._retrainer.running

    def add_listener(self, fn: Listener) -> None:
        """Call ``fn(kind, message)`` on events: ``"estimate"`` (each observe answer), ``"model"`` (a new version)."""
        self._listeners.append(fn)

    def _emit(self, kind: str, message: object) -> None:
        for fn in list(self._listeners):
            try:
                fn(kind, message)
            except Exception:  # a listener must never break a use case
                log.exception("listener %r failed on %s", fn, kind)

    # -- localize ---------------------------------------------------------------------------

    def localize(self, queries: Sequence[wire.LocalizeQuery]) -> list[Answer]:
        """Each query's estimate from the active model, or the error it alone raises; all from one snapshot.

        Raises NotReadyError (409) before any model is active (it concerns every query alike).
        """
        active = self._active
        if active is None:
            raise NotReadyError("no model is active yet: POST /models/train (or activate a version) first")
        return active.answer(queries)

    def localize_json(self, queries: Sequence[wire.LocalizeQuery]) -> list[bytes | BearlocError]:
        """:meth:`localize` with each estimate as its JSON bytes (what both front doors send)."""
        out: list[bytes | BearlocError] = []
        for answer in self.localize(queries):  # a plain loop: once per query on the hot path
            out.append(answer if isinstance(answer, BearlocError) else estimate_json(answer))
        return out

    def distance(self, q: wire.DistanceQuery) -> wire.DistanceAnswer:
        """Geodesic distance between two bearing vectors; NotReadyError (409) until a model holds a graph."""
        if isinstance(q.a, dict) or isinstance(q.b, dict):
            a, b = self.site.bearing_list(q.a, "a"), self.site.bearing_list(q.b, "b")
            q = q.model_copy(update={"a": a, "b": b})
        return geodesic_distance(self.snapshot, q, min_observations=self.settings.graph.min_observations)

    # -- observe ----------------------------------------------------------------------------

    def observe(self, obs: wire.Observation, *, source: str = "rest") -> EstimateFields | None:
        """:meth:`observe_many` of one observation (fields named without a prefix)."""
        return self.observe_many([obs], source=source, single=True)[0]

    def observe_many(
        self,
        observations: Sequence[wire.Observation],
        *,
        source: str = "rest",
        on_invalid: OnInvalid = "raise",
        single: bool = False,
        on_read_only: OnReadOnly = "raise",
    ) -> list[EstimateFields | None]:
        """Store a batch in ONE transaction, then update the statistics; estimates are made before the update.

        Args:
            source: front door, for telemetry ("rest" | "zenoh").
            on_invalid: ``"raise"`` refuses the whole batch on the first bad observation (InvalidInputError
                naming ``observations.i.field``); ``"skip"`` stores the good ones, counts each bad one as a
                dropped sample and answers ``None`` for it.
            single: name fields without the ``observations.i.`` prefix (one observation).
            on_read_only: when the store is read-only, ``"raise"`` refuses the batch (:class:`StoreReadOnlyError`,
                REST answers 503); ``"answer"`` (zenoh, which has no acknowledgement to withhold) still returns
                the estimates but stores nothing and folds nothing in: each observation is counted as dropped
                with reason ``store_read_only`` and logged (rate-limited).
        """
        prepared = prepare(self.site, observations, source=source, single=single)
        good: list[tuple[int, wire.Observation, NewObservation]] = []
        for i, p in enumerate(prepared):
            if isinstance(p, BearlocError):
                self.telemetry.count_bad_sample(source, "invalid")
                if on_invalid == "raise":
                    raise p
            else:
                good.append((i, *p))
        answers: list[EstimateFields | None] = [None] * len(prepared)
        if not good:
            return answers
        active = self._active
        if active is not None:
            for (i, _, _), got in zip(good, active.answer([obs for _, obs, _ in good]), strict=True):
                if not isinstance(got, BearlocError):  # the model cannot score it (yet): stored, no answer
                    answers[i] = got
        rows = [row for _, _, row in good]
        try:
            with self._online.lock:
                ids = self.store.add_observations(rows)
                self._online.fold_in(rows, ids)
        except StoreReadOnlyError as exc:
            if on_read_only == "raise":
                raise
            self._unstored.lost(len(rows), source, exc)
        else:
            self.telemetry.count_observations(len(rows), source)
            self._robots.note_stored(r.robot_id for r in rows)
            snap = self.snapshot
            self._retrainer.observed(ids[-1], max(self._trained_through, 0 if snap is None else snap.watermark))
        for estimate in answers:
            if estimate is not None:
                self._emit("estimate", estimate)
        return answers

    # -- robots -----------------------------------------------------------------------------

    def set_robot_alive(self, robot_id: str, alive: bool) -> None:
        """Record a robot's liveliness (called by the zenoh node)."""
        self._robots.set_alive(robot_id, alive)

    def robots(self) -> wire.RobotList:
        """Every robot seen (stored observations) or alive (liveliness), by name."""
        return self._robots.listing()

    # -- models -----------------------------------------------------------------------------

    def train(self, req: wire.TrainRequest) -> wire.TrainAnswer:
        """Train every part the stored data allows (:meth:`Trainer.build <service.training.Trainer.build>`), store
        it as a new version, activate it when asked; NotReadyError (409) when no part can be built."""
        self.store.require_writable()  # refuse before the work: the new version could not be stored
        snap = self._trainer.build()
        with self._online.lock:
            version = self._versions.add(snap, activate=req.activate)
            self._trained_through = max(self._trained_through, snap.watermark)
            if req.activate:
                self._install(snap.with_version(version))
        return train_answer(version, snap.meta, snap.parts, active=req.activate)

    def _train_in_background(self) -> str:
        answer = self.train(wire.TrainRequest(activate=True))
        return f"version {answer.version} active ({', '.join(answer.parts)})"

    def activate(self, version: int) -> wire.ModelInfo:
        """Make ``version`` the active model (NotFoundError 404 when it does not exist)."""
        self.store.require_writable()  # refuse before loading: the activation could not be recorded
        with self._online.lock:
            snap = self._versions.load(version)
            self.store.set_active(version)
            self._install(snap)
        return model_info(version, snap.meta, active=True)

    def rollback(self) -> wire.ModelInfo:
        """Re-activate the version that was active before the current one (NotReadyError when there is none)."""
        previous = self.store.previous_active()
        if previous is None:
            raise NotReadyError("no earlier active version to roll back to", field="version")
        return self.activate(previous)

    def delete_model(self, version: int) -> None:
        """Delete a stored version; the active one cannot be deleted (NotReadyError 409)."""
        with self._online.lock:
            if version == self.store.active_version():
                raise NotReadyError(f"version {version} is active; activate another version first", field="version")
            self.store.delete_model(version)

    def list_models(self) -> wire.ModelList:
        """Every stored version, oldest first, and which one is active."""
        return self._versions.listing()

    def report(self, version: int) -> dict[str, Any]:
        """Held-out accuracy per measure, confusion matrices (rows = true cell) and counts per cell of ``version``."""
        return self._versions.report(version, self.snapshot)

    def som_info(self, version: int) -> wire.SomInfo:
        """The SOM part of ``version`` (NotFoundError 404 without one)."""
        return self._versions.som_info(version)

    def _install(self, snap: Snapshot) -> None:
        """Make ``snap`` the active model after replaying observations newer than its watermark (write lock held)."""
        snap = self._online.install(snap, self._trainer.labelled_chunks(after_id=snap.watermark))
        self._swap(snap)
        self.telemetry.set_model_version(self.site.id, snap.version)
        self._emit("model", model_info(snap.version, snap.meta, active=True))

    def _swap(self, snap: Snapshot) -> None:
        """Make ``snap`` the snapshot every query reads, with a localizer of its own (write lock held)."""
        m = self.settings.model
        self._active = Localizer.of(snap, m.default_metric, m.unknown_level, self.site)
        self.telemetry.count_snapshot()

    # -- world ------------------------------------------------------------------------------

    def world_info(self) -> wire.WorldInfo:
        """The site's room, cell grid, landmarks and cell centres."""
        s = self.site
        return wire.WorldInfo(
            name=s.id,
            width=s.width,
            height=s.height,
            rows=s.rows,
            cols=s.cols,
            landmarks=[wire.LandmarkInfo(id=lm.id, x=lm.x, y=lm.y) for lm in s.landmarks],
            cell_centres=[wire.Position(x=float(x), y=float(y)) for x, y in self.world.cell_centres()],
        )
