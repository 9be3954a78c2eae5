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
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, StrictBool, ValidationError
from pydantic_core import InitErrorDetails, PydanticCustomError

# validation errors as clients read them, and the zenoh key functions: part of the one wire schema
from service.wire_errors import errors_without_union_tags as errors_without_union_tags
from service.wire_errors import first_complaint as first_complaint
from service.wire_keys import DEFAULT_PREFIX as DEFAULT_PREFIX
from service.wire_keys import distance_key as distance_key
from service.wire_keys import estimate_key as estimate_key
from service.wire_keys import localize_key as localize_key
from service.wire_keys import models_key as models_key
from service.wire_keys import observation_key as observation_key
from service.wire_keys import observation_wildcard as observation_wildcard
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
Metric = Literal["auto", "euclidean", "naive_bayes", "mahalanobis"]
MEASURES: tuple[str, ...] = ("euclidean", "naive_bayes", "mahalanobis")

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
#: the bearings of one vector, either form
Bearings = list[float | None] | dict[str, float | None]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


#: the largest bearing magnitude accepted in each unit (anything larger is almost always degrees sent as radians)
_LIMITS = {"rad": 2.0 * math.pi, "deg": 360.0}


def _bearing_error(bearings: Bearings, unit: str, need_seen: bool) -> tuple[str, str] | None:
    """``(error type, why)`` when ``bearings`` are refused (out of range for ``unit``, or none seen when
    ``need_seen``), else ``None``."""
    limit = _LIMITS[unit]
    items = bearings.items() if isinstance(bearings, dict) else enumerate(bearings)
    values = [b for _, b in items]
    if values.count(None) == len(values):
        return ("bearings_unseen", " must see at least one landmark (all bearings are null)") if need_seen else None
    for key, b in bearings.items() if isinstance(bearings, dict) else enumerate(bearings):
        if b is not None and abs(b) > limit:
            where = f".{key}" if isinstance(bearings, dict) else f"[{key}]"
            return "bearing_range", f"{where} = {b} is outside [-{limit:g}, {limit:g}] {unit}"
    return None


def _seen_and_within(bearings: Any, limit: float) -> bool:
    """Whether every bearing is seen and within ``[-limit, limit]`` (the common case: one C-level pass each
    for ``None``, ``max`` and ``min``; ``max`` and ``min`` only run once ``None`` is ruled out)."""
    if isinstance(bearings, dict):
        bearings = list(bearings.values())
    return None not in bearings and max(bearings) <= limit and min(bearings) >= -limit


def _raise_bearing_errors(model: BaseModel, unit: str, names: tuple[str, ...], *, need_seen: bool = False) -> None:
    """Raise a pydantic ValidationError located at each bearing field of ``model`` that is refused.

    Called after validation: a field whose every value is seen and within range
    (the common case) costs one C-level pass each for ``None``, ``max`` and ``min``.
    """
    limit = _LIMITS[unit]
    errors: list[InitErrorDetails] = []
    for name in names:
        value = getattr(model, name)
        if _seen_and_within(value, limit):
            continue
        refused = _bearing_error(value, unit, need_seen)
        if refused is not None:
            kind, why = refused
            shown = dict(value) if isinstance(value, dict) else list(value)
            errors.append(InitErrorDetails(type=PydanticCustomError(kind, name + why), loc=(name,), input=shown))
    if errors:
        raise ValidationError.from_exception_data(type(model).__name__, errors)


def _array_form(bearings: Bearings, name: str) -> list[float | None]:
    """``bearings`` as an array; the object form must first be put in a site's order (``Site.bearing_list``)."""
    if isinstance(bearings, dict):
        raise TypeError(f"{name}: bearings by landmark id have no order without their site")
    return bearings


def to_radians(bearings: Sequence[float | None], unit: str) -> NDArray[np.float64]:
    """Bearings as a float array in radians, wrapped to ``[-pi, pi)``, ``None`` -> NaN. Shape ``(n,)``."""
    a = np.array(bearings, dtype=np.float64)  # numpy turns None into NaN for a float dtype
    if unit == "deg":
        a = np.deg2rad(a)
    return np.mod(a + np.pi, 2 * np.pi) - np.pi


def rows_to_radians(rows: Sequence[Sequence[float | None]], units: Sequence[str]) -> NDArray[np.float64]:
    """Several bearing vectors of one length in one numpy pass: :func:`to_radians` of each row, stacked.

    ``rows`` holds ``m`` vectors of ``n`` bearings (``None`` = unseen) in the
    matching ``units``; returns ``(m, n)`` radians wrapped to ``[-pi, pi)``, NaN
    where unseen, equal bit for bit to stacking ``to_radians(row, unit)``.
    The caller checks that every row has the same length.
    """
    a = np.array(rows, dtype=np.float64).reshape(len(rows), -1)
    deg = [i for i, unit in enumerate(units) if unit == "deg"]
    if deg:
        a[deg] = np.deg2rad(a[deg])
    return np.mod(a + np.pi, 2 * np.pi) - np.pi


class Position(_Model):
    """A point on the ground, metres in the room frame."""

    x: float = Field(allow_inf_nan=False, strict=True)
    y: float = Field(allow_inf_nan=False, strict=True)


class _Bearings(_Model):
    bearings: BearingList
    unit: Unit = "rad"

    def model_post_init(self, __context: object) -> None:
        # one Python call per message for both checks (a field validator would be a second one); the common
        # case (every landmark seen, all within range) is decided here without a further call
        if not _seen_and_within(self.bearings, _LIMITS[self.unit]):
            _raise_bearing_errors(self, self.unit, ("bearings",), need_seen=True)

    def radians(self) -> NDArray[np.float64]:
        """Bearings (the array form) in radians wrapped to ``[-pi, pi)``, NaN where unseen; ``(n_landmarks,)``."""
        return to_radians(_array_form(self.bearings, "bearings"), self.unit)


class Observation(_Bearings):
    """One bearing vector seen by a robot, optionally with the truth (survey mode)."""

    robot_id: RobotId
    t: float | None = Field(default=None, allow_inf_nan=False, strict=True, description="robot time, seconds")
    position: Position | None = Field(default=None, description="true position when known (survey)")
    cell: int | None = Field(default=None, ge=1, strict=True, description="true 1-based cell when known")

    #: the measure an observation's estimate is made with (the model's best one)
    metric: ClassVar[str] = "auto"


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

    cell: int | None = Field(description="most probable cell, 1-based (null: neuron-only model)")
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


class EstimateBatch(_Model):
    """Answers to a :class:`LocalizeBatch`, in the same order."""

    estimates: list[Estimate]


class DistanceQuery(_Model):
    """Ask for the geodesic distance between two bearing vectors."""

    a: BearingList
    b: BearingList
    unit: Unit = "rad"

    def model_post_init(self, __context: object) -> None:
        _raise_bearing_errors(self, self.unit, ("a", "b"))

    def radians(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(a, b)`` in radians, wrapped, NaN where unseen; each ``(n_landmarks,)``."""
        return to_radians(_array_form(self.a, "a"), self.unit), to_radians(_array_form(self.b, "b"), self.unit)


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
        description="per part (cells, graph): why it is missing or what it leaves out, e.g. robots whose "
        "observations are not a walk",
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


class SiteList(_Model):
    """Every site the service serves, and the one the routes without ``/sites/{site}`` act on."""

    sites: list[SiteInfo]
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
