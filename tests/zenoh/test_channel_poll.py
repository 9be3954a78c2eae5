"""PollingReceiver: poll a channel for a while, then block; on a scripted channel and clock, then on real zenoh."""

from __future__ import annotations

import threading
from collections import deque

import pytest
import zenoh

from service.channel_poll import MISSES_BEFORE_PARKING, PollingReceiver
from service.settings import ZenohSettings
from service.zenoh_config import build_config

from .conftest import free_port

STEP_S = 10e-6  # what every clock reading advances the scripted clock by
WINDOW_S = 300e-6


class Script:
    """A channel and a clock: item ``i`` becomes available at ``arrivals[i]`` seconds; ``recv`` jumps to it.

    Each clock reading advances time by ``STEP_S``, so a poll loop makes progress;
    the counters show what the receiver did.
    """

    def __init__(self, arrivals: list[float]) -> None:
        self.now = 0.0
        self.pending: deque[tuple[float, int]] = deque((t, i) for i, t in enumerate(arrivals))
        self.recv_calls = 0
        self.yields = 0

    def clock(self) -> float:
        self.now += STEP_S
        return self.now

    def yield_cpu(self) -> None:
        self.yields += 1

    def try_recv(self) -> int | None:
        if self.pending and self.pending[0][0] <= self.now:
            return self.pending.popleft()[1]
        return None

    def recv(self) -> int:
        self.recv_calls += 1
        if not self.pending:
            raise zenoh.ZError("channel is empty and closed")
        t, i = self.pending.popleft()
        self.now = max(self.now, t)
        return i

    def receiver(self, poll_s: float = WINDOW_S) -> PollingReceiver[int]:
        return PollingReceiver(self, poll_s, clock=self.clock, yield_cpu=self.yield_cpu)


def test_an_item_that_arrives_within_the_window_is_caught_by_polling() -> None:
    script = Script([100e-6])
    receiver = script.receiver()
    assert receiver.take(1) == [0]
    assert script.recv_calls == 0  # never blocked
    assert script.yields > 0  # gave the CPU away between polls
    assert receiver.polling


def test_an_item_later_than_the_window_is_waited_for_by_blocking() -> None:
    script = Script([5e-3])
    receiver = script.receiver()
    assert receiver.take(1) == [0]
    assert script.recv_calls == 1
    assert script.now == pytest.approx(5e-3, abs=2 * STEP_S)
    assert script.yields == pytest.approx(WINDOW_S / STEP_S, abs=2)  # polled the window, then blocked


def test_after_several_empty_polls_it_blocks_at_once_until_an_item_comes_within_the_window() -> None:
    late = [10e-3 * (k + 1) for k in range(MISSES_BEFORE_PARKING + 1)]  # gaps of 10 ms: every poll misses
    script = Script([*late, late[-1] + 50e-6])
    receiver = script.receiver()
    for k in range(MISSES_BEFORE_PARKING):
        assert receiver.take(1) == [k]
    assert not receiver.polling
    yields = script.yields
    assert receiver.take(1) == [MISSES_BEFORE_PARKING]  # a sparse stream costs no more polling
    assert script.yields == yields
    assert not receiver.polling
    assert receiver.take(1) == [MISSES_BEFORE_PARKING + 1]  # blocked, but it came within the window
    assert script.yields == yields
    assert receiver.polling  # so the next wait polls again


def test_zero_poll_blocks_at_once() -> None:
    script = Script([1e-3, 2e-3])
    receiver = script.receiver(0.0)
    assert not receiver.polling
    assert receiver.take(1) == [0]
    assert receiver.take(1) == [1]
    assert (script.yields, script.recv_calls) == (0, 2)


def test_take_returns_what_is_waiting_up_to_the_limit_without_waiting_for_more() -> None:
    script = Script([0.0, 0.0, 0.0, 0.0, 1.0])
    receiver = script.receiver()
    assert receiver.take(3) == [0, 1, 2]
    assert receiver.take(3) == [3]  # item 4 is a second away: not waited for
    assert script.recv_calls == 0


def test_a_closed_channel_raises_zerror() -> None:
    receiver = Script([]).receiver()
    with pytest.raises(zenoh.ZError):
        receiver.take(1)


def test_negative_poll_is_refused() -> None:
    with pytest.raises(ValueError, match="poll_s"):
        PollingReceiver(Script([]), -1.0)


def test_on_a_real_zenoh_channel_it_gets_every_sample_then_raises_once_undeclared() -> None:
    """Samples put by another thread arrive through polling or blocking; undeclaring ends ``take`` with ZError."""
    with zenoh.open(build_config(ZenohSettings(listen=[f"tcp/127.0.0.1:{free_port()}"]))) as session:
        subscriber = session.declare_subscriber("test/poll", zenoh.handlers.FifoChannel(64))
        receiver = PollingReceiver(subscriber.handler, 200e-6)
        n = 50

        def publish() -> None:
            for i in range(n):
                session.put("test/poll", str(i))
                if i % 10 == 0:
                    threading.Event().wait(0.002)  # some gaps longer than the window: blocking waits too

        publisher = threading.Thread(target=publish)
        publisher.start()
        got: list[int] = []
        while len(got) < n:
            got += [int(s.payload.to_string()) for s in receiver.take(8)]
        publisher.join()
        assert got == list(range(n))
        subscriber.undeclare()
        with pytest.raises(zenoh.ZError):
            receiver.take(1)
