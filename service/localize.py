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

How queries are answered: the queries of one measure and one frame go, as
they arrived (bearings in their own units, ``None`` for an unseen landmark),
to one compiled call for all of them:

* a cell measure, world frame: the classifier's locator (one more call per
  missing pattern); the SOM part, when the snapshot has one, adds each row's
  neuron columns (a snapshot whose cell statistics define no usable cell
  answers from the SOM alone);
* a cell measure, robot frame: the robot-frame cell part's locator on the
  heading-invariant features (a query that does not see the part's reference
  landmark is refused);
* ``geometric``, either frame: the geometric model's compiled locator (the
  ML position and its covariance, the cells' posterior masses, the heading in
  the robot frame, the unknown test and its reason); the SOM part adds the
  neuron columns, in the robot frame of the bearings turned by the estimated
  heading (the SOM was trained on world-frame bearings).

``auto`` stands for the best held-out measure among those the query's frame
allows (:meth:`Localizer.of`).  Every answer carries ``position_covariance``:
the cell measures' is the covariance of the cell posterior's centres, one
vectorised computation per group; geometric's the kernel's ML covariance.  A
query's answer never depends on the other queries of the call.  Every query
gets its answer or its own error: a wrong number of bearings, an unknown
measure, a part the model lacks, or a refusal of the locator (which is then
located by answering each query of that group alone).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from pydantic_core import to_json

from service import wire
from service.core.bearing_frames import invariant_rows
from service.core.classifier import Locator
from service.core.errors import BearlocError, InvalidInputError, NotReadyError
from service.core.site import Site

# the Estimate's fields as plain values and the answers beside the world-frame cells: part of this one path
from service.localize_parts import (
    UNKNOWN_CELLS,
    Centres,
    covariance_fields,
    geometric_fields,
    neuron_columns,
    som_only_fields,
)
from service.localize_parts import BearingQuery as BearingQuery
from service.localize_parts import EstimateFields as EstimateFields
from service.localize_parts import PositionFields as PositionFields
from service.localize_parts import raw_to_radians as raw_to_radians
from service.snapshot import Snapshot

#: one answer of :meth:`Localizer.answer`: the estimate, or the error that query alone raised
Answer = EstimateFields | BearlocError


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
    """The refusal of a measure name that is neither ``auto`` nor one of :data:`wire.ALL_MEASURES`."""
    return InvalidInputError(
        f"unknown metric {metric!r}; choose auto or one of {list(wire.ALL_MEASURES)}", field="metric"
    )


class _Group:
    """The queries of one measure and frame in one :meth:`Localizer.answer` call: where they are, their bearings
    (the array form, as sent) and whether each is in degrees."""

    __slots__ = ("deg", "idx", "rows")

    def __init__(self) -> None:
        self.idx: list[int] = []
        self.rows: list[list[float | None]] = []
        self.deg: list[bool] = []


