"""Immutable model snapshots: world + per-cell classifier + optional graph + metadata.

A :class:`Snapshot` is never changed after it is built.  The engine answers
every query from the one snapshot it holds; training, activation and online
updates build a *new* snapshot and swap a single reference, so a reader never
takes a lock and never sees half a model.

Serialisation is one ``.npz`` archive of plain numeric/unicode arrays, read
back with ``np.load(..., allow_pickle=False)`` (no pickle anywhere a file is
read).  Array names are namespaced: ``world.*``, ``cells.*`` (the
:class:`~service.core.stats.CellStats` arrays), ``graph.*`` (the geodesic
graph's own ``to_arrays``), ``som.*`` (the optional SOM part's
:meth:`~service.core.som_model.SomModel.to_arrays`, which needs the graph),
``geometric.*`` (the optional geometric measure's
:meth:`~service.core.geometric.GeometricModel.to_arrays`), ``robot_cells.*``
(the optional robot-frame cell part: its reference landmark and the
statistics of its heading-invariant features) and ``meta.json`` (the metadata
as a unicode scalar).

A snapshot always holds cell statistics, but they may define no usable cell
(a model trained from unlabelled data only): then ``has_cells`` is false and
the SOM part answers alone.
"""

from __future__ import annotations

import io
import json
import time
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from service.core.bearing_frames import heading_invariant
from service.core.classifier import CellClassifier
from service.core.errors import InvalidInputError
from service.core.geometric import GeometricModel
from service.core.graph import GeodesicGraph
from service.core.som_model import SomModel
from service.core.stats import CellStats
from service.core.world import World

#: model parts a snapshot may hold, as listed in ``ModelInfo.parts``
PART_CELLS = "cells"
PART_GRAPH = "graph"
PART_SOM = "som"
PART_ROBOT_CELLS = "robot_cells"
PART_GEOMETRIC = "geometric"


def _priors(value: object) -> Literal["uniform", "counts"]:
    if value == "counts":
        return "counts"
    if value == "uniform":
        return "uniform"
    raise InvalidInputError(f"unknown prior rule {value!r} in model metadata", field="version")


@dataclass(frozen=True)
class ClassifierOptions:
    """Options every classifier of a snapshot is built with (recorded in the metadata)."""

    reg: float
    min_samples: int
    priors: Literal["uniform", "counts"] = "uniform"

    def build(self, stats: CellStats) -> CellClassifier:
        """A classifier over ``stats`` with these options, its derived model computed now (not on first query)."""
        clf = CellClassifier.from_stats(stats, reg=self.reg, min_samples=self.min_samples, priors=self.priors)
        _ = clf.fitted_  # build the per-measure scorers once, before any reader can share the object
        return clf


@dataclass(frozen=True)
class RobotCells:
    """The robot-frame cell part: the three cell measures on heading-invariant features
    (:func:`~service.core.bearing_frames.heading_invariant`: each bearing minus the ``reference`` landmark's), trained
    from labelled observations of either frame; it answers robot-frame queries to the cell measures.

    Attributes:
        reference: the reference landmark (0-based), fixed for the version.
        stats: per-cell statistics of the ``L - 1`` features.
        classifier: built from them (treated as read-only).
    """

    reference: int
    stats: CellStats
    classifier: CellClassifier

    @classmethod
    def build(cls, reference: int, stats: CellStats, options: ClassifierOptions) -> RobotCells:
        """The part of ``stats`` with a freshly built classifier."""
        return cls(reference, stats, options.build(stats))

    def features(self, X: NDArray[np.float64]) -> NDArray[np.float64]:
        """The features of bearings ``X`` ``(m, L)`` (radians, either frame, NaN = unseen): ``(m, L - 1)``."""
        return heading_invariant(X, self.reference)

    def to_arrays(self) -> dict[str, NDArray[Any]]:
        """Plain arrays: the reference and the statistics."""
        return {"reference": np.array([self.reference], dtype=np.int64), **self.stats.to_arrays()}

    @classmethod
    def from_arrays(cls, arrays: dict[str, NDArray[Any]], options: ClassifierOptions) -> RobotCells:
        """Inverse of :meth:`to_arrays`."""
        stats = CellStats.from_arrays({k: v for k, v in arrays.items() if k != "reference"})
        return cls.build(int(arrays["reference"].reshape(-1)[0]), stats, options)


