"""Training: build a new model version of the world from the stored observations (no threads, no state).

:meth:`Trainer.build` reads the store up to its newest observation and builds
every part the data allows: ``cells`` (per-cell statistics of the labelled
observations, streamed in chunks so memory stays bounded by one chunk),
``graph`` (the geodesic graph over observations that see every landmark, one
stream per robot) and ``som`` (a SOM with the graph's metric).  It returns an
unstored :class:`~service.snapshot.Snapshot` whose metadata holds the report
(held-out accuracy and confusion per measure, counts per cell, why a part is
missing); storing and activating it is the engine's job.

No silent bad answers: the metadata records which cells the cell part cannot
predict (``uncovered``, 1-based, and ``coverage``, the share of cells it can;
a SOM-only model covers none), and training logs a warning when a cell is
uncovered.  The walk graph learns from consecutive observations only, so every
robot's stream must pass the walk test first
(:mod:`service.core.graph_walk_check`): a survey posted in random order,
robots interleaved under one id, a robot that stands still are left out of the
graph, and ``notes`` (in the report and the train answer) says why.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service import wire
from service.core.classifier import CellClassifier
from service.core.errors import BearlocError, InvalidInputError, NotReadyError
from service.core.graph import GeodesicGraph, build_graph
from service.core.graph_walk_check import MAX_STEP_SCALE_SPREAD, check_streams, relative_step_scales
from service.core.som_model import SomModel
from service.core.world import World
from service.frame_training import FrameParts, build_frame_parts
from service.settings import Settings
from service.snapshot import ClassifierOptions, Snapshot
from service.som_summary import som_summary
from service.store import ObservationArrays, Store
from service.streamed_training import LabelledPass, accumulate, held_out_confusion
from service.unlabelled_training import build_unlabelled_part, with_unlabelled

#: when accuracies tie, the simpler measure wins
_MEASURE_ORDER: tuple[str, ...] = wire.ALL_MEASURES

log = logging.getLogger(__name__)

#: fewest rows a robot needs among the graph's observations for its stream to count (the walk metric learns its
#: step statistics from consecutive rows)
MIN_STREAM_ROWS = 3


@dataclass(frozen=True)
class _GraphRows:
    """The stored rows a graph was built from, in vertex order: raw bearings ``(n, L)``, cells ``(n,)`` (0 = none),
    positions ``(n, 2)`` (NaN = none)."""

    X: NDArray[np.float64]
    cells: NDArray[np.int64]
    positions: NDArray[np.float64]


@dataclass(frozen=True)
class _GraphPart:
    """What :meth:`Trainer._graph` found: the graph (or ``None`` and why not), its rows, and the robots whose
    streams failed the walk test (robot id -> why), whether or not a graph was built from the others."""

    graph: GeodesicGraph | None
    note: str | None
    rows: _GraphRows | None
    left_out: dict[str, str]
    uneven: str | None = None


def coverage_of(usable: NDArray[np.bool_]) -> tuple[list[int], float]:
    """``(uncovered, coverage)`` of a classifier's ``usable_ (n_cells,)``: the 1-based cells it cannot predict
    (too few labelled observations), and the share of cells it can, 0..1."""
    uncovered = [int(c) + 1 for c in np.flatnonzero(~np.asarray(usable, dtype=bool))]
    n = int(np.asarray(usable).size)
    return uncovered, (n - len(uncovered)) / n if n else 0.0


def _cell_list(cells: list[int], limit: int = 12) -> str:
    """``"1, 2, 3 ... (84 cells)"``: a cell list short enough for one log line."""
    shown = ", ".join(map(str, cells[:limit]))
    return f"{shown}, ... ({len(cells)} cells)" if len(cells) > limit else shown


def best_measure(accuracy: dict[str, float], available: list[str], default: str) -> str:
    """The measure of ``available`` with the best held-out ``accuracy`` (on a tie the simpler one); ``default``
    when none of them has one (or the first available one, when ``default`` is not)."""
    scored = [m for m in available if m in accuracy]
    if scored:
        return max(scored, key=lambda m: (accuracy[m], -_MEASURE_ORDER.index(m)))
    return default if default in available or not available else available[0]


def _world_rows(chunks: Iterator[ObservationArrays]) -> Iterator[ObservationArrays]:
    """The world-frame rows of ``chunks`` (the world-frame cell part learns from those alone)."""
    for chunk in chunks:
        if chunk.robot.any():
            chunk = chunk.subset(~chunk.robot)
        if len(chunk):
            yield chunk


def warm_graph(graph: GeodesicGraph) -> None:
    """Compute a graph's lazily cached all-pairs distances now, before readers share it."""
    _ = graph.distances_


