"""A site: a user's room, its cell grid and its landmarks by id, read from a site document.

A site document is JSON or TOML with the same keys::

    {"id": "lab-2", "width": 6.0, "height": 4.0, "rows": 8, "cols": 12,
     "landmarks": [{"id": "tag-3", "x": -0.5, "y": 1.0}, {"id": "tag-7", "x": null, "y": null}]}

The room spans ``[0, width] x [0, height]`` metres; cells are numbered ``1..rows*cols``
row by row from ``(0, 0)`` (:class:`~service.core.world.World`).  Site and landmark
ids are 1-64 characters of ``[A-Za-z0-9_.-]`` (a site id not ``.`` or ``..``:
``/sites/../world`` is no path to it), landmark ids unique in a site.  A
landmark's ``x``/``y`` may be ``null`` (unknown): the cell models never need them;
simulation and drawing do.  The order of ``landmarks`` is the order of a bearing
vector in the array form; the object form names landmarks by id
(:meth:`Site.bearing_list`).

This is the one place that knows the paper's room: :func:`paper_site` reads the
document shipped with the package (``service/core/sites/paper.json``).
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InvalidInputError
from .world import World

#: site and landmark ids: one literal chunk of a URL path and of a zenoh key expression
ID_PATTERN = r"^[A-Za-z0-9_.\-]{1,64}$"
_ID = re.compile(ID_PATTERN)
#: the most landmarks a site may have (a bearing vector's longest length)
MAX_LANDMARKS = 64
#: the most cells a site may have (each cell keeps an ``L x L`` covariance per measure)
MAX_CELLS = 10_000
_KEYS = ("id", "width", "height", "rows", "cols", "landmarks")


@dataclass(frozen=True)
class Landmark:
    """A landmark: its id and its position in metres, ``None`` where unknown."""

    id: str
    x: float | None = None
    y: float | None = None

    @property
    def placed(self) -> bool:
        """Whether the position is known."""
        return self.x is not None and self.y is not None


@dataclass(frozen=True)
class Site:
    """A room of ``rows x cols`` cells with landmarks by id; see the module docs.  Build with :meth:`from_document`."""

    id: str
    width: float
    height: float
    rows: int
    cols: int
    landmarks: tuple[Landmark, ...]

    @cached_property
    def world(self) -> World:
        """The room as the models and the simulation see it (unknown landmark positions are NaN)."""
        xy = np.array([(np.nan, np.nan) if not lm.placed else (lm.x, lm.y) for lm in self.landmarks], dtype=np.float64)
        return World(self.width, self.height, self.rows, self.cols, xy, self.id)

    @cached_property
    def index(self) -> dict[str, int]:
        """Landmark id -> its position in a bearing vector."""
        return {lm.id: i for i, lm in enumerate(self.landmarks)}

    @property
    def landmark_ids(self) -> list[str]:
        """The landmark ids in bearing-vector order."""
        return [lm.id for lm in self.landmarks]

    @property
    def placed(self) -> bool:
        """Whether every landmark's position is known (needed to simulate bearings or to draw them)."""
        return all(lm.placed for lm in self.landmarks)

    def bearing_list(
        self, bearings: Sequence[float | None] | Mapping[str, float | None], field: str = "bearings"
    ) -> list[float | None]:
        """``bearings`` in the site's landmark order: an array as it is, an object ``{landmark id: bearing}``
        with every id left out (or ``null``) unseen.  InvalidInputError names ``{field}.{id}`` for an id the site
        does not have."""
        if not isinstance(bearings, Mapping):
            return list(bearings)
        out: list[float | None] = [None] * len(self.landmarks)
        index = self.index
        for key, value in bearings.items():
            i = index.get(key)
            if i is None:
                raise InvalidInputError(
                    f"site {self.id!r} has no landmark {key!r}; its landmarks are {self.landmark_ids}",
                    field=f"{field}.{key}",
                )
            out[i] = value
        return out

    def to_document(self) -> dict[str, Any]:
        """The site document (JSON-able; :meth:`from_document` of it is an equal site)."""
        return {
            "id": self.id,
            "width": self.width,
            "height": self.height,
            "rows": self.rows,
            "cols": self.cols,
            "landmarks": [{"id": lm.id, "x": lm.x, "y": lm.y} for lm in self.landmarks],
        }

    def differences(self, other: Site) -> list[str]:
        """What differs between two documents of the same id, as ``key: this != other`` lines (empty when equal)."""
        mine, theirs = self.to_document(), other.to_document()
        out = [f"{k}: {mine[k]!r} != {theirs[k]!r}" for k in _KEYS if k != "landmarks" and mine[k] != theirs[k]]
        if mine["landmarks"] != theirs["landmarks"]:
            out.append(f"landmarks: {mine['landmarks']!r} != {theirs['landmarks']!r}")
        return out

    @classmethod
    def from_document(cls, doc: object) -> Site:
        """A site from a parsed document; InvalidInputError names the field at fault (``landmarks.2.id``...)."""
        if not isinstance(doc, Mapping):
            raise InvalidInputError("a site document is an object with keys " + ", ".join(_KEYS), field=None)
        unknown = sorted(set(doc) - set(_KEYS))
        if unknown:
            raise InvalidInputError(f"unknown key {unknown[0]!r}; a site has {list(_KEYS)}", field=unknown[0])
        site_id = _identifier(doc.get("id"), "id")
        if site_id in (".", ".."):  # a client resolves /sites/../world to /world: the site could not be reached
            raise InvalidInputError(f"id {site_id!r} cannot be a site id: it is no URL path segment", field="id")
        width, height = _positive(doc.get("width"), "width"), _positive(doc.get("height"), "height")
        rows, cols = _count(doc.get("rows"), "rows"), _count(doc.get("cols"), "cols")
        if rows * cols > MAX_CELLS:
            raise InvalidInputError(f"rows x cols = {rows * cols} cells; at most {MAX_CELLS}", field="rows")
        raw = doc.get("landmarks")
        if not isinstance(raw, Sequence) or isinstance(raw, str) or not 1 <= len(raw) <= MAX_LANDMARKS:
            raise InvalidInputError(f"landmarks must be a list of 1 to {MAX_LANDMARKS} landmarks", field="landmarks")
        landmarks = tuple(_landmark(item, f"landmarks.{i}") for i, item in enumerate(raw))
        seen: set[str] = set()
        for i, lm in enumerate(landmarks):
            if lm.id in seen:
                raise InvalidInputError(f"landmark id {lm.id!r} appears twice", field=f"landmarks.{i}.id")
            seen.add(lm.id)
        return cls(site_id, width, height, rows, cols, landmarks)

    @classmethod
    def from_world(cls, world: World, site_id: str | None = None) -> Site:
        """The site of a :class:`World` (landmarks ``L1..Ln``; NaN coordinates are unknown)."""
        landmarks = tuple(
            Landmark(f"L{i + 1}", *(None, None) if np.isnan(xy).any() else (float(xy[0]), float(xy[1])))
            for i, xy in enumerate(world.landmarks)
        )
        return cls.from_document(
            {
                "id": site_id or world.name,
                "width": world.width,
                "height": world.height,
                "rows": world.rows,
                "cols": world.cols,
                "landmarks": [{"id": lm.id, "x": lm.x, "y": lm.y} for lm in landmarks],
            }
        )


