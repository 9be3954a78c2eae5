"""Taking items from a zenoh channel: poll for a short while, then block.

A worker that blocks on ``channel.recv()`` sleeps in a futex until zenoh's
receive thread pushes the next item.  On a virtual machine that sleep is dear:
the idle vCPU halts, waking it takes tens of microseconds, and the worker then
runs its next request with cold caches, at a third or less of its warm speed.
For a robot that keeps one query in flight the next query arrives 150-300 µs
after the answer, so a query worker that blocks between queries spends more
time waking up than working (``bench/service_zenoh.py`` measured a lone
caller's rate at about 0.6 of a bare echo's; polling brought it above the
echo's).

:class:`PollingReceiver` therefore polls (``try_recv``) for up to ``poll_s``
seconds before it blocks, yielding the CPU between polls (``os.sched_yield``
releases the GIL too, so the service's other threads keep running).  Polling
costs CPU only while nothing else is runnable, at most ``poll_s`` per wait; after
:data:`MISSES_BEFORE_PARKING` polls in a row found nothing (a sparse stream
whose gaps exceed the window) the receiver stops polling and blocks at once
until an item arrives within the window again.  ``poll_s = 0`` is a plain
blocking receiver.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Generic, Protocol, TypeVar

_T = TypeVar("_T")
_T_co = TypeVar("_T_co", covariant=True)

#: polls in a row that found nothing before the receiver blocks at once (until an item comes within the window)
MISSES_BEFORE_PARKING = 4


class Channel(Protocol[_T_co]):
    """What a zenoh handler offers: ``recv`` blocks (``zenoh.ZError`` once closed and drained), ``try_recv`` not."""

    def recv(self) -> _T_co: ...

    def try_recv(self) -> _T_co | None: ...


def _no_yield() -> None:
    """Stand-in where ``os.sched_yield`` does not exist."""


_sched_yield: Callable[[], None] = getattr(os, "sched_yield", _no_yield)


class PollingReceiver(Generic[_T]):
    """Items of one channel: the next one (polling, then blocking), plus whatever else is waiting.

    Args:
        channel: a zenoh handler (``FifoChannel``) or anything with ``recv`` and ``try_recv``.
        poll_s: longest poll before blocking, seconds; 0 never polls.
        clock: monotonic clock, seconds (injectable for tests).
        yield_cpu: called between polls (``os.sched_yield``: gives the CPU and the GIL to whoever needs them).
    """

    def __init__(
        self,
        channel: Channel[_T],
        poll_s: float = 0.0,
        *,
        clock: Callable[[], float] = time.perf_counter,
        yield_cpu: Callable[[], None] = _sched_yield,
    ) -> None:
        if poll_s < 0:
            raise ValueError(f"poll_s must be >= 0, got {poll_s!r}")
        self._channel = channel
        self._poll_s = poll_s
        self._clock = clock
        self._yield = yield_cpu
        self._misses = 0

    @property
    def polling(self) -> bool:
        """Whether the next wait polls first (``False``: ``poll_s`` is 0 or recent polls found nothing)."""
        return self._poll_s > 0 and self._misses < MISSES_BEFORE_PARKING

    def take(self, limit: int) -> list[_T]:
        """The next item (waiting for it), then whatever else is already waiting, up to ``limit`` items in all.

        Raises ``zenoh.ZError`` once the channel is closed and drained (its entity was undeclared).
        """
        channel = self._channel
        first = channel.try_recv()
        items = [first if first is not None else self._wait()]
        while len(items) < limit:
            more = channel.try_recv()
            if more is None:
                break
            items.append(more)
        return items

    def _wait(self) -> _T:
        """The next item of an empty channel: poll up to ``poll_s`` while :attr:`polling`, then block."""
        channel, clock = self._channel, self._clock
        start = clock()
        if self.polling:
            end = start + self._poll_s
            while True:
                self._yield()
                item = channel.try_recv()
                if item is not None:
                    self._misses = 0
                    return item
                if clock() >= end:
                    break
            self._misses += 1
        item = channel.recv()
        if self._poll_s > 0 and clock() - start < self._poll_s:  # polling would have caught it
            self._misses = 0
        return item
