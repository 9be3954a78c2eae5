"""The one wire schema: pydantic models shared by REST, zenoh, client and sim_robot.

Every message that crosses a process boundary is one of these models, encoded
as JSON (the bodies of zenoh queries and samples included), so the REST API and
the zenoh API accept and return exactly the same documents.

Input rules, decided once here and documented in the README:

* ``bearings`` is a list of numbers or ``null``; ``null`` means "landmark not
  seen" and is marginalised out by the models.  ``NaN``/``Infinity`` literals
  are refused (422 / ``reply_err``): an unseen landmark is said with ``null``.
* ``unit`` is ``"rad"`` (default) or ``"deg"``.  Values must lie in
  ``[-2pi, 2pi]`` rad or ``[-360, 360]`` deg and are wrapped to ``[-pi, pi)``;
  anything larger is refused as out of range (it is almost always degrees sent
  as radians).
* At most :data:`MAX_LANDMARKS` bearings and :data:`MAX_BATCH` items a batch;
  the front doors refuse bodies over :data:`MAX_PAYLOAD_BYTES`.
* ``robot_id`` is 1-64 characters of ``[A-Za-z0-9_.-]`` so it is always a
  single, literal chunk of a zenoh key expression.
* ``frame`` is ``"world"`` (default: absolute bearings) or ``"robot"`` (from the
  robot's own heading); ``heading`` (radians, within ``[-2pi, 2pi]``) belongs to a
  robot-frame observation with a ``position`` only.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, StrictBool, ValidationError
from pydantic_core import InitErrorDetails, PydanticCustomError

# the bearing checks and conversions, the validation errors as clients read them, and the zenoh key functions:
# part of the one wire schema
from service.wire_bearings import LIMITS, array_form, raise_bearing_errors, seen_and_within
from service.wire_bearings import Bearings as Bearings
from service.wire_bearings import rows_to_radians as rows_to_radians
from service.wire_bearings import to_radians as to_radians
from service.wire_errors import errors_without_union_tags as errors_without_union_tags
from service.wire_errors import first_complaint as first_complaint
from service.wire_keys import DEFAULT_PREFIX as DEFAULT_PREFIX
from service.wire_keys import distance_key as distance_key
from service.wire_keys import estimate_key as estimate_key
from service.wire_keys import localize_key as localize_key
from service.wire_keys import models_key as models_key
from service.wire_keys import observation_key as observation_key
from service.wire_keys import observation_wildcard as observation_wildcard
from service.wire_keys import owner_key as owner_key
from service.wire_keys import owner_wildcard as owner_wildcard
from service.wire_keys import replica_key as replica_key
from service.wire_keys import rest_key as rest_key
from service.wire_keys import robot_id_from_key as robot_id_from_key
from service.wire_keys import robot_liveliness_key as robot_liveliness_key
from service.wire_keys import robot_liveliness_wildcard as robot_liveliness_wildcard
from service.wire_keys import service_liveliness_key as service_liveliness_key
from service.wire_keys import site_from_key as site_from_key
from service.wire_keys import site_prefix as site_prefix

MAX_LANDMARKS = 64
MAX_BATCH = 10_000
MAX_PAYLOAD_BYTES = 1 << 20
ROBOT_ID_PATTERN = r"^[A-Za-z0-9_.\-]{1,64}$"

Unit = Literal["rad", "deg"]
Metric = Literal["auto", "euclidean", "naive_bayes", "mahalanobis", "geometric"]
#: the three cell measures (per-cell Gaussians on the bearings, or in the robot frame on heading-invariant features)
MEASURES: tuple[str, ...] = ("euclidean", "naive_bayes", "mahalanobis")
#: the fourth measure: landmark positions learned from the survey, then the maximum-likelihood position
GEOMETRIC = "geometric"
#: every measure a query may name besides ``auto``
ALL_MEASURES: tuple[str, ...] = (*MEASURES, GEOMETRIC)
#: the frame of a bearing vector: from the room's x axis (``world``) or from the robot's own heading (``robot``)
Frame = Literal["world", "robot"]
FRAMES: tuple[str, ...] = ("world", "robot")
#: a heading (radians, world frame): within [-2pi, 2pi] as bearings in radians, wrapped by the service
Heading = Annotated[float, Field(allow_inf_nan=False, strict=True, ge=-2.0 * math.pi, le=2.0 * math.pi)]

RobotId = Annotated[str, Field(pattern=ROBOT_ID_PATTERN, description="robot name: 1-64 of [A-Za-z0-9_.-]")]
# strict: a JSON true/false or "1.5" is not a bearing (lax mode would coerce it to a number)
Bearing = Annotated[float | None, Field(allow_inf_nan=False, strict=True)]
#: a landmark id: one literal chunk of a key expression, as robot ids are
LandmarkId = Annotated[str, Field(pattern=ROBOT_ID_PATTERN)]
#: bearings as an array in the site's landmark order (null = not seen), or an object by landmark id (an id
#: left out or null = not seen); a plain pydantic-core union, so the common array costs no Python call
#: (``wire_errors.errors_without_union_tags`` takes the union's member tags out of the error locations)
BearingList = Annotated[
    Annotated[list[Bearing], Field(min_length=1, max_length=MAX_LANDMARKS)]
    | Annotated[dict[LandmarkId, Bearing], Field(min_length=1, max_length=MAX_LANDMARKS)],
    Field(
        description=(
            "bearing to each landmark in `unit`: an array in the site's landmark order (null = not seen), "
            "or an object {landmark id: bearing} (an id left out or null = not seen)"
        )
    ),
]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Position(_Model):
    """A point on the ground, metres in the room frame."""

    x: float = Field(allow_inf_nan=False, strict=True)
    y: float = Field(allow_inf_nan=False, strict=True)


class _Bearings(_Model):
    bearings: BearingList
    unit: Unit = "rad"
    frame: Frame = Field(
        default="world",
        description="world: absolute bearings (from the room's x axis); robot: counter-clockwise from the robot's "
        "own heading (no compass needed)",
    )

    def model_post_init(self, __context: object) -> None:
        # one Python call per message for both checks (a field validator would be a second one); the common
        # case (every landmark seen, all within range) is decided here without a further call
        if not seen_and_within(self.bearings, LIMITS[self.unit]):
            raise_bearing_errors(self, self.unit, ("bearings",), need_seen=True)

    def radians(self) -> NDArray[np.float64]:
        """Bearings (the array form) in radians wrapped to ``[-pi, pi)``, NaN where unseen; ``(n_landmarks,)``."""
        return to_radians(array_form(self.bearings, "bearings"), self.unit)


class Observation(_Bearings):
    """One bearing vector seen by a robot, optionally with the truth (survey mode)."""

    robot_id: RobotId
    t: float | None = Field(default=None, allow_inf_nan=False, strict=True, description="robot time, seconds")
    position: Position | None = Field(default=None, description="true position when known (survey)")
    cell: int | None = Field(default=None, ge=1, strict=True, description="true 1-based cell when known")
    heading: Heading | None = Field(
        default=None,
        description="true heading when known (survey in the robot frame), radians, world frame; only with "
        "frame robot and a position",
    )

    #: the measure an observation's estimate is made with (the model's best one)
    metric: ClassVar[str] = "auto"

    def model_post_init(self, __context: object) -> None:
        super().model_post_init(__context)
        if self.heading is not None and (self.frame != "robot" or self.position is None):
            why = "heading: only a robot-frame observation with a position carries one (frame robot)"
            raise ValidationError.from_exception_data(
                type(self).__name__,
                [
                    InitErrorDetails(
                        type=PydanticCustomError("heading_without_pose", why), loc=("heading",), input=self.heading
                    )
                ],
            )


class ObservationBatch(_Model):
    """Several observations in one message."""

    observations: list[Observation] = Field(min_length=1, max_length=MAX_BATCH)


class Accepted(_Model):
    """Answer to an ingest: how many observations were durably stored."""

    accepted: int


class LocalizeQuery(_Bearings):
    """Ask which cell a bearing vector was seen in."""

    metric: Metric = "auto"
    robot_id: RobotId | None = None

    #: a query carries no robot time (its estimate's ``t`` is null)
    t: ClassVar[None] = None


def may_be_batch(body: bytes) -> bool:
    """Whether a ``/localize`` body mentions ``"queries"``, so it may be a :class:`LocalizeBatch`; one that does not
    is a single :class:`LocalizeQuery` or invalid.  ``bytes.find``, not ``in``: ``bytes.__contains__`` first tries
    its argument as an integer and raises and clears a ``TypeError`` on every call (both front doors run this per
    request)."""
    return body.find(b'"queries"') >= 0


class LocalizeBatch(_Model):
    """Several localize queries answered in order."""

    queries: list[LocalizeQuery] = Field(min_length=1, max_length=MAX_BATCH)


class Estimate(_Model):
    """Where the service thinks a bearing vector was seen.

    ``cell``, ``probabilities`` and ``position`` are null only for a model with
    no labelled data at all (a SOM-only model without calibration): then the
    answer is the SOM neuron alone, a place the service recognises but cannot
    put on the map.
    """

    cell: int | None = Field(description="most probable cell, 1-based (null: neuron-only model, or no estimate)")
    probabilities: list[float] | None = Field(
        description="P(cell | bearings); index 0 is cell 1; sums to 1 (null: neuron-only model)"
    )
    position: Position | None = Field(
        description=(
            "probability-weighted mean of cell centres (SOM-only model: of the neurons' surveyed centroids), "
            "metres (null: neuron-only model)"
        )
    )
    unknown: bool = Field(description="true when the vector fits no cell (chi-square test on the best cell)")
    metric: str = Field(description="the measure actually used")
    model_version: int
    robot_id: str | None = None
    t: float | None = None
    neuron: int | None = Field(
        default=None, description="most probable SOM neuron, 1-based, numbered row by row (null: model has no SOM)"
    )
    neuron_probabilities: list[float] | None = Field(
        default=None, description="P(neuron | bearings) under `metric`; index 0 is neuron 1 (null: model has no SOM)"
    )
    position_covariance: list[list[float]] | None = Field(
        default=None,
        description="[[sxx, sxy], [sxy, syy]] of `position`, m^2: the cell measures' the covariance of the cell "
        "posterior's centres, geometric's the maximum-likelihood covariance (null: no position, or not determined)",
    )
    heading: float | None = Field(
        default=None, description="the robot's heading, radians, world frame, in (-pi, pi] (geometric, robot frame)"
    )
    heading_std: float | None = Field(default=None, description="its standard deviation, radians")
    unknown_reason: str | None = Field(default=None, description="why `unknown` is true (null when it is not)")


class EstimateBatch(_Model):
    """Answers to a :class:`LocalizeBatch`, in the same order."""

    estimates: list[Estimate]


class DistanceQuery(_Model):
    """Ask for the geodesic distance between two bearing vectors."""

    a: BearingList
    b: BearingList
    unit: Unit = "rad"

    def model_post_init(self, __context: object) -> None:
        raise_bearing_errors(self, self.unit, ("a", "b"))

    def radians(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(a, b)`` in radians, wrapped, NaN where unseen; each ``(n_landmarks,)``."""
        return to_radians(array_form(self.a, "a"), self.unit), to_radians(array_form(self.b, "b"), self.unit)


