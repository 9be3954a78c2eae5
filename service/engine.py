"""The use cases of the service: both front doors (REST and zenoh) call only these.

The engine is the only thing that holds state.  It keeps one immutable
:class:`~service.snapshot.Snapshot` reference that every query reads without a
lock, and a private online accumulator (per-cell statistics) that labelled
observations update in ``O(n_landmarks**2)`` each.  A new snapshot with the
accumulated statistics is published at most every
``settings.model.snapshot_every_n`` labelled observations or
``settings.model.snapshot_every_s`` seconds, whichever comes first.

Model versions and online updates: a trained version ``v`` records the id of
the newest observation it saw (its *watermark*).  The active model is always
"version ``v`` plus every labelled observation stored after its watermark",
so activation and restart rebuild exactly the same statistics by replaying
those observations from the store, and ``model_version`` in an estimate names
the trained version the answer came from.

Writers (observe, train's activation, activate) serialise on one lock, so an
observation is folded into the statistics exactly once even while a new
version is being activated; readers never take it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Literal, TypeVar

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel
from pydantic_core import to_json

from service import wire
from service.core.chart_kernel import weighted_centres
from service.core.classifier import CellClassifier
from service.core.errors import BearlocError, InvalidInputError, NotFoundError, NotReadyError
from service.core.graph import GeodesicGraph, build_graph
from service.core.som_model import SomModel
from service.core.stats import CellStats
from service.core.world import World, preset
from service.one_query import OneQueryAnswerer
from service.settings import Settings
from service.snapshot import ClassifierOptions, Snapshot
from service.som_answers import neuron_fields, som_estimates, som_summary
from service.store import NewObservation, ObservationArrays, Store, StoreReadOnlyError
from service.streamed_training import LabelledPass, accumulate, held_out_confusion
from service.telemetry import Telemetry

log = logging.getLogger(__name__)

Listener = Callable[[str, BaseModel], None]
OnInvalid = Literal["raise", "skip"]
OnReadOnly = Literal["raise", "answer"]

#: when accuracies tie, the simpler measure wins
_MEASURE_ORDER: tuple[str, ...] = wire.MEASURES

#: fewest rows a robot needs among the graph's observations for its stream to count (the walk metric learns its
#: step statistics from consecutive rows)
MIN_STREAM_ROWS = 3


@dataclass
class _Robot:
    last_seen: float | None = None
    n_observations: int = 0
    alive: bool = False


@dataclass(frozen=True)
class _GraphRows:
    """The stored rows a graph was built from, in vertex order: raw bearings ``(n, L)``, cells ``(n,)`` (0 = none),
    positions ``(n, 2)`` (NaN = none)."""

    X: NDArray[np.float64]
    cells: NDArray[np.int64]
    positions: NDArray[np.float64]


@dataclass
class _Online:
    """The private accumulator: statistics not yet published, and how many rows they hold beyond the snapshot."""

    stats: CellStats
    pending: int = 0
    through: int = 0
    first_pending_at: float = 0.0


def _warm_graph(graph: GeodesicGraph) -> None:
    """Compute a graph's lazily cached all-pairs distances now, before readers share it."""
    _ = graph.distances_


