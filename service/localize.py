"""The one localize path: from validated bearing queries to Estimates, and the one serialiser of an Estimate.

Every localize answer the service gives goes through :meth:`Localizer.answer`:
a REST ``POST /localize`` (one query or a batch), a zenoh ``get`` on the
localize key (one query, or the few a worker finds waiting), the estimate put
for each ingested observation, and the SOM columns of each of those.  One
:class:`Localizer` belongs to one immutable :class:`~service.snapshot.Snapshot`
(the engine makes a new one when it installs a new snapshot), so it can keep
the snapshot's compiled locate calls without a lock.

An answer is an :class:`EstimateFields` dict (the fields of
:class:`wire.Estimate`, in its field order, as plain values); :func:`estimate_json`
writes its bytes (the bytes of ``wire.Estimate.model_dump_json()``) and
:func:`estimate_model` makes the model where one is wanted.

How queries are answered: the queries of one measure go, as they arrived
(bearings in their own units, ``None`` for an unseen landmark), to the
classifier's locator, one compiled call for all of them (one per missing
pattern); the SOM part, when the snapshot has one, adds each row's neuron
columns (a snapshot whose cell statistics define no usable cell answers from
the SOM alone).  A query's answer never depends on the other queries of the
call.  Every query gets its answer or its own error: a wrong number of
bearings, an unknown measure, or a refusal of the classifier (which is then
located by answering each query of that measure alone).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, TypedDict

import numpy as np
from numpy.typing import NDArray
from pydantic_core import to_json

from service import wire
from service.core.classifier import Locator
from service.core.errors import BearlocError, InvalidInputError
from service.core.site import Site
from service.snapshot import Snapshot


class PositionFields(TypedDict):
    """A :class:`wire.Position` as plain values: metres in the room frame."""

    x: float
    y: float


class EstimateFields(TypedDict):
    """The fields of a :class:`wire.Estimate` as plain values, in the model's field order (see its docs)."""

    cell: int | None
    probabilities: list[float] | None
    position: PositionFields | None
    unknown: bool
    metric: str
    model_version: int
    robot_id: str | None
    t: float | None
    neuron: int | None
    neuron_probabilities: list[float] | None


#: one answer of :meth:`Localizer.answer`: the estimate, or the error that query alone raised
Answer = EstimateFields | BearlocError


class BearingQuery(Protocol):
    """What the localizer reads of a query: a :class:`wire.LocalizeQuery` or a :class:`wire.Observation`
    (whose ``metric`` is always ``"auto"`` and whose robot time ``t`` goes into its estimate)."""

    @property
    def bearings(self) -> wire.Bearings: ...

    @property
    def unit(self) -> str: ...

    @property
    def metric(self) -> str: ...

    @property
    def robot_id(self) -> str | None: ...

    @property
    def t(self) -> float | None: ...


def estimate_json(fields: EstimateFields) -> bytes:
    """The JSON bytes of an estimate: those of ``wire.Estimate.model_dump_json()`` for the same fields
    (pydantic-core's serialiser; NaN and infinities as ``null``, like the model's default)."""
    return to_json(fields, inf_nan_mode="null")


def estimate_model(fields: EstimateFields) -> wire.Estimate:
    """The :class:`wire.Estimate` of ``fields`` (for callers that want the model, e.g. the dashboard)."""
    return wire.Estimate.model_validate(fields)


def batch_json(answers: Sequence[bytes | BearlocError], prefix: str = "queries") -> bytes:
    """The JSON bytes of a :class:`wire.EstimateBatch` of ``answers`` (each an :func:`estimate_json`), or raise the
    first query's error, its field named ``{prefix}.{i}.{field}`` (a batch is answered whole or refused)."""
    for i, answer in enumerate(answers):
        if isinstance(answer, BearlocError):
            raise type(answer)(answer.message, field=f"{prefix}.{i}.{answer.field or 'bearings'}")
    return b'{"estimates":[' + b",".join(answers) + b"]}"  # type: ignore[arg-type]  # no errors left