class PathVertex(_Model):
    """One vertex on a geodesic path through the training graph."""

    id: int = Field(description="vertex id in the graph (the path lists graph vertices only, not the query points)")
    bearings: list[float | None] = Field(description="the vertex's bearing vector, radians")
    position: Position | None = Field(default=None, description="true position when the training data had it")


class DistanceAnswer(_Model):
    """Geodesic distance on the bearing manifold, with the path that realises it."""

    distance: float
    unit: Literal["m", "steps"]
    path: list[PathVertex]
    model_version: int | None = None


class ModelInfo(_Model):
    """One trained model version."""

    version: int
    created: float = Field(description="unix time, seconds")
    active: bool
    parts: list[str] = Field(description="what it holds, e.g. ['cells', 'graph', 'som']")
    n_observations: int
    accuracy: dict[str, float] = Field(default_factory=dict, description="held-out accuracy per measure")
    uncovered: list[int] = Field(
        default_factory=list,
        description="1-based cells with too few labelled observations to be predicted (a SOM-only model: every cell)",
    )
    coverage: float | None = Field(
        default=None,
        description="share of the cells the cell part can predict, 0..1 (null: trained before it was kept)",
    )
    accuracy_robot: dict[str, float] = Field(
        default_factory=dict, description="held-out accuracy per measure on robot-frame bearings"
    )