class Engine:
    """Localize, observe, train and manage model versions over one :class:`Store`.

    Call :meth:`start` once (loads the active model, starts the snapshot
    publisher thread) and :meth:`close` when done.
    """

    def __init__(self, store: Store, settings: Settings, telemetry: Telemetry | None = None) -> None:
        self.store = store
        self.settings = settings
        self.telemetry = telemetry or Telemetry()
        self.world: World = preset(settings.model.world)
        self.options = ClassifierOptions(
            reg=settings.model.reg, min_samples=settings.model.min_samples, priors=settings.model.priors
        )
        self._snapshot: Snapshot | None = None
        self._one_query: OneQueryAnswerer | None = None  # of the snapshot it names, rebuilt when that is replaced
        self._online: _Online | None = None
        self._write_lock = threading.Lock()
        self._robots_lock = threading.Lock()
        self._robots: dict[str, _Robot] = {}
        self._listeners: list[Listener] = []
        self._stop = threading.Event()
        self._publisher: threading.Thread | None = None
        self._retrainer: threading.Thread | None = None
        self._retrain_lock = threading.Lock()
        self._retrain_tried_at = 0  # newest observation id when the last background run started
        self._trained_through = 0  # newest observation id any stored version was trained on (its watermark)
        self._unstored = 0  # observations answered but dropped by a read-only store since the last warning
        self._unstored_logged_at = -1e9

    # -- life cycle -------------------------------------------------------------------------

    def start(self) -> None:
        """Restore the active model (version + replayed observations) and the robot table; start publishing."""
        with self._robots_lock:
            for r in self.store.robot_summaries():
                self._robots[r.robot_id] = _Robot(r.last_seen, r.n_observations)
        self._trained_through = max((int(r.meta.get("watermark", 0)) for r in self.store.list_models()), default=0)
        active = self.store.active_version()
        if active is not None:
            with self._write_lock:
                self._install(self._load(active))
        if self._publisher is None:
            self._publisher = threading.Thread(target=self._publish_loop, name="bearloc-snapshots", daemon=True)
            self._publisher.start()

    def close(self) -> None:
        """Publish what is pending and stop the publisher thread (the store is closed by its owner)."""
        self._stop.set()
        with self._retrain_lock:
            retrainer = self._retrainer
        if retrainer is not None:
            retrainer.join()
        if self._publisher is not None:
            self._publisher.join(timeout=5)
            self._publisher = None
        with self._write_lock:
            self._publish_pending()

    @property
    def snapshot(self) -> Snapshot | None:
        """The model every query is answered from (``None`` before any version is active)."""
        return self._snapshot

    @property
    def ready(self) -> bool:
        """Whether a model is active, i.e. localize can answer."""
        return self._snapshot is not None

    def add_listener(self, fn: Listener) -> None:
        """Call ``fn(kind, message)`` on events: ``"estimate"`` (each observe answer), ``"model"`` (ModelInfo)."""
        self._listeners.append(fn)

    def _emit(self, kind: str, message: BaseModel) -> None:
        for fn in list(self._listeners):
            try:
                fn(kind, message)
            except Exception:  # a listener must never break a use case
                log.exception("listener %r failed on %s", fn, kind)

    # -- localize ---------------------------------------------------------------------------

    def _require_snapshot(self) -> Snapshot:
        snap = self._snapshot
        if snap is None:
            raise NotReadyError("no model is active yet: POST /models/train (or activate a version) first")
        return snap

    def _resolve_metric(self, snap: Snapshot, metric: str) -> str:
        if metric == "auto":
            best = snap.meta.get("best_metric")
            return str(best) if best in wire.MEASURES else self.settings.model.default_metric
        if metric not in wire.MEASURES:
            raise _unknown_metric(metric)
        return metric

    def _check_length(self, snap: Snapshot, x: NDArray[np.float64], field: str) -> None:
        n = snap.world.n_landmarks
        if x.shape[0] != n:
            raise _wrong_length(n, x.shape[0], field)

    def _estimates(
        self,
        snap: Snapshot,
        X: NDArray[np.float64],
        metric: str,
        tags: Sequence[tuple[str | None, float | None]],
    ) -> list[wire.Estimate]:
        """Estimates for the rows of ``X`` (``(m, n_landmarks)`` radians) under one measure.

        With a SOM part each estimate also names its neuron; a snapshot without
        usable cells (trained from unlabelled data) answers from the SOM alone.
        """
        rows = self._estimate_rows(snap, X, metric, tags)
        if rows is None:
            return som_estimates(snap, X, metric, tags, self.settings.model.unknown_level)
        validate = wire.Estimate.model_validate  # in pydantic-core: faster than model_construct's Python defaults
        return [validate(row) for row in rows]

    def _estimate_rows(
        self,
        snap: Snapshot,
        X: NDArray[np.float64],
        metric: str,
        tags: Sequence[tuple[str | None, float | None]],
    ) -> list[dict[str, Any]] | None:
        """The fields of each row's :class:`wire.Estimate` as plain values, in the model's field order.

        ``None`` for a snapshot without usable cells (its answers come from the SOM
        part alone: :func:`som_estimates`).
        """
        level = self.settings.model.unknown_level
        if not snap.has_cells and snap.som is not None:
            return None
        neurons = neuron_fields(snap.som, X, metric, level)
        # one scoring pass for the posterior and the unknown-place test (the Mahalanobis best cell and d²)
        P, unknown = snap.classifier.predict_proba_unknown(X, metric, level)
        rows = _cell_rows(snap, metric, P, unknown, tags)
        for row, neuron in zip(rows, neurons, strict=True):
            row.update(neuron)  # the SOM part's fields, in place (the key order stays the model's)
        return rows

    def _fields_each(
        self, snap: Snapshot, queries: Sequence[wire.AnyLocalizeQuery]
    ) -> list[dict[str, Any] | BearlocError]:
        """The fields of each query's :class:`wire.Estimate` as plain values (model field order), or its own error.

        The path of single queries (one REST request, or the few a zenoh worker
        finds waiting) on a snapshot without a SOM part: the queries of each
        measure go as they arrived (bearings in their units) to
        :meth:`CellClassifier.locate_rows`, one compiled call that converts them to
        radians and gives every answer field (one call per missing pattern when a
        landmark is unseen).  A query's answer does not depend on the others and
        equals, bit for bit, what :meth:`_estimates` gives its row alone.  The checks
        and errors are those of the vectorised path, each query getting its own; the
        caller checks that the snapshot has no SOM part.
        """
        n = snap.world.n_landmarks
        auto = self._resolve_metric(snap, "auto")
        out: list[dict[str, Any] | BearlocError] = []
        groups: dict[str, list[int]] = {}
        for i, q in enumerate(queries):
            if len(q.bearings) != n:
                out.append(_wrong_length(n, len(q.bearings), "bearings"))
                continue
            metric = auto if q.metric == "auto" else q.metric
            if metric not in wire.MEASURES:
                out.append(_unknown_metric(metric))
                continue
            out.append({})  # filled in below
            group = groups.get(metric)
            if group is None:
                groups[metric] = [i]
            else:
                group.append(i)
        level = self.settings.model.unknown_level
        for metric, idx in groups.items():
            group_queries = queries if len(idx) == len(queries) else [queries[i] for i in idx]
            rows, deg, tags = [], [], []
            for q in group_queries:  # one pass for the three (a comprehension is a function call each)
                rows.append(q.bearings)
                deg.append(q.unit == "deg")
                tags.append((q.robot_id, None))
            raw = np.array(rows, dtype=np.float64)  # None (unseen) -> NaN
            try:
                located = snap.classifier.locate_rows(raw, np.array(deg, dtype=np.bool_), metric, level, snap.centres)
            except BearlocError as e:
                if len(idx) == 1:
                    out[idx[0]] = e
                    continue
                for i in idx:  # one query at fault: each answered alone, for its own answer or reason
                    out[i] = self._fields_each(snap, [queries[i]])[0]
                continue
            for i, fields in zip(idx, _fields(snap, metric, located, tags), strict=True):
                out[i] = fields
        return out

    def _localize_one(self, snap: Snapshot, q: wire.AnyLocalizeQuery) -> wire.Estimate:
        """:meth:`localize` through the vectorised path (any snapshot, SOM part included)."""
        x = q.radians()
        self._check_length(snap, x, "bearings")
        metric = self._resolve_metric(snap, q.metric)
        return self._estimates(snap, x[None, :], metric, [(q.robot_id, None)])[0]

    def localize(self, q: wire.AnyLocalizeQuery) -> wire.Estimate:
        """Where ``q.bearings`` were seen, with the active model; NotReadyError (409) before any model."""
        snap = self._require_snapshot()
        if snap.som is not None:
            return self._localize_one(snap, q)
        return wire.Estimate.model_validate(_raise_error(self._fields_each(snap, [q])[0]))

    def localize_json(self, q: wire.AnyLocalizeQuery) -> bytes:
        """:meth:`localize` serialised: the bytes of ``localize(q).model_dump_json()``, without the model object.

        The plain field values go straight to pydantic-core's serialiser (the
        float formatting, ``null``s and key order of ``Estimate.model_dump_json``;
        infinities and NaN as ``null`` like the model's default), which saves
        building and validating an ``Estimate`` and its ``Position`` per request.
        The common query (every landmark seen, no SOM part) takes
        :class:`~service.one_query.OneQueryAnswerer`'s flat pass, the same bytes.
        """
        snap = self._require_snapshot()
        body = self._answerer(snap).answer(q)
        if body is not None:
            return body
        if snap.som is not None:
            return self._localize_one(snap, q).model_dump_json().encode()
        return to_json(_raise_error(self._fields_each(snap, [q])[0]), inf_nan_mode="null")

    def localize_each_json(self, queries: Sequence[wire.AnyLocalizeQuery]) -> list[bytes | BearlocError]:
        """Each query's :meth:`localize_json` bytes, or the error it alone raises, all from the same snapshot.

        For the zenoh worker, which answers the queries it finds waiting in one
        pass: one compiled scoring call for all of them instead of one each, and
        every caller still gets exactly its own answer (bit for bit what
        :meth:`localize_json` returns for it) or its own reason.  The common
        queries take the flat pass (:meth:`OneQueryAnswerer.answer_each
        <service.one_query.OneQueryAnswerer.answer_each>`); the ones it declines,
        the general one.  Raises only NotReadyError (no model yet), which concerns
        every query alike.
        """
        snap = self._require_snapshot()
        answers: list[bytes | BearlocError] = []
        declined: list[int] = []  # the queries the flat pass leaves to the general one
        for i, body in enumerate(self._answerer(snap).answer_each(queries)):
            if body is None:
                declined.append(i)
                body = b""  # filled in below
            answers.append(body)
        if declined:
            rest = [queries[i] for i in declined]
            for i, answer in zip(declined, self._general_each_json(snap, rest), strict=True):
                answers[i] = answer
        return answers

    def _answerer(self, snap: Snapshot) -> OneQueryAnswerer:
        """The flat pass of ``snap`` (the active snapshot), rebuilt when a new snapshot has replaced the last one's."""
        answerer = self._one_query
        if answerer is None or answerer.snapshot is not snap:
            answerer = self._one_query = OneQueryAnswerer(
                snap, self._resolve_metric(snap, "auto"), self.settings.model.unknown_level
            )
        return answerer

    def _general_each_json(
        self, snap: Snapshot, queries: Sequence[wire.AnyLocalizeQuery]
    ) -> list[bytes | BearlocError]:
        """:meth:`localize_each_json` without the flat pass: what answers the queries it declines."""
        if snap.som is not None:  # the neuron fields come from the vectorised path
            return [self._som_json_or_error(snap, q) for q in queries]
        return [
            fields if isinstance(fields, BearlocError) else to_json(fields, inf_nan_mode="null")
            for fields in self._fields_each(snap, queries)
        ]

    def _som_json_or_error(self, snap: Snapshot, q: wire.AnyLocalizeQuery) -> bytes | BearlocError:
        """``q`` answered through the vectorised path, serialised, or the error it raised."""
        try:
            return self._localize_one(snap, q).model_dump_json().encode()
        except BearlocError as e:
            return e

    def localize_batch(self, b: wire.LocalizeBatch) -> wire.EstimateBatch:
        """Answers to every query of ``b`` in order, all from the same snapshot (vectorised per measure)."""
        snap = self._require_snapshot()
        X, metrics = self._batch_rows(snap, b)
        out: list[wire.Estimate | None] = [None] * len(b.queries)
        for metric, idx in _by_metric(metrics):
            tags = [(b.queries[i].robot_id, None) for i in idx]
            for i, est in zip(idx, self._estimates(snap, _rows(X, idx), metric, tags), strict=True):
                out[i] = est
        return wire.EstimateBatch(estimates=[e for e in out if e is not None])

    def _batch_rows(self, snap: Snapshot, b: wire.LocalizeBatch) -> tuple[NDArray[np.float64], list[str]]:
        """``(X (m, n_landmarks) radians, the measure of each query)`` for a batch, checking every length."""
        queries = b.queries
        n = snap.world.n_landmarks
        metrics: list[str] = []
        for i, q in enumerate(queries):
            if len(q.bearings) != n:
                raise _wrong_length(n, len(q.bearings), f"queries.{i}.bearings")
            metrics.append(self._resolve_metric(snap, q.metric))
        # every row converted in one numpy pass (per-row conversion costs a few numpy calls per query)
        return wire.rows_to_radians([q.bearings for q in queries], [q.unit for q in queries]), metrics

    # -- observe ----------------------------------------------------------------------------

    def _label(self, obs: wire.Observation, field: str) -> int | None:
        """The 1-based true cell of ``obs`` (:meth:`World.label <service.core.world.World.label>` of its cell and
        position), or ``None``; errors name ``field + "cell"`` or ``field + "position"``."""
        position = None if obs.position is None else (obs.position.x, obs.position.y)
        try:
            return self.world.label(obs.cell, position)
        except InvalidInputError as e:
            raise type(e)(e.message, field=field + (e.field or "")) from None

    def _prepare(self, obs: wire.Observation, x: NDArray[np.float64] | None, field: str, source: str) -> NewObservation:
        """``obs`` as it is stored; ``x`` is its bearings in radians, ``None`` when their count is not the world's."""
        if x is None:
            raise _wrong_length(self.world.n_landmarks, len(obs.bearings), field + "bearings")
        return NewObservation(
            robot_id=obs.robot_id,
            t=obs.t,
            bearings=x,
            position=None if obs.position is None else (obs.position.x, obs.position.y),
            cell=self._label(obs, field),
            source=source,
        )

    def _radians_of_fitting(self, observations: Sequence[wire.Observation]) -> dict[int, NDArray[np.float64]]:
        """The bearings in radians of each observation whose count is the world's, by index, converted in one
        numpy pass (:func:`wire.rows_to_radians`, bit for bit each one's ``radians()``); rows of one read-only
        ``(m, n_landmarks)`` array."""
        n = self.world.n_landmarks
        fitting = [i for i, obs in enumerate(observations) if len(obs.bearings) == n]
        if not fitting:
            return {}
        X = wire.rows_to_radians([observations[i].bearings for i in fitting], [observations[i].unit for i in fitting])
        X.setflags(write=False)
        return dict(zip(fitting, X, strict=True))

    def observe(self, obs: wire.Observation, *, source: str = "rest") -> wire.Estimate | None:
        """Store ``obs`` durably, then fold it into the statistics when labelled.

        Returns the estimate made *before* the update (``None`` when no model is active).
        """
        return self.observe_many([obs], source=source, single=True)[0]

    def observe_many(
        self,
        observations: Sequence[wire.Observation],
        *,
        source: str = "rest",
        on_invalid: OnInvalid = "raise",
        single: bool = False,
        on_read_only: OnReadOnly = "raise",
    ) -> list[wire.Estimate | None]:
        """Store a batch in ONE transaction, then update the statistics; estimates are made before the update.

        Args:
            source: front door, for telemetry ("rest" | "zenoh").
            on_invalid: ``"raise"`` refuses the whole batch on the first bad
                observation (InvalidInputError naming ``observations.i.field``);
                ``"skip"`` stores the good ones, counts each bad one as a dropped
                sample and answers ``None`` for it.
            single: name fields without the ``observations.i.`` prefix (one observation).
            on_read_only: when the store is read-only, ``"raise"`` refuses the batch
                (:class:`StoreReadOnlyError`, REST answers 503); ``"answer"`` (zenoh,
                which has no acknowledgement to withhold) still returns the estimates
                from the active model but stores nothing and folds nothing in: each
                observation is counted as dropped with reason ``store_read_only``
                and logged (rate-limited).
        """
        radians = self._radians_of_fitting(observations)
        prepared: list[NewObservation | None] = []
        for i, obs in enumerate(observations):
            try:
                prepared.append(self._prepare(obs, radians.get(i), "" if single else f"observations.{i}.", source))
            except BearlocError:
                self.telemetry.count_bad_sample(source, "invalid")
                if on_invalid == "raise":
                    raise
                prepared.append(None)
        good = [(i, p) for i, p in enumerate(prepared) if p is not None]
        answers: list[wire.Estimate | None] = [None] * len(prepared)
        if not good:
            return answers
        snap = self._snapshot
        if snap is not None and snap.world.n_landmarks == self.world.n_landmarks:
            X = np.vstack([p.bearings for _, p in good])
            tags = [(observations[i].robot_id, observations[i].t) for i, _ in good]
            try:
                estimates = self._estimates(snap, X, self._resolve_metric(snap, "auto"), tags)
            except NotReadyError:  # the model cannot score yet: store anyway, answer None
                estimates = []
            for (i, _), est in zip(good, estimates, strict=False):
                answers[i] = est
        rows = [p for _, p in good]
        try:
            with self._write_lock:
                ids = self.store.add_observations(rows)
                self._fold_in(rows, ids)
        except StoreReadOnlyError as exc:
            if on_read_only == "raise":
                raise
            self._drop_unstored(len(rows), source, exc)
            for answer in answers:
                if answer is not None:
                    self._emit("estimate", answer)
            return answers
        self.telemetry.count_observations(len(rows), source)
        self._note_robots(rows)
        self._maybe_retrain(ids[-1])
        for answer in answers:
            if answer is not None:
                self._emit("estimate", answer)
        return answers

    def _drop_unstored(self, n: int, source: str, exc: StoreReadOnlyError) -> None:
        """Count ``n`` observations the read-only store could not keep; warn at most every 10 s with the tally."""
        for _ in range(n):
            self.telemetry.count_bad_sample(source, "store_read_only")
        now = time.monotonic()
        with self._robots_lock:
            self._unstored += n
            if now - self._unstored_logged_at < 10.0:
                return
            count, self._unstored, self._unstored_logged_at = self._unstored, 0, now
        log.warning("%d %s observations answered but not stored (lost): %s", count, source, exc)

    def _fold_in(self, rows: Sequence[NewObservation], ids: Sequence[int]) -> None:
        """Add the labelled ``rows`` to the online accumulator (caller holds the write lock)."""
        online = self._online
        if online is None or not self.settings.model.online_updates:
            return
        labelled = [(r, i) for r, i in zip(rows, ids, strict=True) if r.cell is not None and i > online.through]
        if not labelled:
            return
        X = np.vstack([r.bearings for r, _ in labelled])
        cells = np.array([r.cell for r, _ in labelled], dtype=np.int64)
        if online.pending == 0:
            online.first_pending_at = time.monotonic()
        online.stats = online.stats.update(X, cells)
        online.pending += len(labelled)
        online.through = labelled[-1][1]
        if online.pending >= self.settings.model.snapshot_every_n:
            self._publish_pending()

    def _maybe_retrain(self, newest_id: int) -> None:
        """Start a background training run when ``graph.rebuild_every`` observations arrived after the newest version.

        The count starts at the newest training data of any stored version, not
        the active one's: an operator who activates an older version (or rolls
        back) keeps it until ``rebuild_every`` more observations arrive, restart
        or not.  With no version yet, the count starts at the first observation,
        so a robot that only walks (no labels) gets a SOM model without anyone
        asking.  Never two runs at once; the run stores and activates a new
        version like ``POST /models/train`` (cells, graph and SOM, whatever the
        data allows) while queries keep reading the old snapshot until the swap.
        A failed run (e.g. not enough data) is logged and tried again only
        after ``rebuild_every`` more observations.
        """
        every = self.settings.graph.rebuild_every
        snap = self._snapshot
        since = max(0 if snap is None else snap.watermark, self._trained_through, self._retrain_tried_at)
        if every is None or self._stop.is_set() or newest_id - since < every:
            return
        with self._retrain_lock:
            if self._retrainer is not None and self._retrainer.is_alive():
                return
            self._retrain_tried_at = newest_id
            self._retrainer = threading.Thread(target=self._retrain, name="bearloc-retrain", daemon=True)
            self._retrainer.start()

    @property
    def retraining(self) -> bool:
        """Whether a background training run is in progress right now."""
        retrainer = self._retrainer
        return retrainer is not None and retrainer.is_alive()

    def _retrain(self) -> None:
        try:
            answer = self.train(wire.TrainRequest(activate=True))
            log.info("background retrain: version %d active (%s)", answer.version, ", ".join(answer.parts))
        except Exception:  # keep serving the current model; the next threshold crossing tries again
            log.exception("background retrain failed")

    def _publish_pending(self) -> None:
        """Publish the accumulator as a new snapshot of the same version (caller holds the write lock)."""
        online, snap = self._online, self._snapshot
        if online is None or snap is None or online.pending == 0:
            return
        self._snapshot = snap.with_online(online.stats, online.pending, online.through)
        online.pending = 0
        self.telemetry.count_snapshot()

    def _publish_loop(self) -> None:
        """Publish pending statistics ``snapshot_every_s`` after the first unpublished observation."""
        period = self.settings.model.snapshot_every_s
        tick = min(period / 4.0, 0.25)
        while not self._stop.wait(tick):
            online = self._online
            if online is None or online.pending == 0 or time.monotonic() - online.first_pending_at < period:
                continue
            with self._write_lock:
                self._publish_pending()

    def _note_robots(self, rows: Sequence[NewObservation]) -> None:
        now = time.time()
        with self._robots_lock:
            for r in rows:
                robot = self._robots.setdefault(r.robot_id, _Robot())
                robot.last_seen = now
                robot.n_observations += 1

    # -- robots -----------------------------------------------------------------------------

    def set_robot_alive(self, robot_id: str, alive: bool) -> None:
        """Record a robot's liveliness (called by the zenoh node)."""
        with self._robots_lock:
            self._robots.setdefault(robot_id, _Robot()).alive = alive

    def robots(self) -> wire.RobotList:
        """Every robot seen (stored observations) or alive (liveliness), by name."""
        with self._robots_lock:
            items = sorted(self._robots.items())
            return wire.RobotList(
                robots=[
                    wire.RobotInfo(robot_id=k, alive=r.alive, last_seen=r.last_seen, n_observations=r.n_observations)
                    for k, r in items
                ]
            )

    # -- distance ---------------------------------------------------------------------------

    def distance(self, q: wire.DistanceQuery) -> wire.DistanceAnswer:
        """Geodesic distance between two bearing vectors; NotReadyError (409) until a model holds a graph."""
        snap = self._snapshot
        if snap is None or snap.graph is None:
            raise NotReadyError(
                "no geodesic graph model yet: the active model has no graph part; store unlabelled observations "
                f"(at least graph.min_observations={self.settings.graph.min_observations}) and POST /models/train"
            )
        a, b = q.radians()
        self._check_length(snap, a, "a")
        self._check_length(snap, b, "b")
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

    # -- models -----------------------------------------------------------------------------

    def _load(self, version: int) -> Snapshot:
        snap = Snapshot.from_npz_bytes(self.store.model_blob(version), version=version)
        if snap.graph is not None:
            _warm_graph(snap.graph)
        if snap.world.n_landmarks != self.world.n_landmarks or snap.world.n_cells != self.world.n_cells:
            raise InvalidInputError(
                f"model version {version} was trained for another world ({snap.world.name})", field="version"
            )
        return snap

    def _install(self, snap: Snapshot) -> None:
        """Make ``snap`` the active model after replaying observations newer than its watermark (write lock held)."""
        stats = snap.stats
        if self.settings.model.online_updates:
            n_new, last = 0, 0
            for chunk in self._labelled_chunks(after_id=snap.watermark):  # bounded memory, same sums
                stats = stats.update(chunk.X, chunk.cells)
                n_new, last = n_new + len(chunk), int(chunk.ids[-1])
            if n_new:
                snap = snap.with_online(stats, n_new, last)
        self._online = _Online(stats=stats, through=max(snap.applied_through, snap.watermark))
        self._snapshot = snap
        self.telemetry.set_model_version(snap.version)
        self.telemetry.count_snapshot()
        self._emit("model", self._info(snap.version, snap.meta, active=True))

    def _info(self, version: int, meta: dict[str, Any], *, active: bool) -> wire.ModelInfo:
        return wire.ModelInfo(
            version=version,
            created=float(meta.get("created", 0.0)),
            active=active,
            parts=list(meta.get("parts", [])),
            n_observations=int(meta.get("n_observations", 0)),
            accuracy=dict(meta.get("accuracy", {})),
        )

    def list_models(self) -> wire.ModelList:
        """Every stored version, oldest first, and which one is active."""
        active = self.store.active_version()
        models = [self._info(r.version, r.meta, active=r.version == active) for r in self.store.list_models()]
        return wire.ModelList(models=models, active=active)

    def _labelled_chunks(self, *, after_id: int = 0, upto_id: int | None = None) -> Iterator[ObservationArrays]:
        """Labelled rows of this world, ``after_id < id <= upto_id``, oldest first, ``model.read_chunk_rows`` a time."""
        return self.store.iter_observation_arrays(
            self.world.n_landmarks,
            chunk_rows=self.settings.model.read_chunk_rows,
            after_id=after_id,
            upto_id=upto_id,
            labelled=True,
        )

    def _labelled_pass(self, upto: int) -> LabelledPass:
        """Statistics of every labelled row up to ``upto`` and of the training side of the held-out split.

        A row is held out when a seeded hash of its row id falls below
        ``model.holdout_fraction`` (:func:`service.streamed_training.held_out_mask`,
        seed ``model.holdout_seed``): reproducible, and decidable chunk by chunk.
        """
        m = self.settings.model
        return accumulate(
            self._labelled_chunks(upto_id=upto),
            self.world.n_cells,
            self.world.n_landmarks,
            fraction=m.holdout_fraction,
            seed=m.holdout_seed,
        )

    def _held_out_report(self, labelled: LabelledPass, upto: int) -> dict[str, Any]:
        """Accuracy per measure and confusion matrices on the held-out split (empty when too little data).

        The classifier trained on the training side scores the held-out rows
        in a second streamed pass; accuracy is the confusion matrix's trace over its total.
        """
        if not labelled.has_split:
            return {"n_train": labelled.n_rows, "n_held_out": 0}
        n_hold = labelled.n_held_out
        report: dict[str, Any] = {"n_train": labelled.n_rows - n_hold, "n_held_out": n_hold}
        clf = CellClassifier.from_stats(
            labelled.train_stats, reg=self.options.reg, min_samples=self.options.min_samples, priors=self.options.priors
        )
        m = self.settings.model
        try:
            matrices = held_out_confusion(
                clf,
                self._labelled_chunks(upto_id=upto),
                wire.MEASURES,
                fraction=m.holdout_fraction,
                seed=m.holdout_seed,
            )
        except NotReadyError as exc:  # no cell has enough training rows in the split
            report["note"] = f"no held-out accuracy: {exc.message}"
            return report
        report["accuracy"] = {metric: float(np.trace(c)) / n_hold for metric, c in matrices.items()}
        report["confusion"] = {metric: c.astype(int).tolist() for metric, c in matrices.items()}
        return report

    def _maybe_graph(self, upto: int) -> tuple[GeodesicGraph | None, str | None, _GraphRows | None]:
        """Build the geodesic graph part from stored observations when allowed; ``(graph, why not, its rows)``.

        Vertices are the newest ``graph.max_observations`` observations that see
        every landmark (labelled or not), grouped into one stream per robot, in
        the order of the robot's ``t`` when every one of its rows carries one
        (ties and robots without ``t`` in the order the rows were stored: with
        several ingest workers that order may differ from the robot's); labelled
        positions give the metre scale when ``graph.step`` is unset.
        """
        gs = self.settings.graph
        if not gs.enabled:
            return None, "graph disabled in settings", None
        # only the rows used: SQLite filters complete rows and stops after the newest max_observations
        data = self.store.observation_arrays(
            self.world.n_landmarks, upto_id=upto, complete=True, newest=gs.max_observations
        )
        per_robot = Counter(data.robot_ids)
        # a robot with fewer than MIN_STREAM_ROWS rows here has no walk to learn steps from: its rows are left out
        complete = np.array(
            [i for i, r in enumerate(data.robot_ids) if per_robot[r] >= MIN_STREAM_ROWS], dtype=np.int64
        )
        if complete.size < gs.min_observations:
            short = len(data) - complete.size
            why = f" ({short} of them from robots with fewer than {MIN_STREAM_ROWS} rows, left out)" if short else ""
            note = f"{complete.size} complete observations{why} < graph.min_observations={gs.min_observations}"
            return None, note, None
        robots = sorted({data.robot_ids[i] for i in complete})
        index = {r: k for k, r in enumerate(robots)}
        segments = np.array([index[data.robot_ids[i]] for i in complete], dtype=np.int64)
        order = np.lexsort((complete, _stream_time(data.t[complete], segments), segments))  # one stream per robot
        rows = complete[order]
        try:
            graph = build_graph(
                data.X[rows], segments=segments[order], positions=data.positions[rows], method=gs.method, step=gs.step
            )
        except InvalidInputError as exc:  # data the graph method cannot use: the other parts still train
            return None, f"no graph: {exc.message}", None
        _warm_graph(graph)
        return graph, None, _GraphRows(data.X[rows], data.cells[rows], data.positions[rows])

    def _maybe_som(self, graph: GeodesicGraph | None, rows: _GraphRows | None) -> tuple[SomModel | None, str | None]:
        """Fit the SOM part on ``graph`` when allowed; ``(som, why not)``.

        The grid is ``graph.som_rows x graph.som_cols`` (the world's cell grid
        by default); labelled rows among the graph's calibrate neurons to cells.
        """
        gs = self.settings.graph
        if graph is None or rows is None:
            return None, "no graph to fit a SOM on"
        if not gs.som:
            return None, "SOM disabled in settings (graph.som=false)"
        n_rows, n_cols = gs.som_rows or self.world.rows, gs.som_cols or self.world.cols
        if graph.n_vertices < n_rows * n_cols:
            return None, f"{graph.n_vertices} graph vertices < {n_rows * n_cols} SOM neurons"
        try:
            som = SomModel.fit(
                graph,
                rows.X,
                rows=n_rows,
                cols=n_cols,
                n_cells=self.world.n_cells,
                cells=rows.cells,
                positions=rows.positions,
                epochs=gs.som_epochs,
                random_seed=gs.som_seed,
                reg=self.options.reg,
                min_samples=self.options.min_samples,
                priors=self.options.priors,
            )
        except BearlocError as exc:
            return None, f"no SOM: {exc.message}"
        if not som.classifier.fitted_.any_usable:
            return None, f"no SOM neuron has model.min_samples={self.options.min_samples} training rows"
        return som, None

    def train(self, req: wire.TrainRequest) -> wire.TrainAnswer:
        """Train every part the stored data allows, store it as a new version, activate it when asked.

        Parts: ``cells`` (labelled observations), ``graph`` and ``som`` (any
        observations that see every landmark).  Unlabelled data alone gives a
        SOM-only model; NotReadyError (409) when neither cells nor a SOM can be built.
        """
        self.store.require_writable()  # refuse before the work: the new version could not be stored
        upto = self.store.max_observation_id()
        labelled = self._labelled_pass(upto)  # streamed: memory bounded by one chunk, whatever is stored
        stats, n_labelled = labelled.stats, labelled.n_rows
        cells_ok = n_labelled > 0 and bool(self.options.build(stats).usable_.any())
        graph, graph_note, rows = self._maybe_graph(upto)
        som, som_note = self._maybe_som(graph, rows)
        if not cells_ok and som is None:
            no_som = f"; no SOM either ({graph_note or som_note})"
            if n_labelled == 0:
                raise NotReadyError(
                    "no labelled observations stored yet (send observations with a position or cell)" + no_som
                )
            never = [j + 1 for j in range(stats.n_landmarks) if not stats.seen_counts[:, j].any()]
            blind = f"; landmark {', '.join(map(str, never))} is seen in none of them" if never else ""
            raise NotReadyError(
                f"not enough labelled observations: no cell has model.min_samples={self.options.min_samples} "
                f"of every landmark and landmark pair yet; {n_labelled} labelled rows stored{blind}" + no_som
            )
        if cells_ok:
            report = self._held_out_report(labelled, upto)
        else:
            report = {"n_train": 0, "n_held_out": 0, "note": "no cell model (too few labelled rows): SOM only"}
        accuracy: dict[str, float] = report.get("accuracy", {})
        # auto: the cell model's best measure; a SOM-only model uses Mahalanobis on its neurons
        best: str = self.settings.model.default_metric if cells_ok else "mahalanobis"
        if accuracy:
            best = max(_MEASURE_ORDER, key=lambda m: (accuracy.get(m, -1.0), -_MEASURE_ORDER.index(m)))
        report["counts"] = stats.counts.astype(int).tolist()
        if graph_note:
            report["graph"] = graph_note
        if som is not None:
            report["som"] = {k: v for k, v in som_summary(som).items() if k != "neurons"}
        elif som_note and graph is not None:
            report["som"] = {"note": som_note}
        meta: dict[str, Any] = {
            "created": time.time(),
            "n_observations": n_labelled,
            "accuracy": accuracy,
            "best_metric": best,
            "watermark": upto,
            "world": self.world.name,
            "report": report,
        }
        if som is not None:
            meta["som"] = som_summary(som)
        snap = Snapshot.build(self.world, stats, self.options, graph=graph, som=som, meta=meta)
        blob = snap.to_npz_bytes()
        with self._write_lock:
            version = self.store.add_model(blob, snap.meta, activate=req.activate)
            self._trained_through = max(self._trained_through, upto)
            if req.activate:
                self._install(snap.with_version(version))
        return wire.TrainAnswer(
            version=version, parts=snap.parts, n_observations=n_labelled, accuracy=accuracy, active=req.activate
        )

    def activate(self, version: int) -> wire.ModelInfo:
        """Make ``version`` the active model (NotFoundError 404 when it does not exist)."""
        self.store.require_writable()  # refuse before loading: the activation could not be recorded
        with self._write_lock:
            snap = self._load(version)
            self.store.set_active(version)
            self._install(snap)
        return self._info(version, snap.meta, active=True)

    def rollback(self) -> wire.ModelInfo:
        """Re-activate the version that was active before the current one (NotReadyError when there is none)."""
        previous = self.store.previous_active()
        if previous is None:
            raise NotReadyError("no earlier active version to roll back to", field="version")
        return self.activate(previous)

    def delete_model(self, version: int) -> None:
        """Delete a stored version; the active one cannot be deleted (NotReadyError 409)."""
        with self._write_lock:
            if version == self.store.active_version():
                raise NotReadyError(f"version {version} is active; activate another version first", field="version")
            self.store.delete_model(version)

    def report(self, version: int) -> dict[str, Any]:
        """Held-out accuracy per measure, confusion matrices (rows = true cell) and counts per cell of ``version``."""
        record = self.store.model(version)
        meta = record.meta
        out: dict[str, Any] = {
            "version": version,
            "created": record.created,
            "active": version == self.store.active_version(),
            "parts": meta.get("parts", []),
            "n_observations": meta.get("n_observations", 0),
            "best_metric": meta.get("best_metric"),
            "watermark": meta.get("watermark", 0),
            **meta.get("report", {}),
        }
        snap = self._snapshot
        if snap is not None and snap.version == version:
            out["online_observations"] = snap.online
            out["live_counts"] = snap.stats.counts.astype(int).tolist()
        return out

    def som_info(self, version: int) -> wire.SomInfo:
        """The SOM part of ``version``: grid, per-neuron counts, centroids and cells (NotFoundError 404 without one)."""
        summary = self.store.model(version).meta.get("som")
        if summary is None:
            raise NotFoundError(f"model version {version} has no SOM part", field="version")
        return wire.SomInfo.model_validate({"version": version, **summary})

    # -- world ------------------------------------------------------------------------------

    def world_info(self) -> wire.WorldInfo:
        """The room, cell grid, landmarks and cell centres the service models."""
        w = self.world
        return wire.WorldInfo(
            name=w.name,
            width=w.width,
            height=w.height,
            rows=w.rows,
            cols=w.cols,
            landmarks=[wire.Position(x=float(x), y=float(y)) for x, y in w.landmarks],
            cell_centres=[wire.Position(x=float(x), y=float(y)) for x, y in w.cell_centres()],
        )


