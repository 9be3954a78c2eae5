"""The walk graph's streams follow each robot's ``t``, not the order its rows happened to be stored in.

Engines over real SQLite files, trained on a survey plus one robot's random
walk.  With several zenoh ingest workers a robot's observations can be stored
out of order; a graph built in storage order would join places that are not
one step apart.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from service import wire
from service.engine import Engine
from service.store import Store
from tests.api.servers import settings_for, survey, walk


def _graph_arrays(db: Path, walk_rows: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """Train an engine on a survey and ``walk_rows`` stored in the given order; its graph part as arrays."""
    store = Store(db)
    engine = Engine(store, settings_for(db, graph={"som": False}))
    engine.start()
    try:
        engine.observe_many([wire.Observation.model_validate(o) for o in survey(30)])
        engine.observe_many([wire.Observation.model_validate(o) for o in walk_rows])
        engine.train(wire.TrainRequest())
        snap = engine.snapshot
        assert snap is not None and snap.graph is not None
        return snap.graph.to_arrays()
    finally:
        engine.close()
        store.close()


def _same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)


def test_a_stream_stored_out_of_order_is_ordered_by_its_time(tmp_path: Path) -> None:
    rows = walk(300)
    shuffled = [rows[i] for i in np.random.default_rng(4).permutation(len(rows))]
    in_order = _graph_arrays(tmp_path / "in_order.db", rows)
    assert _same(_graph_arrays(tmp_path / "shuffled.db", shuffled), in_order)
    # without t the stored order is all there is: the shuffled stream gives another graph
    timeless = [{k: v for k, v in o.items() if k != "t"} for o in shuffled]
    assert not _same(_graph_arrays(tmp_path / "timeless.db", timeless), in_order)


def test_a_robot_with_a_row_without_time_keeps_its_stored_order() -> None:
    from service.training import stream_time

    segments = np.array([0, 0, 1, 1, 1])
    t = np.array([2.0, 1.0, 7.0, np.nan, 5.0])  # robot 1 has a row without t: its rows keep the stored order
    assert stream_time(t, segments).tolist() == [2.0, 1.0, 0.0, 0.0, 0.0]