class SomNeuron(_Model):
    """One neuron of a model's geodesic SOM."""

    neuron: int = Field(description="1-based, numbered row by row")
    row: int = Field(description="0-based grid row")
    col: int = Field(description="0-based grid column")
    n_observations: int = Field(description="training observations whose best-matching neuron this is")
    centroid: Position | None = Field(description="mean true position of its surveyed training rows, metres")
    cell: int | None = Field(description="most common true cell of its labelled training rows (its calibration)")


class SomInfo(_Model):
    """The geodesic SOM part of one model version."""

    version: int
    n_neurons: int
    rows: int
    cols: int
    calibrated: bool = Field(description="some neuron maps to a world cell (training data carried positions/cells)")
    purity: float | None = Field(description="share of labelled training rows in their neuron's majority cell")
    neurons: list[SomNeuron]


class ModelList(_Model):
    """All stored model versions."""

    models: list[ModelInfo]
    active: int | None


class TrainRequest(_Model):
    """Train from the store; every field optional."""

    activate: StrictBool = Field(default=True, description="activate the new version (a JSON true or false)")


class TrainAnswer(_Model):
    """The version a training run produced."""

    version: int
    parts: list[str]
    n_observations: int
    accuracy: dict[str, float] = Field(default_factory=dict)
    active: bool
    uncovered: list[int] = Field(
        default_factory=list, description="1-based cells with too few labelled observations to be predicted"
    )
    coverage: float | None = Field(default=None, description="share of the cells the cell part can predict, 0..1")
    notes: dict[str, str] = Field(
        default_factory=dict,
        description="per part (cells, graph, geometric, robot_cells): why it is missing or what it leaves out, "
        "e.g. robots whose observations are not a walk",
    )
    accuracy_robot: dict[str, float] = Field(
        default_factory=dict, description="held-out accuracy per measure on robot-frame bearings"
    )
    geometric: dict[str, Any] | None = Field(
        default=None,
        description="the geometric part's report: learned landmark positions, how well each is determined, the "
        "noise estimate, the difference to the site document's x/y (null: no geometric part, see notes)",
    )