def _wrong_length(n_landmarks: int, got: int, field: str) -> InvalidInputError:
    """The error for a bearing vector of ``got`` values where the world has ``n_landmarks`` (422 at ``field``)."""
    return InvalidInputError(f"expected {n_landmarks} bearings (one per landmark), got {got}", field=field)


def _unknown_metric(metric: str) -> InvalidInputError:
    """The refusal of a measure name that is neither ``auto`` nor one of :data:`wire.MEASURES`."""
    return InvalidInputError(f"unknown metric {metric!r}; choose auto or one of {list(wire.MEASURES)}", field="metric")


def _by_metric(metrics: list[str]) -> list[tuple[str, list[int]]]:
    """The queries of each measure: ``[(measure, their indices)]``, measures in name order."""
    distinct = set(metrics)
    if len(distinct) == 1:  # the usual case: one measure for the whole batch
        return [(metrics[0], list(range(len(metrics))))]
    return [(m, [i for i, q in enumerate(metrics) if q == m]) for m in sorted(distinct)]


def _stream_time(t: NDArray[np.float64], segments: NDArray[np.int64]) -> NDArray[np.float64]:
    """The key that orders each stream's rows (after its segment): the robot's ``t`` where every row of that
    segment has a finite one, else 0 (the rows then keep the order they were stored in). ``(m,)`` seconds."""
    timeless = np.unique(segments[~np.isfinite(t)])
    return np.where(np.isin(segments, timeless), 0.0, t)