class Localizer:
    """Answers localize queries from one snapshot.

    Args:
        snapshot: the model every answer comes from (never changed: snapshots are immutable).
        auto_metric: the measure ``"auto"`` stands for on world-frame queries.
        level: the unknown-place test's false-alarm level (``settings.model.unknown_level``), in ``(0, 1)``.
        site: the site's landmark order, for bearings given by landmark id (``None``: the array form only).
        auto_robot: the measure ``"auto"`` stands for on robot-frame queries (``None``: ``auto_metric``).
    """

    __slots__ = (
        "_K",
        "_cells",
        "_centres",
        "_level",
        "_locators",
        "_n",
        "_site",
        "auto_metric",
        "auto_robot",
        "snapshot",
    )

    def __init__(
        self,
        snapshot: Snapshot,
        auto_metric: str,
        level: float,
        site: Site | None = None,
        auto_robot: str | None = None,
    ) -> None:
        self.snapshot = snapshot
        self.auto_metric = auto_metric
        self.auto_robot = auto_metric if auto_robot is None else auto_robot
        self._level = level
        self._site = site
        self._n = snapshot.world.n_landmarks
        self._centres = Centres(snapshot)
        self._K = self._centres.centres.shape[0]
        self._cells = snapshot.has_cells  # else the SOM part answers alone
        self._locators: dict[tuple[str, bool], Locator] = {}

    @classmethod
    def of(cls, snapshot: Snapshot, default_metric: str, level: float, site: Site | None = None) -> Localizer:
        """The localizer of ``snapshot``: ``auto`` is its training's best held-out measure in each frame
        (``best_metric``, ``best_metric_robot``) where the snapshot can answer it, else ``default_metric`` or
        the measure it can answer."""
        meta = snapshot.meta
        world = [*(wire.MEASURES if snapshot.has_cells or snapshot.som is not None else ())]
        robot = [*(wire.MEASURES if snapshot.robot_cells is not None else ())]
        if snapshot.geometric is not None:
            world.append(wire.GEOMETRIC)
            robot.append(wire.GEOMETRIC)

        def pick(best: object, allowed: list[str]) -> str:
            if best in allowed:
                return str(best)
            return default_metric if default_metric in allowed or not allowed else allowed[0]

        auto = pick(meta.get("best_metric"), world)
        return cls(snapshot, auto, level, site, pick(meta.get("best_metric_robot"), robot))

    def answer(self, queries: Sequence[BearingQuery]) -> list[Answer]:
        """Each query's estimate, or the error it alone raises (in the order of ``queries``).

        Never raises for a query's fault; an error that concerns every query alike
        (no usable cell yet) is each query's answer.  Plain loops: this runs once
        per query on the hot path.
        """
        n, auto, auto_robot = self._n, self.auto_metric, self.auto_robot
        measures = wire.ALL_MEASURES
        answers: list[Answer | None] = [None] * len(queries)
        groups: dict[tuple[str, bool], _Group] = {}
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
            robot = q.frame == "robot"
            metric = q.metric
            if metric == "auto":
                metric = auto_robot if robot else auto
            elif metric not in measures:
                answers[i] = unknown_metric(metric)
                continue
            key = (metric, robot)
            group = groups.get(key)
            if group is None:
                group = groups[key] = _Group()
            group.idx.append(i)
            group.rows.append(bearings)
            group.deg.append(q.unit == "deg")
        for (metric, robot), group in groups.items():
            try:
                fields = self._fields(queries, group, metric, robot)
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

    def _fields(self, queries: Sequence[BearingQuery], group: _Group, metric: str, robot: bool) -> list[EstimateFields]:
        """The estimates of the queries of ``group`` under ``metric`` in the world or the ``robot`` frame."""
        raw = np.array(group.rows, dtype=np.float64)  # None (unseen) -> NaN
        deg = np.array(group.deg, dtype=np.bool_)
        centres = self._centres
        if metric == wire.GEOMETRIC:
            return geometric_fields(self.snapshot, queries, group.idx, raw, deg, robot, self._level)
        som = None if robot else self.snapshot.som
        if robot:
            raw, deg = self._robot_features(raw, deg)
        elif not self._cells:
            if som is None:
                raise NotReadyError(
                    "this model has no world-frame cell part (no world-frame survey): ask metric geometric or auto",
                    field="metric",
                )
            group_queries = [queries[i] for i in group.idx]
            return som_only_fields(self.snapshot, group_queries, raw, deg, metric, self._level, centres)
        K, version = self._K, self.snapshot.version
        cx, cy = centres.middle
        # per row: the posterior [:K], the position [K:K+2], the second moments [K+2:K+5], the cell, unknown
        located = self._locator(metric, robot)(raw, deg, centres.extended)
        out: list[EstimateFields] = []
        for i, row in zip(group.idx, located.tolist(), strict=True):
            q = queries[i]
            x, y = row[K], row[K + 1]
            unknown = row[K + 6] > 0.0
            out.append(
                {
                    "cell": int(row[K + 5]) + 1,
                    "probabilities": row[:K],
                    "position": {"x": x, "y": y},
                    "unknown": unknown,
                    "metric": metric,
                    "model_version": version,
                    "robot_id": q.robot_id,
                    "t": q.t,
                    "neuron": None,
                    "neuron_probabilities": None,
                    "position_covariance": covariance_fields(row[K + 2], row[K + 3], row[K + 4], x - cx, y - cy),
                    "heading": None,
                    "heading_std": None,
                    "unknown_reason": UNKNOWN_CELLS if unknown else None,
                }
            )
        if som is not None:
            P, best, _ = neuron_columns(self.snapshot, raw, deg, metric, self._level)
            for f, neuron, p in zip(out, best, P.tolist(), strict=True):
                f["neuron"], f["neuron_probabilities"] = neuron, p
        return out

    def _robot_features(
        self, raw: NDArray[np.float64], deg: NDArray[np.bool_]
    ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """The heading-invariant features (radians) of robot-frame rows as sent, for the robot-frame cell part;
        refused (field ``bearings``) when the model has no such part or a row does not see its reference."""
        part = self.snapshot.robot_cells
        if part is None:
            raise NotReadyError("this model has no robot-frame cell part: ask metric geometric or auto", field="metric")
        F = np.ascontiguousarray(part.features(raw_to_radians(raw, deg)))
        if not invariant_rows(F).all():
            ids = self._site.landmarks[part.reference].id if self._site is not None else str(part.reference + 1)
            raise InvalidInputError(
                f"the robot-frame cell measures compare every bearing with landmark {ids} (the reference): it must "
                "be seen, with at least one other (or ask metric geometric)",
                field="bearings",
            )
        return F, np.zeros(F.shape[0], dtype=np.bool_)

    def _locator(self, metric: str, robot: bool) -> Locator:
        """The compiled locate call of the world-frame classifier (or the robot-frame part's) for ``metric``."""
        key = (metric, robot)
        locate = self._locators.get(key)
        if locate is None:
            part = self.snapshot.robot_cells
            classifier = part.classifier if robot and part is not None else self.snapshot.classifier
            locate = self._locators[key] = classifier.locator(metric, self._level)
        return locate