def parse_site_text(text: str, *, toml: bool) -> Site:
    """A site from the text of a JSON (or, with ``toml``, TOML) document."""
    try:
        doc: object = tomllib.loads(text) if toml else json.loads(text)
    except (ValueError, tomllib.TOMLDecodeError) as exc:
        kind = "TOML" if toml else "JSON"
        raise InvalidInputError(f"the site document is not valid {kind}: {exc}", field=None) from None
    return Site.from_document(doc)


def load_site_file(path: str | Path) -> Site:
    """A site from a ``.json`` or ``.toml`` file; InvalidInputError says which file and what is wrong."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise InvalidInputError(f"cannot read site file {str(p)!r}: {exc.strerror or exc}", field="site") from None
    try:
        return parse_site_text(text, toml=p.suffix.lower() == ".toml")
    except InvalidInputError as exc:
        where = f" at {exc.field}" if exc.field else ""
        raise InvalidInputError(f"site file {str(p)!r}{where}: {exc.message}", field="site") from None


def paper_site() -> Site:
    """The paper's room (Fig. 2): 3 x 5 cells of 1 m, four landmarks outside the short walls."""
    text = resources.files("service.core").joinpath("sites/paper.json").read_text()
    return parse_site_text(text, toml=False)


def _identifier(value: object, field: str) -> str:
    if not isinstance(value, str) or not _ID.match(value):
        raise InvalidInputError(f"{field} must be 1-64 characters of [A-Za-z0-9_.-], got {value!r}", field=field)
    return value


def _number(value: object, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise InvalidInputError(f"{field} must be a finite number, got {value!r}", field=field)
    return float(value)


def _positive(value: object, field: str) -> float:
    v = _number(value, field)
    if v <= 0:
        raise InvalidInputError(f"{field} must be positive (metres), got {value!r}", field=field)
    return v


def _count(value: object, field: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise InvalidInputError(f"{field} must be a whole number of at least 1, got {value!r}", field=field)
    return value


def _landmark(item: object, field: str) -> Landmark:
    if not isinstance(item, Mapping):
        raise InvalidInputError("a landmark is an object with id, x and y", field=field)
    extra = sorted(set(item) - {"id", "x", "y"})
    if extra:
        raise InvalidInputError(f"unknown key {extra[0]!r}; a landmark has id, x, y", field=f"{field}.{extra[0]}")
    x, y = item.get("x"), item.get("y")
    if (x is None) != (y is None):
        raise InvalidInputError("give both x and y, or neither (unknown position)", field=f"{field}.x")
    return Landmark(
        _identifier(item.get("id"), f"{field}.id"),
        None if x is None else _number(x, f"{field}.x"),
        None if y is None else _number(y, f"{field}.y"),
    )