def _rows(X: NDArray[np.float64], idx: list[int]) -> NDArray[np.float64]:
    """The rows ``idx`` (increasing, distinct, as :func:`_by_metric` gives them) of ``X``; ``X`` itself, no copy,
    when that is every row."""
    return X if len(idx) == X.shape[0] else X[idx]


def _cell_rows(
    snap: Snapshot,
    metric: str,
    P: NDArray[np.float64],
    unknown: NDArray[np.bool_],
    tags: Sequence[tuple[str | None, float | None]],
) -> list[dict[str, Any]]:
    """The fields of each row's :class:`wire.Estimate` (model field order) from its posterior ``P`` ``(m, K)``.

    The most probable cell and the probability-weighted cell centre (row by row,
    so a row's position never depends on the others) come from ``P``; see :func:`_fields`.
    """
    located = np.column_stack([P, weighted_centres(P, snap.centres), P.argmax(axis=1), unknown])
    return _fields(snap, metric, located, tags)


def _fields(
    snap: Snapshot,
    metric: str,
    located: NDArray[np.float64],
    tags: Sequence[tuple[str | None, float | None]],
) -> list[dict[str, Any]]:
    """The fields of each row's :class:`wire.Estimate` (model field order) as plain values.

    From ``located`` ``(m, K + 4)`` as :meth:`CellClassifier.locate_rows` gives it
    (per row the posterior, the weighted cell centre in metres, the 0-based most
    probable cell and the unknown flag) and the tags ``(robot_id, t)``; the SOM
    fields are ``None`` (the caller fills them in).
    """
    K = snap.centres.shape[0]
    return [
        {
            "cell": int(row[K + 2]) + 1,
            "probabilities": row[:K],
            "position": {"x": row[K], "y": row[K + 1]},
            "unknown": row[K + 3] > 0.0,
            "metric": metric,
            "model_version": snap.version,
            "robot_id": robot_id,
            "t": t,
            "neuron": None,
            "neuron_probabilities": None,
        }
        for row, (robot_id, t) in zip(located.tolist(), tags, strict=True)
    ]


_T = TypeVar("_T")


def _raise_error(answer: _T | BearlocError) -> _T:
    """``answer``, or raise it when it is an error (the single-query face of the per-query answers)."""
    if isinstance(answer, BearlocError):
        raise answer
    return answer
