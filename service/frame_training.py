"""Training the parts of a version beyond the world-frame cells: the geometric measure and the robot-frame cells.

:class:`~service.training.Trainer` calls :func:`build_frame_parts` (no threads, no state):

* **geometric** (:func:`~service.core.geometric.train_geometric`): the landmarks' positions learned from the
  newest ``model.geometric_max_observations`` labelled observations that have a position: world-frame ones as
  they are, robot-frame ones turned into world bearings with their heading (a robot-frame one without a heading
  is left out, unless no other is there: then the headings are learned with the landmarks,
  :mod:`service.core.triangulation_heading`).  A survey without positions gives no geometric part, and
  ``notes["geometric"]`` says why: it is not an error.  A site document's landmark x/y are never used, only
  reported beside what was learned.
* **robot_cells**: the three cell measures on heading-invariant features
  (:func:`~service.core.bearing_frames.heading_invariant`) of every labelled observation, whatever its frame;
  the reference landmark is the one seen in the most of them
  (:func:`~service.core.bearing_frames.choose_reference`'s rule, counted chunk by chunk).

Held-out accuracy uses the cell part's seeded split (:func:`~service.streamed_training.held_out_mask`): each
part is fitted once more on the training side and scored on the held-out rows.  ``geometric`` is scored in the
world frame on the held-out world-frame rows (those the cell measures are scored on) and in the robot frame on
every held-out row (a world-frame vector is a robot-frame one seen with heading 0); the robot-frame cell measures
on the features of every held-out row (a row that does not see the reference counts as a miss).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service import wire
from service.core.bearing_frames import heading_invariant, invariant_rows, to_world
from service.core.errors import BearlocError
from service.core.geometric import GeometricModel, train_geometric
from service.core.stats import CellStats
from service.core.world import World
from service.settings import ModelSettings
from service.snapshot import ClassifierOptions, RobotCells
from service.store import ObservationArrays, Store
from service.streamed_training import held_out_mask

#: fewest trusted landmarks the geometric measure needs in the world frame (and in the robot frame)
MIN_LANDMARKS_WORLD, MIN_LANDMARKS_ROBOT = 2, 3

Chunks = Callable[[], Iterable[ObservationArrays]]


@dataclass(frozen=True)
class FrameParts:
    """What :func:`build_frame_parts` built.

    Attributes:
        robot_cells: the robot-frame cell part, or ``None`` (``notes["robot_cells"]`` says why).
        geometric: the geometric measure, or ``None`` (``notes["geometric"]`` says why).
        geometric_report: its train report (learned landmarks, how well determined, noise, difference to the
            site document), or ``None``.
        accuracy: world-frame held-out accuracy of ``geometric`` (the cell measures' is the trainer's).
        accuracy_robot: robot-frame held-out accuracy per measure.
        robot_report: the robot-frame facts for the version's report.
        notes: per part, why it is missing.
    """

    robot_cells: RobotCells | None = None
    geometric: GeometricModel | None = None
    geometric_report: dict[str, Any] | None = None
    accuracy: dict[str, float] = field(default_factory=dict)
    accuracy_robot: dict[str, float] = field(default_factory=dict)
    robot_report: dict[str, Any] = field(default_factory=dict)
    notes: dict[str, str] = field(default_factory=dict)


def build_frame_parts(
    store: Store, world: World, options: ClassifierOptions, settings: ModelSettings, chunks: Chunks, upto: int
) -> FrameParts:
    """The geometric and robot-frame cell parts of the labelled rows up to ``upto`` (``chunks()`` streams them,
    every frame, oldest first), with their held-out accuracy; see the module docs."""
    notes: dict[str, str] = {}
    robot_cells, robot_train, reference, n_rows = _robot_cells(world, options, settings, chunks, notes)
    geometric, geo_train, geo_report = _geometric(store, world, settings, upto, notes)
    accuracy: dict[str, float] = {}
    accuracy_robot: dict[str, float] = {}
    n_world, n_all = _held_out(settings, chunks, robot_train, geo_train, accuracy, accuracy_robot)
    robot_report: dict[str, Any] = {"n_observations": n_rows, "n_held_out": n_all, "accuracy": accuracy_robot}
    if reference is not None:
        robot_report["reference"] = reference
    if geo_report is not None:
        geo_report["n_held_out"] = n_world
    return FrameParts(robot_cells, geometric, geo_report, accuracy, accuracy_robot, robot_report, notes)


def _robot_cells(
    world: World, options: ClassifierOptions, settings: ModelSettings, chunks: Chunks, notes: dict[str, str]
) -> tuple[RobotCells | None, RobotCells | None, int | None, int]:
    """``(part, part fitted on the training side, reference, labelled rows)``: two streamed passes (the
    reference, then the features' statistics)."""
    L = world.n_landmarks
    seen = np.zeros(L, dtype=np.int64)
    n_rows = 0
    for chunk in chunks():
        seen += np.count_nonzero(~np.isnan(chunk.X), axis=0)
        n_rows += len(chunk)
    if L < 2 or n_rows == 0:
        notes["robot_cells"] = (
            "no robot-frame cell part: heading-invariant features need at least 2 landmarks"
            if L < 2
            else "no robot-frame cell part: no labelled observations"
        )
        return None, None, None, n_rows
    reference = int(np.argmax(seen))
    stats = train = CellStats.empty(world.n_cells, L - 1)
    for chunk in chunks():
        F = heading_invariant(chunk.X, reference)
        ok = invariant_rows(F)
        if not ok.any():
            continue
        keep = ok & ~held_out_mask(chunk.ids, settings.holdout_fraction, settings.holdout_seed)
        stats = stats.update(F[ok], chunk.cells[ok])
        if keep.any():
            train = train.update(F[keep], chunk.cells[keep])
    part = RobotCells.build(reference, stats, options)
    if not part.classifier.fitted_.any_usable:
        notes["robot_cells"] = (
            f"no robot-frame cell part: no cell has model.min_samples={options.min_samples} labelled observations "
            f"that see the reference landmark {reference + 1} and the others"
        )
        return None, None, reference, n_rows
    trained = RobotCells.build(reference, train, options)
    return part, trained if trained.classifier.fitted_.any_usable else None, reference, n_rows


def _geometric(
    store: Store, world: World, settings: ModelSettings, upto: int, notes: dict[str, str]
) -> tuple[GeometricModel | None, GeometricModel | None, dict[str, Any] | None]:
    """``(model, model fitted on the training side, its report)`` from the labelled rows with a position."""
    data = store.observation_arrays(
        world.n_landmarks, upto_id=upto, labelled=True, positioned=True, newest=settings.geometric_max_observations
    )
    posed = ~data.robot | np.isfinite(data.headings)
    frame = "world"
    if np.count_nonzero(posed) < 3 and np.count_nonzero(~posed) >= 3:
        posed, frame = ~posed, "robot"  # robot-frame rows without headings only: learned with the landmarks
    n_robot = int(np.count_nonzero(data.robot & posed))
    if np.count_nonzero(posed) < 3:
        notes["geometric"] = (
            f"no geometric part: {int(np.count_nonzero(posed))} labelled observations with a position; the "
            "landmarks are learned from bearings at known positions"
        )
        return None, None, None
    X = data.X[posed] if frame == "robot" else _world_bearings(data.X[posed], data.robot[posed], data.headings[posed])
    positions = data.positions[posed]
    try:
        training = train_geometric(X, positions, world, frame=frame)
    except BearlocError as exc:
        notes["geometric"] = f"no geometric part: {exc.message}"
        return None, None, None
    report = dict(training.report)
    report["n_robot_frame"] = n_robot
    report["headings"] = "learned" if frame == "robot" else "given"
    model = training.model
    if int(np.count_nonzero(model.usable)) < MIN_LANDMARKS_WORLD:
        why = "; ".join(f"landmark {j + 1}: {w}" for j, w in enumerate(training.triangulation.why) if w)
        notes["geometric"] = (
            f"no geometric part: {int(np.count_nonzero(model.usable))} landmarks well determined, "
            f"at least {MIN_LANDMARKS_WORLD} needed ({why})"
        )
        return None, None, report
    if int(np.count_nonzero(model.usable)) < MIN_LANDMARKS_ROBOT:
        notes["geometric"] = f"fewer than {MIN_LANDMARKS_ROBOT} landmarks well determined: no robot-frame answers"
    hold = held_out_mask(data.ids[posed], settings.holdout_fraction, settings.holdout_seed)
    held_out_model: GeometricModel | None = None
    if np.count_nonzero(~hold) >= 3 and hold.any():
        try:
            side = train_geometric(X[~hold], positions[~hold], world, frame=frame).model
        except BearlocError:
            side = None
        if side is not None and np.count_nonzero(side.usable) >= MIN_LANDMARKS_WORLD:
            held_out_model = side
    return model, held_out_model, report


def _world_bearings(
    X: NDArray[np.float64], robot: NDArray[np.bool_], headings: NDArray[np.float64]
) -> NDArray[np.float64]:
    """World-frame bearings of rows ``X`` (robot-frame rows turned with their heading; the others as they are)."""
    if not robot.any():
        return X
    out = X.copy()
    out[robot] = to_world(X[robot], headings[robot])
    return out


def _held_out(
    settings: ModelSettings,
    chunks: Chunks,
    robot_train: RobotCells | None,
    geo_train: GeometricModel | None,
    accuracy: dict[str, float],
    accuracy_robot: dict[str, float],
) -> tuple[int, int]:
    """Score the training-side parts on the held-out rows (one streamed pass), filling ``accuracy`` (geometric,
    world frame) and ``accuracy_robot``; ``(held-out world-frame rows, held-out rows)``."""
    if robot_train is None and geo_train is None:
        return 0, 0
    names = [*(wire.MEASURES if robot_train is not None else ()), *([wire.GEOMETRIC] if geo_train else [])]
    hits_robot = dict.fromkeys(names, 0)
    hits_world = n_world = n_all = 0
    for chunk in chunks():
        hold = held_out_mask(chunk.ids, settings.holdout_fraction, settings.holdout_seed)
        if not hold.any():
            continue
        X, cells, robot = chunk.X[hold], chunk.cells[hold], chunk.robot[hold]
        n_all += len(cells)
        n_world += int(np.count_nonzero(~robot))
        if robot_train is not None:
            F = robot_train.features(X)
            ok = invariant_rows(F)
            if ok.any():
                for metric in wire.MEASURES:
                    predicted = robot_train.classifier.predict(F[ok], metric)
                    hits_robot[metric] += int(np.count_nonzero(predicted == cells[ok]))
        if geo_train is not None:
            hits_robot[wire.GEOMETRIC] += int(np.count_nonzero(geo_train.locate(X, "robot").cell == cells))
            if (~robot).any():
                answer = geo_train.locate(X[~robot], "world")
                hits_world += int(np.count_nonzero(answer.cell == cells[~robot]))
    if n_all:
        accuracy_robot.update({name: hits / n_all for name, hits in hits_robot.items()})
    if geo_train is not None and n_world:
        accuracy[wire.GEOMETRIC] = hits_world / n_world
    return n_world, n_all
