"""What the zenoh node sends back: replies and refusals of queries, and the log of dropped samples.

Every answer a query worker makes is either JSON bytes (``reply``) or a
:class:`wire.ErrorReply` (``reply_err``, its ``status`` the HTTP status the
REST door would give, its ``field`` the input at fault); nothing here raises,
so no bug or zenoh error can stop a worker.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import zenoh
from pydantic import BaseModel

from service import wire
from service.core.errors import BearlocError
from service.zenoh_decode import RejectedInputError

log = logging.getLogger("bearloc.zenoh")

JSON = zenoh.Encoding.APPLICATION_JSON
#: the answer to a query that failed on a bug: no internals leak to the caller
INTERNAL_ERROR = wire.ErrorReply(error="internal error", status=500)


class DropLog:
    """Logs dropped samples at WARNING, at most once per ``every_s`` per reason, with a count of the rest."""

    def __init__(self, every_s: float = 5.0) -> None:
        self._every_s = every_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def __call__(self, key: str, rejected: RejectedInputError) -> None:
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(rejected.reason, -1e9) < self._every_s:
                self._suppressed[rejected.reason] = self._suppressed.get(rejected.reason, 0) + 1
                return
            self._last[rejected.reason] = now
            more = self._suppressed.pop(rejected.reason, 0)
        tail = f" ({more} more {rejected.reason} drops since the last message)" if more else ""
        log.warning("dropped sample on %s: %s: %s%s", key, rejected.reason, rejected, tail)


def send(query: zenoh.Query, answer: bytes | wire.ErrorReply, key: zenoh.KeyExpr) -> bool:
    """Reply to ``query`` (bytes with ``reply`` on ``key``, an ``ErrorReply`` with ``reply_err``), then finalise it.

    ``key`` is the queryable's own key: a ``get`` on a wildcard (``bearloc/*``) then
    gets each answer under the name of the queryable that sent it, not the
    wildcard it asked for.

    Whether the answer was not an error.  Never raises.  The final message follows
    the reply with nothing in between, so zenoh can send both in one batch; the
    caller's ``get()`` ends with it.
    """
    ok = isinstance(answer, bytes)
    try:
        if isinstance(answer, bytes):
            query.reply(key, answer, encoding=JSON)
        else:
            query.reply_err(answer.model_dump_json(), encoding=JSON)
    except zenoh.ZError as e:
        log.debug("zenoh: reply on %s not sent: %s", query.key_expr, e)
    try:
        query.drop()
    except Exception as e:  # as _quietly, without its call on every query
        log.debug("zenoh: ignoring error while finalising a query: %s", e)
    return ok


def payload(query: zenoh.Query) -> bytes | None:
    payload = query.payload
    return payload.to_bytes() if payload is not None else None


def compute(fn: Callable[[], BaseModel | bytes]) -> bytes | wire.ErrorReply:
    """``fn()`` as a reply body (a model serialised, bytes as they are), or the ``ErrorReply`` for its failure.

    Never raises: an unexpected exception is logged and answered as a 500
    without its details.
    """
    try:
        answer = fn()
        return answer if isinstance(answer, bytes) else answer.model_dump_json().encode()
    except RejectedInputError as r:
        return r.reply()
    except BearlocError as e:
        return from_bearloc(e, "rejected").reply()
    except Exception:
        log.exception("zenoh: query failed")
        return INTERNAL_ERROR


def from_bearloc(e: BearlocError, reason: str) -> RejectedInputError:
    """A core error as a :class:`RejectedInputError` keeping its status hint and field."""
    return RejectedInputError(reason, e.message, field=e.field, status=e.status)