class LandmarkInfo(_Model):
    """A landmark of a site: its id and position in metres (``null`` where unknown)."""

    id: str
    x: float | None = None
    y: float | None = None


class WorldInfo(_Model):
    """The ground a site models: room, cell grid, landmarks (in bearing-vector order)."""

    name: str = Field(description="the site id")
    width: float
    height: float
    rows: int
    cols: int
    landmarks: list[LandmarkInfo]
    cell_centres: list[Position]


class SiteInfo(_Model):
    """A site document (see ``service/core/site.py``): the room, its cell grid, its landmarks by id."""

    id: str
    width: float
    height: float
    rows: int
    cols: int
    landmarks: list[LandmarkInfo]


class SiteEntry(SiteInfo):
    """Replica mode: a site document with the replica serving it (see docs/cluster.md)."""

    owner: str | None = Field(description="the replica holding its owner token, else the one its lease names")
    alive: bool = Field(description="whether a replica serves it now (its owner token is present)")


class SiteList(_Model):
    """Every site the service serves, and the one the routes without ``/sites/{site}`` act on."""

    sites: list[SiteEntry | SiteInfo]
    default: str


class RobotInfo(_Model):
    """A robot the service has heard from."""

    robot_id: str
    alive: bool = Field(description="its zenoh liveliness token is present")
    last_seen: float | None = Field(description="unix time of its last observation, seconds")
    n_observations: int


class RobotList(_Model):
    """Robots seen by the service."""

    robots: list[RobotInfo]


class ErrorReply(_Model):
    """Body of a zenoh ``reply_err`` (and of non-validation HTTP errors)."""

    error: str
    field: str | None = None
    status: int = 422
