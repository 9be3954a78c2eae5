"""Bytes arriving over zenoh -> wire models; every refusal a :class:`RejectedInputError` with its reason.

The zenoh node (:mod:`service.zenoh_node`) answers a refused query with
``reply_err`` and counts a refused published sample as a drop under the
rejection's ``reason`` (``bearloc_bad_samples_dropped_total{source="zenoh",reason}``).
Reasons: ``empty``, ``not_json`` (including documents nested too deep for the
decoder or integers too long to convert), ``too_large``, ``schema``,
``wrong_length``, ``bad_cell``, ``bad_position``, ``label_mismatch``,
``robot_id_mismatch``.

Inside an ``ObservationBatch`` each observation stands alone: a bad one is
refused with its own reason and field (``observations.3.cell``) and the others
are kept, since a publisher learns nothing of what was dropped and would
otherwise lose good data with the bad.  Only a batch whose envelope is wrong
(not a list, empty, over :data:`wire.MAX_BATCH` items, other keys) is refused whole.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from service import wire
from service.core.errors import InvalidInputError, LabelMismatchError
from service.core.site import Site

_M = TypeVar("_M", bound=BaseModel)


class RejectedInputError(Exception):
    """Input the zenoh node refuses: a dropped sample (or one observation of it) or a ``reply_err``.

    Attributes:
        reason: short metric label (``not_json``, ``schema``, ``wrong_length``...).
        message: what was wrong, for the log and the ``ErrorReply``.
        field: dotted input field at fault, or ``None``.
        status: HTTP-like status hint (422 invalid, 413 too large, 409 not ready...).
    """

    def __init__(self, reason: str, message: str, *, field: str | None = None, status: int = 422) -> None:
        super().__init__(message)
        self.reason = reason
        self.message = message
        self.field = field
        self.status = status

    def reply(self) -> wire.ErrorReply:
        """The ``reply_err`` body for this rejection."""
        return wire.ErrorReply(error=self.message, field=self.field, status=self.status)


def load_json(payload: bytes | None) -> Any:
    """Parse a JSON body, refusing empty, oversized (> ``wire.MAX_PAYLOAD_BYTES``) or malformed ones.

    Malformed includes what ``json.loads`` cannot take although it is well formed
    in principle: nesting deeper than the interpreter's recursion limit
    (``RecursionError``) and integers of more than 4300 digits (``ValueError``).
    """
    if not payload:
        raise RejectedInputError("empty", "empty payload: send a JSON document")
    if len(payload) > wire.MAX_PAYLOAD_BYTES:
        raise RejectedInputError(
            "too_large", f"payload of {len(payload)} bytes exceeds {wire.MAX_PAYLOAD_BYTES} bytes", status=413
        )
    try:
        return json.loads(payload)
    except RecursionError:
        raise RejectedInputError("not_json", "payload is not JSON this service reads: nested too deep") from None
    except ValueError as e:  # JSONDecodeError, UnicodeDecodeError, an integer too long to convert
        raise RejectedInputError("not_json", f"payload is not JSON: {e}") from None


def from_validation_error(err: ValidationError, where: str = "") -> RejectedInputError:
    """A :class:`RejectedInputError` naming the first field at fault (prefixed ``where``), with every complaint
    in the message; reason ``bad_cell`` when every complaint is about ``cell``, else ``schema``."""
    errors = wire.errors_without_union_tags(err)
    locs = [where + ".".join(str(p) for p in e["loc"]) for e in errors]
    field = locs[0] if errors and errors[0]["loc"] else (where.rstrip(".") or None)
    parts = [f"{loc or '(body)'}: {e['msg']}" for loc, e in zip(locs[:5], errors, strict=False)]
    if len(errors) > 5:
        parts.append(f"... and {len(errors) - 5} more")
    reason = "bad_cell" if errors and all(e["loc"][-1:] == ("cell",) for e in errors) else "schema"
    return RejectedInputError(reason, "; ".join(parts), field=field)


def validate(model: type[_M], doc: Any) -> _M:
    """``model.model_validate(doc)`` with pydantic errors turned into :class:`RejectedInputError`."""
    try:
        return model.model_validate(doc)
    except ValidationError as e:
        raise from_validation_error(e) from None


def read_localize(payload: bytes | None) -> wire.LocalizeQuery | wire.LocalizeBatch:
    """A localize body: a ``LocalizeBatch`` when it is an object with ``queries``, else one localize query.

    A body that cannot be a batch (no ``"queries"`` in it) is parsed and validated
    in one pass by pydantic's JSON parser (a third faster than ``json.loads`` plus
    validation, for the most common request); the rest go through
    :func:`load_json` first.
    """
    if payload and len(payload) <= wire.MAX_PAYLOAD_BYTES and not wire.may_be_batch(payload):
        try:
            return wire.LocalizeQuery.model_validate_json(payload)
        except ValidationError as e:
            first = e.errors(include_url=False)[0]
            if first["type"] == "json_invalid":
                raise RejectedInputError("not_json", f"payload is not JSON: {first['msg']}") from None
            raise from_validation_error(e) from None
    doc = load_json(payload)
    if isinstance(doc, dict) and "queries" in doc:
        return validate(wire.LocalizeBatch, doc)
    return validate(wire.LocalizeQuery, doc)


def decode_observations(
    key: str, payload: bytes | None, site: Site
) -> tuple[list[wire.Observation], list[RejectedInputError]]:
    """The observations in one sample published on ``key`` (``{prefix}/robot/{id}/observation``), and the
    rejections of the observations of a batch that were refused one by one.

    The body is one ``Observation`` or an ``ObservationBatch``.  ``robot_id`` may be
    left out (it is taken from the key); when given it must match the key.
    Bearings by landmark id are put in the site's order (an id the site does not
    have: reason ``unknown_landmark``), then the length and the labels (``cell``,
    ``position``) are checked against the site here, so each refusal has its own
    reason.  Raises :class:`RejectedInputError`
    when the whole sample is refused: not JSON, too large, a bad single
    observation, or a batch whose envelope is wrong.
    """
    doc = load_json(payload)
    key_robot = wire.robot_id_from_key(key)
    if not (isinstance(doc, dict) and "observations" in doc):
        _fill_robot_id(doc, key_robot, "")
        obs = validate(wire.Observation, doc)
        return [_check(obs, site, "")], []
    items = doc["observations"]
    rejected: dict[int, RejectedInputError] = {}
    if isinstance(items, list):
        for i, item in enumerate(items):
            try:
                _fill_robot_id(item, key_robot, f"observations.{i}.")
            except RejectedInputError as r:
                rejected[i] = r
    try:
        parsed = list(enumerate(wire.ObservationBatch.model_validate(doc).observations))
    except ValidationError as e:
        if not _items_only(e):
            raise from_validation_error(e) from None
        parsed = _each_item(items, rejected)
    good: list[wire.Observation] = []
    for i, obs in parsed:
        if i in rejected:
            continue
        try:
            good.append(_check(obs, site, f"observations.{i}."))
        except RejectedInputError as r:
            rejected[i] = r
    return good, [rejected[i] for i in sorted(rejected)]


def _fill_robot_id(item: Any, key_robot: str | None, where: str) -> None:
    """Set a missing (or ``null``) ``robot_id`` of ``item`` (a JSON object) from the key; refuse a string that
    differs.  Anything that is not an object, or whose ``robot_id`` is neither a string nor ``null``, is left for
    the schema to refuse.
    """
    if not isinstance(item, dict) or key_robot is None:
        return
    given = item.get("robot_id")
    if given is None:
        item["robot_id"] = key_robot
    elif isinstance(given, str) and given != key_robot:
        raise RejectedInputError(
            "robot_id_mismatch", f"robot_id {given!r} differs from the key's {key_robot!r}", field=where + "robot_id"
        )


def _items_only(err: ValidationError) -> bool:
    """Whether every complaint about an ``ObservationBatch`` is inside one of its items (the envelope is fine)."""
    locs = [e["loc"] for e in err.errors(include_url=False)]
    return all(len(loc) >= 2 and loc[0] == "observations" and isinstance(loc[1], int) for loc in locs)


def _each_item(items: Sequence[Any], rejected: dict[int, RejectedInputError]) -> list[tuple[int, wire.Observation]]:
    """Validate the items of a batch one by one; the refused ones go into ``rejected`` by index."""
    parsed: list[tuple[int, wire.Observation]] = []
    for i, item in enumerate(items):
        if i in rejected:
            continue
        try:
            parsed.append((i, wire.Observation.model_validate(item)))
        except ValidationError as e:
            rejected[i] = from_validation_error(e, f"observations.{i}.")
    return parsed


def _check(obs: wire.Observation, site: Site, where: str) -> wire.Observation:
    """``obs`` with its bearings in the site's order; refused when an id, its length or its labels do not fit
    the site (``where`` prefixes the field name)."""
    world = site.world
    if isinstance(obs.bearings, dict):
        try:
            obs = obs.model_copy(update={"bearings": site.bearing_list(obs.bearings, where + "bearings")})
        except InvalidInputError as e:
            raise RejectedInputError("unknown_landmark", e.message, field=e.field) from None
    if len(obs.bearings) != world.n_landmarks:
        raise RejectedInputError(
            "wrong_length",
            f"{len(obs.bearings)} bearings given, the world has {world.n_landmarks} landmarks",
            field=where + "bearings",
        )
    position = None if obs.position is None else (obs.position.x, obs.position.y)
    try:
        world.label(obs.cell, position)
    except LabelMismatchError as e:
        raise RejectedInputError("label_mismatch", e.message, field=where + "cell") from None
    except InvalidInputError as e:
        reason = "bad_position" if e.field == "position" else "bad_cell"
        raise RejectedInputError(reason, e.message, field=where + (e.field or "")) from None
    return obs