class Trainer:
    """Builds model versions of ``world`` from ``store`` under ``settings``."""

    def __init__(self, store: Store, settings: Settings, world: World, options: ClassifierOptions) -> None:
        self.store = store
        self.settings = settings
        self.world = world
        self.options = options

    def labelled_chunks(self, *, after_id: int = 0, upto_id: int | None = None) -> Iterator[ObservationArrays]:
        """Labelled rows of this world, ``after_id < id <= upto_id``, oldest first, ``model.read_chunk_rows`` a time."""
        return self.store.iter_observation_arrays(
            self.world.n_landmarks,
            chunk_rows=self.settings.model.read_chunk_rows,
            after_id=after_id,
            upto_id=upto_id,
            labelled=True,
        )

    def build(self) -> Snapshot:
        """A new, unstored version from every stored observation (watermark = the newest one's id).

        NotReadyError (409) when neither a cell model nor a SOM can be built, saying why.
        """
        upto = self.store.max_observation_id()
        labelled = self._labelled_pass(upto)  # streamed: memory bounded by one chunk, whatever is stored
        stats, n_labelled = labelled.stats, labelled.n_rows
        usable = self.options.build(stats).usable_ if n_labelled > 0 else np.zeros(self.world.n_cells, dtype=bool)
        cells_ok = bool(usable.any())
        part = self._graph(upto)
        graph, graph_note, rows = part.graph, part.note, part.rows
        som, som_note = self._som(graph, rows)
        frames = build_frame_parts(
            self.store,
            self.world,
            self.options,
            self.settings.model,
            lambda: self.labelled_chunks(upto_id=upto),
            upto,
        )
        if frames.geometric is None:  # no survey with positions fixes the landmarks: learn them from the walks
            frames = with_unlabelled(frames, build_unlabelled_part(self.store, self.world, self.settings.graph, upto))
        if not cells_ok and som is None and frames.robot_cells is None and frames.geometric is None:
            raise self._not_enough(labelled, graph_note or som_note)
        if cells_ok:
            report = self._held_out_report(labelled, upto)
        else:
            what = "SOM" if som is not None else "the robot-frame and geometric parts"
            report = {"n_train": 0, "n_held_out": 0, "note": f"no cell model (too few labelled rows): {what} only"}
        accuracy: dict[str, float] = {**report.get("accuracy", {}), **frames.accuracy}
        report["accuracy"] = accuracy
        best, best_robot = self._auto(cells_ok, som is not None, frames, accuracy)
        report["counts"] = stats.counts.astype(int).tolist()
        report["robot_frame"] = frames.robot_report
        if frames.geometric_report is not None:
            report["geometric"] = frames.geometric_report
        uncovered, coverage = coverage_of(usable)  # a SOM-only model: no usable cell, coverage 0
        notes: dict[str, str] = dict(frames.notes)
        if graph_note:
            report["graph"] = notes["graph"] = graph_note
        elif part.left_out:
            notes["graph"] = "left out of the graph: " + "; ".join(
                f"robot {r!r}: {w}" for r, w in part.left_out.items()
            )
        if part.left_out:
            report["graph_left_out"] = part.left_out
            log.warning("training: %s", notes["graph"])
        if part.uneven:
            notes["graph"] = f"{notes['graph']}; {part.uneven}" if "graph" in notes else part.uneven
            log.warning("training: %s", part.uneven)
        if uncovered:
            notes["cells"] = (
                f"{len(uncovered)} of {self.world.n_cells} cells have too few labelled observations "
                f"(model.min_samples={self.options.min_samples}) to be predicted: {_cell_list(uncovered)}"
            )
            log.warning(
                "model trained with coverage %.1f%%: %s; estimates there go to other cells",
                100 * coverage,
                notes["cells"],
            )
        if som is not None:
            report["som"] = {k: v for k, v in som_summary(som).items() if k != "neurons"}
        elif som_note and graph is not None:
            report["som"] = {"note": som_note}
        meta: dict[str, Any] = {
            "created": time.time(),
            "n_observations": n_labelled,
            "accuracy": accuracy,
            "best_metric": best,
            "accuracy_robot": frames.accuracy_robot,
            "best_metric_robot": best_robot,
            "watermark": upto,
            "world": self.world.name,
            "report": report,
            "uncovered": uncovered,
            "coverage": coverage,
            "notes": notes,
        }
        if som is not None:
            meta["som"] = som_summary(som)
        return Snapshot.build(
            self.world,
            stats,
            self.options,
            graph=graph,
            som=som,
            robot_cells=frames.robot_cells,
            geometric=frames.geometric,
            meta=meta,
        )

    def _auto(self, cells: bool, som: bool, frames: FrameParts, accuracy: dict[str, float]) -> tuple[str, str]:
        """What ``auto`` stands for in the world and the robot frame: the best held-out measure of those the
        version can answer in that frame (a SOM-only model answers Mahalanobis on its neurons; with a geometric
        part learned without labels, and no held-out accuracy to choose by, the geometric measure)."""
        default = self.settings.model.default_metric
        geometric = [wire.GEOMETRIC] if frames.geometric is not None else []
        unlabelled = bool((frames.geometric_report or {}).get("learned_without_labels"))
        som_first = ["mahalanobis", *geometric] if not unlabelled else [*geometric, "mahalanobis"]
        world = [*wire.MEASURES, *geometric] if cells else som_first if som else geometric
        best = best_measure(accuracy, world, default if cells else world[0] if world else default)
        robot = [*wire.MEASURES, *geometric] if frames.robot_cells is not None else geometric
        return best, best_measure(frames.accuracy_robot, robot, default)

    def _not_enough(self, labelled: LabelledPass, no_som: str | None) -> NotReadyError:
        """Why no version can be built: too few labelled rows (which landmarks are never seen), and no SOM."""
        stats, n_labelled = labelled.stats, labelled.n_rows
        why_no_som = f"; no SOM either ({no_som})"
        if n_labelled == 0:
            return NotReadyError(
                "no labelled observations stored yet (send observations with a position or cell)" + why_no_som
            )
        never = [j + 1 for j in range(stats.n_landmarks) if not stats.seen_counts[:, j].any()]
        blind = f"; landmark {', '.join(map(str, never))} is seen in none of them" if never else ""
        return NotReadyError(
            f"not enough labelled observations: no cell has model.min_samples={self.options.min_samples} "
            f"of every landmark and landmark pair yet; {n_labelled} labelled rows stored{blind}" + why_no_som
        )

    def _labelled_pass(self, upto: int) -> LabelledPass:
        """Statistics of every labelled row up to ``upto`` and of the training side of the held-out split.

        A row is held out when a seeded hash of its row id falls below
        ``model.holdout_fraction`` (:func:`service.streamed_training.held_out_mask`,
        seed ``model.holdout_seed``): reproducible, and decidable chunk by chunk.
        """
        m = self.settings.model
        return accumulate(
            _world_rows(self.labelled_chunks(upto_id=upto)),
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
        o = self.options
        clf = CellClassifier.from_stats(labelled.train_stats, reg=o.reg, min_samples=o.min_samples, priors=o.priors)
        m = self.settings.model
        try:
            matrices = held_out_confusion(
                clf,
                _world_rows(self.labelled_chunks(upto_id=upto)),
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

    def _graph(self, upto: int) -> _GraphPart:
        """Build the geodesic graph part from stored observations when allowed (see :class:`_GraphPart`).

        Vertices are the newest ``graph.max_observations`` observations that see
        every landmark (labelled or not), grouped into one stream per robot, in
        the order of the robot's ``t`` when every one of its rows carries one
        (ties and robots without ``t`` in the order the rows were stored: with
        several ingest workers that order may differ from the robot's); labelled
        positions give the metre scale when ``graph.step`` is unset.  The walk
        method learns from consecutive rows, so each stream must pass the walk
        test (:func:`~service.core.graph_walk_check.check_stream`); the others
        are left out and named, and with too few rows left there is no graph.
        """
        gs = self.settings.graph
        if not gs.enabled:
            return _GraphPart(None, "graph disabled in settings", None, {})
        # only the rows used: SQLite filters complete rows and stops after the newest max_observations
        data = self.store.observation_arrays(
            self.world.n_landmarks, upto_id=upto, complete=True, newest=gs.max_observations, frame="world"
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
            return _GraphPart(None, note, None, {})
        robots = sorted({data.robot_ids[i] for i in complete})
        index = {r: k for k, r in enumerate(robots)}
        segments = np.array([index[data.robot_ids[i]] for i in complete], dtype=np.int64)
        order = np.lexsort((complete, stream_time(data.t[complete], segments), segments))  # one stream per robot
        rows, segments = complete[order], segments[order]
        left_out: dict[str, str] = {}
        if gs.method == "walk":  # the other methods do not read the rows' order
            checks = check_streams(data.X[rows], segments)  # streams in segment order: robots[k] is checks[k]
            left_out = {robots[k]: c.reason() for k, c in enumerate(checks) if not c.is_walk}
            walking = np.array([c.is_walk for c in checks], dtype=bool)
            rows, segments = rows[walking[segments]], segments[walking[segments]]
            if rows.size < gs.min_observations:
                why = "; ".join(f"robot {r!r}: {w}" for r, w in left_out.items())
                note = (
                    f"no walk to learn the graph from: {rows.size} observations of robots that walk "
                    f"< graph.min_observations={gs.min_observations}; left out {why}"
                )
                return _GraphPart(None, note, None, left_out)
        try:
            graph = build_graph(
                data.X[rows], segments=segments, positions=data.positions[rows], method=gs.method, step=gs.step
            )
        except InvalidInputError as exc:  # data the graph method cannot use: the other parts still train
            return _GraphPart(None, f"no graph: {exc.message}", None, left_out)
        warm_graph(graph)
        uneven = _uneven_steps(data.X[rows], segments, [robots[k] for k in np.unique(segments)])
        graph_rows = _GraphRows(data.X[rows], data.cells[rows], data.positions[rows])
        return _GraphPart(graph, None, graph_rows, left_out, uneven if gs.method == "walk" else None)

    def _som(self, graph: GeodesicGraph | None, rows: _GraphRows | None) -> tuple[SomModel | None, str | None]:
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
        o = self.options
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
                reg=o.reg,
                min_samples=o.min_samples,
                priors=o.priors,
            )
        except BearlocError as exc:
            return None, f"no SOM: {exc.message}"
        if not som.classifier.fitted_.any_usable:
            return None, f"no SOM neuron has model.min_samples={o.min_samples} training rows"
        return som, None


def _uneven_steps(X: NDArray[np.float64], segments: NDArray[np.int64], robots: list[str]) -> str | None:
    """The warning when the graph's streams (``robots``, one per segment in order) step at lengths more than
    :data:`~service.core.graph_walk_check.MAX_STEP_SCALE_SPREAD` apart, else ``None``."""
    if len(robots) < 2:
        return None
    scales = relative_step_scales(X, segments)
    finite = scales[np.isfinite(scales)]
    if finite.size < 2 or finite.max() <= MAX_STEP_SCALE_SPREAD * finite.min():
        return None
    each = ", ".join(f"{r!r} {s:.2g}" for r, s in zip(robots, scales, strict=True) if np.isfinite(s))
    return (
        f"the robots' steps differ in length (each robot's step over the others' where they meet: {each}); "
        "the walk metric evens them out where the streams meet, but distances may still be off by a quarter: "
        "build the graph from robots that walk alike"
    )


def stream_time(t: NDArray[np.float64], segments: NDArray[np.int64]) -> NDArray[np.float64]:
    """The key that orders each stream's rows (after its segment): the robot's ``t`` where every row of that
    segment has a finite one, else 0 (the rows then keep the order they were stored in). ``(m,)`` seconds."""
    timeless = np.unique(segments[~np.isfinite(t)])
    return np.where(np.isin(segments, timeless), 0.0, t)
