"""The answer to one localize query in one flat pass: from the validated query to the answer's JSON bytes.

Both front doors answer most requests one query at a time (a REST ``POST
/localize`` with one query; a zenoh ``get`` on ``bearloc/localize`` when the
worker keeps up), and on a loaded two-core machine the cost of such an answer
is mostly the code and data it touches, fetched again for every query
(``bench/zenoh_footprint.py``).  :class:`OneQueryAnswerer` therefore answers the
common case — every landmark seen, a snapshot without a SOM part — with no
grouping, no per-row tags and no intermediate lists: one compiled call
(:func:`~service.core.chart_kernel.locate_rows`, through
:meth:`CellClassifier.all_seen_locator
<service.core.classifier.CellClassifier.all_seen_locator>`) and one
pydantic-core serialisation.

The zenoh worker also answers the few queries it finds waiting together
(:meth:`OneQueryAnswerer.answer_each`): the same pass over several rows, one
compiled call for all of them.

Its bytes are exactly those of the engine's general path for the same query
(``tests/api/test_localize_json.py`` and ``tests/api/test_one_query.py`` hold
the two to it); every other query (a landmark unseen, the wrong number of
bearings, a measure the model cannot answer yet, a SOM part) gets ``None``, and
the engine answers it the general way, with the same errors as ever.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from pydantic_core import to_json

from service import wire
from service.core.errors import BearlocError
from service.core.metrics import Locate
from service.snapshot import Snapshot

#: ``deg`` argument of the compiled call for a query in radians / in degrees, shared by every call (the kernel
#: only reads it; it stays writable because the kernel's one signature takes a writable array)
_UNIT_IS_DEG = {"rad": np.zeros(1, np.bool_), "deg": np.ones(1, np.bool_)}


class OneQueryAnswerer:
    """Answers single localize queries from one snapshot, as the engine's general path would, or declines.

    Args:
        snapshot: the model the answers come from; the answerer is only valid while it is the active one
            (the engine keeps one answerer per snapshot and compares identities).
        auto_metric: the measure ``"auto"`` stands for on this snapshot.
        level: the unknown-place test's level (``settings.model.unknown_level``), in ``(0, 1)``.
    """

    __slots__ = ("_K", "_auto", "_centres", "_direct", "_level", "_locators", "_n", "_out_shape", "_usable", "snapshot")

    def __init__(self, snapshot: Snapshot, auto_metric: str, level: float) -> None:
        self.snapshot = snapshot
        self._auto = auto_metric
        self._level = level
        self._n = snapshot.world.n_landmarks
        centres = self._centres = snapshot.centres
        K, d = centres.shape
        self._K = K
        self._out_shape = (1, K + d + 2)
        self._locators: dict[str, Locate] = {}
        # a SOM part adds neuron fields, and a model without usable cells answers from the SOM alone
        self._usable = snapshot.som is None and snapshot.has_cells
        # the compiled entry point checks dtypes only: the centres passed on every call must be (K, d) C float64
        self._direct = centres.ndim == 2 and centres.dtype == np.float64 and centres.flags.c_contiguous

    def answer(self, q: wire.AnyLocalizeQuery) -> bytes | None:
        """``q``'s :class:`wire.Estimate` as JSON bytes (those of the engine's general path), or ``None`` when
        this path does not answer it (see the module docstring): the general path then answers or refuses."""
        bearings = q.bearings
        if len(bearings) != self._n:
            return None
        metric = self._auto if q.metric == "auto" else q.metric
        locate = self._locators.get(metric)  # the cache read inline: this runs once per query
        if locate is None:
            locate = self._locator(metric)
            if locate is None:
                return None
        out = np.empty(self._out_shape)
        # bearings as sent, None (unseen) -> NaN; a NaN or an infinity leaves the row unanswered (count 1)
        if locate(np.array([bearings], dtype=np.float64), _UNIT_IS_DEG[q.unit], self._centres, out):
            return None
        return _estimate_json(out[0].tolist(), self._K, metric, self.snapshot.version, q.robot_id)

    def answer_each(self, queries: Sequence[wire.AnyLocalizeQuery]) -> list[bytes | None]:
        """Each query's :meth:`answer`, from one compiled call over all the rows this pass answers.

        The pass takes the queries of the right length whose measure is that of
        the first such query (the zenoh worker's group: one robot fleet, one
        measure); each of the others, and each row the kernel leaves unanswered
        (an unseen landmark, a NaN or an infinity), gets ``None`` for the general
        path.  A row's answer does not depend on the other rows, so each query
        gets the bytes it would get alone.
        """
        n = self._n
        auto = self._auto
        metric: str | None = None
        rows: list[Sequence[float | None]] = []
        deg: list[bool] = []
        taken: list[int] = []  # index in queries of each row
        for i, q in enumerate(queries):  # plain loop: this runs per group on the worker's hot path
            if len(q.bearings) == n:
                m = auto if q.metric == "auto" else q.metric
                if metric is None:
                    metric = m
                if m == metric:
                    rows.append(q.bearings)
                    deg.append(q.unit == "deg")
                    taken.append(i)
        bodies: list[bytes | None] = [None] * len(queries)
        if metric is None:
            return bodies
        locate = self._locator(metric)
        if locate is None:
            return bodies
        out = np.empty((len(rows), self._out_shape[1]))
        # rows as sent, None (unseen) -> NaN: such a row, or one with an infinity, is left with cell -1
        locate(np.array(rows, dtype=np.float64), np.array(deg, dtype=np.bool_), self._centres, out)
        K, version = self._K, self.snapshot.version
        for i, row in zip(taken, out.tolist(), strict=True):
            if row[K + 2] >= 0.0:
                bodies[i] = _estimate_json(row, K, metric, version, queries[i].robot_id)
        return bodies

    def _locator(self, metric: str) -> Locate | None:
        """The compiled all-seen call of ``metric`` (made once, then kept), or ``None`` when this path does not
        answer ``metric`` (a SOM part, or a measure the classifier refuses: the general path words the error)."""
        locate = self._locators.get(metric)
        if locate is not None:
            return locate
        if not self._usable or metric not in wire.MEASURES:
            return None
        # direct: answer() and answer_each() build every argument with the kernel's exact types
        # (2-D C float64 rows and output, 1-D bool units)
        try:
            locate = self.snapshot.classifier.all_seen_locator(metric, self._level, direct=self._direct)
        except BearlocError:
            return None
        self._locators[metric] = locate
        return locate


def _estimate_json(row: list[float], K: int, metric: str, version: int, robot_id: str | None) -> bytes:
    """The :class:`wire.Estimate` JSON of one answered row of the locate kernel's output (``K`` cells: the posterior,
    the weighted centre x and y, the 0-based cell, the unknown flag), in the model's field order and float format."""
    return to_json(
        {
            "cell": int(row[K + 2]) + 1,
            "probabilities": row[:K],
            "position": {"x": row[K], "y": row[K + 1]},
            "unknown": row[K + 3] > 0.0,
            "metric": metric,
            "model_version": version,
            "robot_id": robot_id,
            "t": None,
            "neuron": None,
            "neuron_probabilities": None,
        },
        inf_nan_mode="null",
    )
