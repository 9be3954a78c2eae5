"""The geometric part learned without labels, in the service: landmarks and paths from the robots' stored walks.

:class:`~service.training.Trainer` asks for it when no surveyed geometric part
could be built (no labelled observation with a position, or too few to fix the
landmarks): :func:`build_unlabelled_part` reads the newest :data:`MAX_ROWS`
world-frame observations (robot-frame ones, without headings, only when there is
no world-frame one: the map is then learned with every row's heading), groups them
into one stream per robot, in the order of the robot's ``t`` where every one of
its rows carries one, and calls :func:`~service.core.unlabelled.train_unlabelled`:

* a stream is in **time order** when every row has a ``t`` and its complete rows
  pass the walk test (:func:`~service.core.graph_walk_check.check_stream`); only
  those feed the walk model, which takes the metre scale from ``graph.step`` when
  it is set;
* the site's **frame** comes from labelled positions where at least two are
  stored, else from the site document's landmark x/y where at least two are
  given, else from the room's extent (the report's ``frame_from`` says which);
* fewer than :data:`MIN_ROWS` observations build no part: below that the map's
  shape is loose (``notes["geometric"]`` says so, as for any missing part).

The report is the one of :func:`~service.core.unlabelled_report.unlabelled_report`
(``learned_without_labels: true``), with each robot's stream.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from service.core.errors import BearlocError
from service.core.geometric import GeometricModel
from service.core.graph_walk_check import check_stream
from service.core.unlabelled import train_unlabelled
from service.core.world import World
from service.frame_training import FrameParts
from service.settings import GraphSettings
from service.store import ObservationArrays, Store

log = logging.getLogger(__name__)

#: the newest observations the map is learned from (5,000 train in a few seconds)
MAX_ROWS = 10_000
#: fewest observations (seeing at least 2 landmarks) for a map learned without labels
MIN_ROWS = 1000
#: fewest complete rows of a stream for the walk test to judge its order
MIN_ORDER_ROWS = 50


@dataclass(frozen=True)
class UnlabelledPart:
    """What :func:`build_unlabelled_part` built: the model and its report, or ``None`` and why not."""

    model: GeometricModel | None
    report: dict[str, Any] | None
    note: str | None


def _rows(store: Store, world: World, upto: int) -> tuple[ObservationArrays, str]:
    """The rows to learn from and their bearing frame."""
    data = store.observation_arrays(world.n_landmarks, upto_id=upto, newest=MAX_ROWS, frame="world")
    if len(data) == 0:
        robot = store.observation_arrays(world.n_landmarks, upto_id=upto, newest=MAX_ROWS, frame="robot")
        if len(robot):
            return robot, "robot"
    return data, "world"


def _streams(data: ObservationArrays) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str], dict[str, Any]]:
    """``(order, segments, ordered, robots, summary)``: the rows grouped by robot (``order`` the row indices
    stream after stream, each in its time order), each stream's time-order flag, and per robot what was found."""
    robots = sorted(set(data.robot_ids))
    index = {r: k for k, r in enumerate(robots)}
    seg = np.array([index[r] for r in data.robot_ids], dtype=np.int64)
    timed = np.array([bool(np.isfinite(data.t[seg == k]).all()) for k in range(len(robots))], dtype=np.bool_)
    t = np.where(timed[seg], data.t, 0.0)
    order = np.lexsort((np.arange(len(data)), t, seg))
    seg_sorted = seg[order]
    ordered = np.zeros(len(robots), dtype=np.bool_)
    summary: dict[str, Any] = {}
    counts = Counter(data.robot_ids)
    for k, robot in enumerate(robots):
        rows = order[seg_sorted == k]
        complete = rows[np.isfinite(data.X[rows]).all(axis=1)]
        why = None
        if not timed[k]:
            why = "some rows carry no t"
        elif complete.size < MIN_ORDER_ROWS:
            why = f"{complete.size} complete rows, the walk test needs {MIN_ORDER_ROWS}"
        else:
            check = check_stream(data.X[complete])
            ordered[k] = check.is_walk
            why = None if check.is_walk else check.reason()
        summary[robot] = {"rows": counts[robot], "time_order": bool(ordered[k]), "why_not": why}
    return order, seg_sorted, ordered, robots, summary


def build_unlabelled_part(store: Store, world: World, graph: GraphSettings, upto: int) -> UnlabelledPart:
    """The geometric part from the stored observations up to ``upto`` without labels; see the module docs."""
    data, frame = _rows(store, world, upto)
    seen2 = np.count_nonzero(np.isfinite(data.X), axis=1) >= (3 if frame == "robot" else 2)
    if int(seen2.sum()) < MIN_ROWS:
        return UnlabelledPart(
            None,
            None,
            f"no geometric part learned without labels either: {int(seen2.sum())} observations seeing "
            f"{'3' if frame == 'robot' else '2'} landmarks, at least {MIN_ROWS} needed",
        )
    data = data.subset(seen2)
    order, segments, ordered, _robots, summary = _streams(data)
    labels = data.positions[order]
    started = time.perf_counter()
    try:
        fit = train_unlabelled(
            data.X[order],
            world,
            frame=frame,
            segments=segments,
            ordered=ordered,
            step=graph.step,
            labels=labels if np.isfinite(labels).all(axis=1).any() else None,
            frame_from="auto",
        )
    except BearlocError as exc:
        return UnlabelledPart(None, None, f"no geometric part learned without labels: {exc.message}")
    except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:  # an optional part: the others still train
        log.warning("training: the geometric part without labels failed", exc_info=True)
        return UnlabelledPart(None, None, f"no geometric part learned without labels: the fit failed ({exc})")
    report = dict(fit.report)
    report["streams"] = summary
    report["seconds"] = time.perf_counter() - started
    log.info(
        "geometric part learned without labels from %d observations in %.1f s (frame from %s)",
        len(data),
        report["seconds"],
        report["frame_from"],
    )
    return UnlabelledPart(fit.model, report, None)


def with_unlabelled(frames: FrameParts, part: UnlabelledPart) -> FrameParts:
    """``frames`` with the geometric part learned without labels (when ``part`` has one), and the note saying
    what was learned or why nothing was."""
    notes = dict(frames.notes)
    if part.model is None or part.report is None:
        surveyed = notes.get("geometric")
        notes["geometric"] = f"{surveyed}; {part.note}" if surveyed and part.note else part.note or surveyed or ""
        return replace(frames, notes=notes)
    notes["geometric"] = (
        f"learned without labels from {part.report['n_observations']} observations "
        f"(the site's frame from {part.report['frame_from']})"
    )
    return replace(frames, geometric=part.model, geometric_report=part.report, notes=notes)