@dataclass(frozen=True)
class Snapshot:
    """One immutable model: what the engine answers from.

    Attributes:
        version: stored model version (0 before it is stored).
        world: the room, cells and landmarks the model was trained for.
        stats: per-cell statistics; ``classifier`` is built from them.
        classifier: the per-cell classifier (treated as read-only).
        options: how ``classifier`` was built from ``stats``.
        graph: the geodesic graph, or ``None`` when the model has none.
        meta: JSON-able facts: ``created``, ``n_observations``, ``accuracy``
            (held-out, per measure), ``best_metric``, ``watermark`` (id of the
            newest observation the trained version saw), ``report``...
        online: labelled observations folded in online since training.
        applied_through: id of the newest observation folded in (training or online).
        som: the SOM part (on ``graph``), or ``None``.
        robot_cells: the robot-frame cell part, or ``None``.
        geometric: the geometric measure, or ``None`` (no labelled observation with a usable position).
    """

    version: int
    world: World
    stats: CellStats
    classifier: CellClassifier
    options: ClassifierOptions
    graph: GeodesicGraph | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    online: int = 0
    applied_through: int = 0
    som: SomModel | None = None
    robot_cells: RobotCells | None = None
    geometric: GeometricModel | None = None
    centres: NDArray[np.float64] = field(init=False, repr=False)
    has_cells: bool = field(init=False, repr=False)

    def __post_init__(self) -> None:
        centres = self.world.cell_centres()
        centres.setflags(write=False)
        object.__setattr__(self, "centres", centres)
        # whether the cell statistics define at least one usable cell (else the SOM part answers alone)
        object.__setattr__(self, "has_cells", self.classifier.fitted_.any_usable)

    @classmethod
    def build(
        cls,
        world: World,
        stats: CellStats,
        options: ClassifierOptions,
        *,
        graph: GeodesicGraph | None = None,
        som: SomModel | None = None,
        robot_cells: RobotCells | None = None,
        geometric: GeometricModel | None = None,
        meta: dict[str, Any] | None = None,
        version: int = 0,
    ) -> Snapshot:
        """A snapshot of ``stats`` (and the optional parts) with a freshly built classifier."""
        if som is not None and graph is None:
            raise InvalidInputError("a SOM part needs the graph it was fit on", field="som")
        m = dict(meta or {})
        m.setdefault("created", time.time())
        m["reg"], m["min_samples"], m["priors"] = options.reg, options.min_samples, options.priors
        watermark = int(m.get("watermark", 0))
        snap = cls(
            version, world, stats, options.build(stats), options, graph, m, 0, watermark, som, robot_cells, geometric
        )
        m["parts"] = snap.parts
        return snap

    # -- derived snapshots ---------------------------------------------------------------

    @property
    def parts(self) -> list[str]:
        """Which model parts this snapshot holds, e.g. ``["cells", "robot_cells", "geometric", "graph", "som"]``."""
        robot_cells = self.robot_cells is not None and self.robot_cells.classifier.fitted_.any_usable
        return (
            ([PART_CELLS] if self.has_cells else [])
            + ([PART_ROBOT_CELLS] if robot_cells else [])
            + ([PART_GEOMETRIC] if self.geometric is not None else [])
            + ([PART_GRAPH] if self.graph is not None else [])
            + ([PART_SOM] if self.som is not None else [])
        )

    @property
    def watermark(self) -> int:
        """Id of the newest observation the trained version saw (online updates start after it)."""
        return int(self.meta.get("watermark", 0))

    def with_version(self, version: int) -> Snapshot:
        """The same model, numbered ``version`` (after it has been stored)."""
        return replace(self, version=version)

    def with_online(
        self, stats: CellStats, added: int, applied_through: int, robot_stats: CellStats | None = None
    ) -> Snapshot:
        """The same version with online-updated ``stats`` (and the robot-frame part's ``robot_stats``; ``added``
        more observations)."""
        robot_cells = self.robot_cells
        if robot_cells is not None and robot_stats is not None:
            robot_cells = RobotCells.build(robot_cells.reference, robot_stats, self.options)
        return replace(
            self,
            stats=stats,
            classifier=self.options.build(stats),
            online=self.online + added,
            applied_through=applied_through,
            robot_cells=robot_cells,
        )

    # -- npz ---------------------------------------------------------------------------------

    def to_npz_bytes(self) -> bytes:
        """The trained model (world, statistics, graph, metadata) as npz bytes (no pickled objects)."""
        arrays: dict[str, NDArray[Any]] = {
            "world.size": np.array([self.world.width, self.world.height], dtype=np.float64),
            "world.grid": np.array([self.world.rows, self.world.cols], dtype=np.int64),
            "world.landmarks": np.asarray(self.world.landmarks, dtype=np.float64),
            "world.name": np.array(self.world.name),
            "meta.json": np.array(json.dumps(self.meta)),
        }
        arrays.update({f"cells.{k}": v for k, v in self.stats.to_arrays().items()})
        if self.graph is not None:
            arrays.update({f"graph.{k}": np.asarray(v) for k, v in self.graph.to_arrays().items()})
        if self.som is not None:
            arrays.update({f"som.{k}": np.asarray(v) for k, v in self.som.to_arrays().items()})
        if self.robot_cells is not None:
            arrays.update({f"robot_cells.{k}": np.asarray(v) for k, v in self.robot_cells.to_arrays().items()})
        if self.geometric is not None:
            arrays.update({f"geometric.{k}": v for k, v in self.geometric.to_arrays().items()})
        buf = io.BytesIO()
        np.savez(buf, **arrays)  # type: ignore[arg-type]
        return buf.getvalue()

    @classmethod
    def from_npz_bytes(cls, blob: bytes, *, version: int) -> Snapshot:
        """Inverse of :meth:`to_npz_bytes`; raises :class:`InvalidInputError` on a malformed archive."""
        try:
            with np.load(io.BytesIO(blob), allow_pickle=False) as npz:
                arrays = {name: npz[name] for name in npz.files}
        except (ValueError, OSError, KeyError) as exc:
            raise InvalidInputError(f"model blob is not a valid npz archive: {exc}", field="version") from None
        try:
            width, height = (float(v) for v in arrays["world.size"])
            rows, cols = (int(v) for v in arrays["world.grid"])
            world = World(width, height, rows, cols, arrays["world.landmarks"], str(arrays["world.name"]))
            meta = json.loads(str(arrays["meta.json"]))
        except KeyError as exc:
            raise InvalidInputError(f"model blob lacks {exc}", field="version") from None
        stats = CellStats.from_arrays({k[len("cells.") :]: v for k, v in arrays.items() if k.startswith("cells.")})
        graph_arrays = {k[len("graph.") :]: v for k, v in arrays.items() if k.startswith("graph.")}
        graph = GeodesicGraph.from_arrays(graph_arrays) if graph_arrays else None
        options = ClassifierOptions(
            reg=float(meta["reg"]), min_samples=int(meta["min_samples"]), priors=_priors(meta.get("priors", "uniform"))
        )
        som_arrays = {k[len("som.") :]: v for k, v in arrays.items() if k.startswith("som.")}
        som = None
        if som_arrays:
            if graph is None:
                raise InvalidInputError("model blob has a SOM part but no graph", field="version")
            som = SomModel.from_arrays(
                som_arrays, graph, reg=options.reg, min_samples=options.min_samples, priors=options.priors
            )
        robot_arrays = _part(arrays, "robot_cells.")
        robot_cells = RobotCells.from_arrays(robot_arrays, options) if robot_arrays else None
        geometric_arrays = _part(arrays, "geometric.")
        geometric = GeometricModel.from_arrays(geometric_arrays) if geometric_arrays else None
        return cls.build(
            world,
            stats,
            options,
            graph=graph,
            som=som,
            robot_cells=robot_cells,
            geometric=geometric,
            meta=meta,
            version=version,
        )


def _part(arrays: dict[str, NDArray[Any]], prefix: str) -> dict[str, NDArray[Any]]:
    """The arrays named ``prefix*``, without the prefix."""
    return {k[len(prefix) :]: v for k, v in arrays.items() if k.startswith(prefix)}