def wrong_length(n_landmarks: int, got: int, field: str = "bearings") -> InvalidInputError:
    """The refusal of a bearing vector of ``got`` values where the model has ``n_landmarks`` (422 at ``field``)."""
    return InvalidInputError(f"expected {n_landmarks} bearings (one per landmark), got {got}", field=field)


def unknown_metric(metric: str) -> InvalidInputError:
    """The refusal of a measure name that is neither ``auto`` nor one of :data:`wire.MEASURES`."""
    return InvalidInputError(f"unknown metric {metric!r}; choose auto or one of {list(wire.MEASURES)}", field="metric")


def raw_to_radians(raw: NDArray[np.float64], deg: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Bearings as sent ``(m, L)`` (NaN = unseen; row ``i`` in degrees where ``deg[i]``) in radians wrapped to
    ``[-pi, pi)``, bit for bit :func:`wire.to_radians` of each row."""
    a = raw.copy()
    if deg.any():
        a[deg] = np.deg2rad(a[deg])
    return np.mod(a + np.pi, 2 * np.pi) - np.pi


class _Group:
    """The queries of one measure in one :meth:`Localizer.answer` call: where they are, their bearings (the
    array form, as sent) and whether each is in degrees."""

    __slots__ = ("deg", "idx", "rows")

    def __init__(self) -> None:
        self.idx: list[int] = []
        self.rows: list[list[float | None]] = []
        self.deg: list[bool] = []


class Localizer:
    """Answers localize queries from one snapshot.

    Args:
        snapshot: the model every answer comes from (never changed: snapshots are immutable).
        auto_metric: the measure ``"auto"`` stands for on this snapshot (its best held-out measure).
        level: the unknown-place test's false-alarm level (``settings.model.unknown_level``), in ``(0, 1)``.
        site: the site's landmark order, for bearings given by landmark id (``None``: the array form only).
    """

    __slots__ = ("_K", "_cells", "_centres", "_level", "_locators", "_n", "_site", "auto_metric", "snapshot")

    def __init__(self, snapshot: Snapshot, auto_metric: str, level: float, site: Site | None = None) -> None:
        self.snapshot = snapshot
        self.auto_metric = auto_metric
        self._level = level
        self._site = site
        self._n = snapshot.world.n_landmarks
        self._centres = np.ascontiguousarray(snapshot.centres)
        self._K = self._centres.shape[0]
        self._cells = snapshot.has_cells  # else the SOM part answers alone
        self._locators: dict[str, Locator] = {}

    def answer(self, queries: Sequence[BearingQuery]) -> list[Answer]:
        """Each query's estimate, or the error it alone raises (in the order of ``queries``).

        Never raises for a query's fault; an error that concerns every query alike
        (no usable cell yet) is each query's answer.  Plain loops: this runs once
        per query on the hot path.
        """
        n, auto = self._n, self.auto_metric
        answers: list[Answer | None] = [None] * len(queries)
        groups: dict[str, _Group] = {}
        for i, q in enumerate(queries):
            bearings = q.bearings
            if type(bearings) is not list:
                try:
                    bearings = self._in_site_order(bearings)
                except InvalidInputError as e:
                    answers[i] = e
                    continue
            if len(bearings) != n:
                answers[i] = wrong_length(n, len(bearings))
                continue
            metric = q.metric
            if metric == "auto":
                metric = auto
            elif metric not in wire.MEASURES:
                answers[i] = unknown_metric(metric)
                continue
            group = groups.get(metric)
            if group is None:
                group = groups[metric] = _Group()
            group.idx.append(i)
            group.rows.append(bearings)
            group.deg.append(q.unit == "deg")
        for metric, group in groups.items():
            try:
                fields = self._fields(queries, group, metric)
            except BearlocError as e:  # a query at fault: each answered alone, for its own answer or reason
                if len(group.idx) == 1:
                    answers[group.idx[0]] = e
                    continue
                for i in group.idx:
                    answers[i] = self.answer([queries[i]])[0]
                continue
            for i, f in zip(group.idx, fields, strict=True):
                answers[i] = f
        return answers  # type: ignore[return-value]  # every slot is filled

    def _in_site_order(self, bearings: wire.Bearings) -> list[float | None]:
        """Bearings by landmark id in the site's landmark order (InvalidInputError for an id it does not have)."""
        if self._site is None:
            raise InvalidInputError("bearings by landmark id need the site's landmark ids", field="bearings")
        return self._site.bearing_list(bearings)

    def _fields(self, queries: Sequence[BearingQuery], group: _Group, metric: str) -> list[EstimateFields]:
        """The estimates of the queries of ``group`` under ``metric``."""
        raw = np.array(group.rows, dtype=np.float64)  # None (unseen) -> NaN
        deg = np.array(group.deg, dtype=np.bool_)
        som = self.snapshot.som
        if not self._cells:
            assert som is not None, "a snapshot without usable cells has a SOM part"
            return self._som_only([queries[i] for i in group.idx], raw_to_radians(raw, deg), metric)
        K, version = self._K, self.snapshot.version
        located = self._locator(metric)(raw, deg, self._centres).tolist()
        out: list[EstimateFields] = []
        for i, row in zip(group.idx, located, strict=True):
            q = queries[i]
            out.append(
                {
                    "cell": int(row[K + 2]) + 1,
                    "probabilities": row[:K],
                    "position": {"x": row[K], "y": row[K + 1]},
                    "unknown": row[K + 3] > 0.0,
                    "metric": metric,
                    "model_version": version,
                    "robot_id": q.robot_id,
                    "t": q.t,
                    "neuron": None,
                    "neuron_probabilities": None,
                }
            )
        if som is not None:
            P, _ = som.neuron_proba(raw_to_radians(raw, deg), metric, self._level)
            best = (np.argmax(P, axis=1) + 1).tolist()
            for f, neuron, p in zip(out, best, P.tolist(), strict=True):
                f["neuron"], f["neuron_probabilities"] = neuron, p
        return out

    def _som_only(self, group: list[BearingQuery], X: NDArray[np.float64], metric: str) -> list[EstimateFields]:
        """Estimates from the SOM part alone, for radians ``X`` ``(m, L)`` (the snapshot has no usable cells).

        ``unknown`` is the chi-square test on the best neuron.  With a calibration
        (training rows that carried a position or cell) ``cell``, ``probabilities``
        and ``position`` come from it: the calibrated neurons' centroids weighted
        by probability, or the cell centres weighted by cell probability when the
        calibration had cells but no positions; without one they are ``None``.
        """
        som = self.snapshot.som
        assert som is not None
        P, unknown = som.neuron_proba(X, metric, self._level)
        best = (np.argmax(P, axis=1) + 1).tolist()
        cells: list[list[float]] | None = None
        pos: list[list[float]] | None = None
        if som.has_calibration:
            C, xy = som.cell_estimate(P)
            cells, pos = C.tolist(), (C @ self._centres if xy is None else xy).tolist()
        out: list[EstimateFields] = []
        for i, q in enumerate(group):
            out.append(
                {
                    "cell": None if cells is None else int(np.argmax(cells[i])) + 1,
                    "probabilities": None if cells is None else cells[i],
                    "position": None if pos is None else {"x": pos[i][0], "y": pos[i][1]},
                    "unknown": bool(unknown[i]),
                    "metric": metric,
                    "model_version": self.snapshot.version,
                    "robot_id": q.robot_id,
                    "t": q.t,
                    "neuron": best[i],
                    "neuron_probabilities": P[i].tolist(),
                }
            )
        return out

    def _locator(self, metric: str) -> Locator:
        """The classifier's compiled locate call for ``metric`` at this localizer's level, made once."""
        locate = self._locators.get(metric)
        if locate is None:
            locate = self._locators[metric] = self.snapshot.classifier.locator(metric, self._level)
        return locate
