"""One simulated robot: walk, sense, publish, score the estimates that come back.

The loop is paced by a monotonic clock at ``rate`` observations per second.
Each step the robot moves ``speed / rate`` metres along its random walk, reads
noisy bearings and publishes a :class:`service.wire.Observation` stamped with
its own time ``t`` (seconds since it started).  A *survey* robot attaches its
true position and cell (the service learns from those online); a localizing
robot sends bearings only and just asks where it is.  Either way the robot
knows the truth, so it scores every estimate it receives.

In the robot frame (``frame="robot"``) the robot has no compass: it faces
the way it walks (a random heading before its first step, then turning as the
walk turns) and sends bearings counter-clockwise from that heading; a survey
robot sends its heading with its position, a localizing one does not know it.

It also reads, for each model version its estimates come from, that model's
coverage from the service (``{prefix}/models`` over its link), and keeps a
warning (:attr:`SimRobot.warning`) while the model leaves cells it cannot
predict: an estimate never lands in an uncovered cell, so a robot there is
always scored wrong, and the status lines say why.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from client.coverage import coverage_warning
from service import wire
from service.core.angles import wrap
from service.core.world import World

from .noise import BearingSensor
from .publisher import RobotLink
from .tracker import AccuracyReport, AccuracyTracker, Truth
from .walker import Walker


@dataclass(frozen=True)
class RobotConfig:
    """How a simulated robot behaves.

    Attributes:
        robot_id: its name on the wire.
        speed: ground speed, metres per second.
        rate: observations per second.
        survey: attach the true position and cell (online training data).
        seed: seed of its random generator (walk and noise).
        turn_std: heading change per step, radians (std).
        frame: ``"world"`` (absolute bearings) or ``"robot"`` (from the robot's own heading).
    """

    robot_id: str
    speed: float = 0.5
    rate: float = 5.0
    survey: bool = False
    seed: int = 0
    turn_std: float = 0.5
    frame: str = "world"

    def __post_init__(self) -> None:
        if self.frame not in wire.FRAMES:
            raise ValueError(f"frame must be one of {list(wire.FRAMES)}, got {self.frame!r}")
        if not (self.speed > 0 and math.isfinite(self.speed)):
            raise ValueError(f"speed must be a positive number, got {self.speed}")
        if not (self.rate > 0 and math.isfinite(self.rate)):
            raise ValueError(f"rate must be a positive number, got {self.rate}")


class SimRobot:
    """A robot walking in ``world`` and talking to the service through ``link``."""

    def __init__(self, config: RobotConfig, world: World, sensor: BearingSensor, link: RobotLink) -> None:
        self.config = config
        self.world = world
        self.sensor = sensor
        self.link = link
        self._rng = np.random.default_rng(config.seed)
        self.walker = Walker(world, config.speed / config.rate, self._rng, config.turn_std)
        self.tracker = AccuracyTracker()
        self.steps = 0
        #: the warning about the model its latest estimate came from (:func:`coverage_warning`), or ``None``
        self.warning: str | None = None
        self._checked_version: int | None = None
        #: the way the robot faces, radians, world frame (robot frame: random until its first step)
        self.heading = float(self._rng.uniform(-math.pi, math.pi)) if config.frame == "robot" else 0.0
        self._last: NDArray[np.float64] | None = None

    def step(self, t: float) -> wire.Observation | None:
        """Move, sense and publish once at robot time ``t`` (s); returns what was sent (``None``: nothing seen)."""
        xy = self.walker.next_position()
        self.steps += 1
        if self._last is not None and np.any(xy != self._last):  # it faces the way it moves
            self.heading = math.atan2(float(xy[1] - self._last[1]), float(xy[0] - self._last[0]))
        self._last = np.array(xy)
        bearings = self.sensor.read(self.world, xy, self._rng)
        if bearings is None:
            return None
        robot = self.config.frame == "robot"
        if robot:
            bearings = [None if b is None else float(wrap(b - self.heading)) for b in bearings]
        cell = int(self.world.cell_of(xy)[0])
        position = wire.Position(x=float(xy[0]), y=float(xy[1]))
        survey = self.config.survey
        obs = wire.Observation(
            robot_id=self.config.robot_id,
            bearings=bearings,
            t=t,
            position=position if survey else None,
            cell=cell if survey else None,
            frame="robot" if robot else "world",
            heading=self.heading if survey and robot else None,
        )
        self.tracker.sent_observation(t, Truth(position.x, position.y, cell))
        self.link.publish(obs)
        return obs

    def check_model(self) -> str | None:
        """Read the coverage of the model the latest estimate came from, once per version; returns the warning.

        Asks the service over the link (a link without ``models``, or no answer, leaves the warning as it is and
        asks again next time)."""
        version = self.tracker.model_version
        models = getattr(self.link, "models", None)
        if version is None or version == self._checked_version or models is None:
            return self.warning
        listing = models()
        info = None if listing is None else next((m for m in listing.models if m.version == version), None)
        if info is not None:
            self._checked_version = version
            self.warning = coverage_warning(info)
        return self.warning

    def collect(self) -> list[wire.Estimate]:
        """Score the estimates that have arrived; returns them."""
        estimates = self.link.received_estimates()
        for est in estimates:
            self.tracker.received(est)
        return estimates

    def run(
        self,
        steps: int | None,
        stop: threading.Event,
        on_report: Callable[[AccuracyReport], None] | None = None,
        report_every_s: float = 2.0,
        linger_s: float = 1.0,
    ) -> AccuracyReport:
        """Walk ``steps`` steps (forever when ``None``) or until ``stop`` is set.

        Calls ``on_report`` every ``report_every_s`` seconds; after the last
        step waits up to ``linger_s`` for the outstanding estimates.  Returns
        the final report.
        """
        period = 1.0 / self.config.rate
        started = time.monotonic()
        next_at = started
        last_report = started
        while not stop.is_set() and (steps is None or self.steps < steps):
            now = time.monotonic()
            if now < next_at:
                stop.wait(next_at - now)
                continue
            self.step(round(now - started, 6))
            next_at += period
            if next_at < now - period:  # fell far behind (slow machine): do not burst to catch up
                next_at = now + period
            self.collect()
            if on_report is not None and now - last_report >= report_every_s:
                self.check_model()
                on_report(self.tracker.report())
                last_report = now
        deadline = time.monotonic() + linger_s
        while self.tracker.estimates < self.tracker.sent and time.monotonic() < deadline and not stop.is_set():
            stop.wait(0.05)
            self.collect()
        self.collect()
        self.check_model()
        return self.tracker.report()
