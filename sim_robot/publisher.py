"""The robot's zenoh side: publish observations, receive its own estimates, announce itself.

One session per robot.  Its keys start with ``K``: the service's prefix
(``bearloc``, the default site's keys) or, for a robot in site ``S``,
``{prefix}/sites/S`` (:func:`service.wire.site_prefix`).  It declares

* a publisher on ``K/robot/{id}/observation`` (reliable, ``BLOCK``
  congestion control, so the service's back-pressure slows the robot down
  instead of dropping its observations);
* a subscriber on ``K/robot/{id}/estimate`` backed by a bounded FIFO
  channel that the robot's loop drains (the zenoh callback does no work);
* a liveliness token ``K/robot/{id}/alive`` while it runs, so the
  service knows which robots are up (and in which site).

The service's own token is ``{prefix}/service/alive`` whatever the site.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING

import zenoh
from pydantic import ValidationError

from client.queries import body_json
from client.zenoh_config import Mode, session_config
from service import wire

if TYPE_CHECKING:
    from types import TracebackType

log = logging.getLogger("bearloc.sim_robot")


class RobotLink:
    """A robot's zenoh session and entities; a context manager.

    Args:
        robot_id: the robot's name (a single key chunk, see ``wire.ROBOT_ID_PATTERN``).
        connect: endpoints to connect to (the service's peer listener or a router).
        listen: endpoints to listen on (``None``: a free loopback port for a peer).
        mode: zenoh session mode.
        prefix: first chunk of every key (the service's ``zenoh.prefix``).
        queue_size: estimates buffered between zenoh and the robot's loop.
        username, password: zenoh user/password authentication.
        site: the site the robot works in (keys under ``{prefix}/sites/{site}``); ``None``: the default site.

    Attributes:
        keys: what the robot's own keys start with (``prefix`` or ``{prefix}/sites/{site}``).
    """

    def __init__(
        self,
        robot_id: str,
        connect: Sequence[str],
        listen: Sequence[str] | None = None,
        mode: Mode = "peer",
        prefix: str = wire.DEFAULT_PREFIX,
        queue_size: int = 1000,
        username: str | None = None,
        password: str | None = None,
        site: str | None = None,
    ) -> None:
        self.robot_id = robot_id
        self.prefix = prefix
        self.site = site
        self.keys = prefix if site is None else wire.site_prefix(site, prefix)
        self._session = zenoh.open(session_config(connect, listen, mode, username, password))
        try:
            self._publisher = self._session.declare_publisher(
                wire.observation_key(robot_id, self.keys),
                encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            self._estimates = self._session.declare_subscriber(
                wire.estimate_key(robot_id, self.keys), zenoh.handlers.FifoChannel(queue_size)
            )
            self._token = self._session.liveliness().declare_token(wire.robot_liveliness_key(robot_id, self.keys))
        except BaseException:
            self._session.close()
            raise

    def wait_for_service(self, timeout_s: float, stop: threading.Event | None = None) -> bool:
        """Block until the service's liveliness token is visible, ``timeout_s`` passes or ``stop`` is set (checked
        at least every second); returns whether the service was seen."""
        deadline = time.monotonic() + timeout_s
        key = wire.service_liveliness_key(self.prefix)
        stop = stop or threading.Event()  # never set: wait for the service or the deadline only
        while not stop.is_set():
            replies = self._session.liveliness().get(key, timeout=min(1.0, max(0.1, deadline - time.monotonic())))
            if any(r.ok is not None for r in replies):
                return True
            if time.monotonic() >= deadline or stop.wait(0.2):
                return False
        return False

    def publish(self, observation: wire.Observation) -> None:
        """Send one observation to the service."""
        self._publisher.put(body_json(observation))

    def received_estimates(self) -> list[wire.Estimate]:
        """Every estimate that has arrived since the last call (never blocks); malformed ones are logged and skipped."""
        out: list[wire.Estimate] = []
        while (sample := self._estimates.try_recv()) is not None:
            try:
                out.append(wire.Estimate.model_validate_json(sample.payload.to_bytes()))
            except ValidationError as e:
                log.warning("ignoring a malformed estimate on %s: %s", sample.key_expr, e)
        return out

    def models(self, timeout_s: float = 2.0) -> wire.ModelList | None:
        """The model versions of the robot's site (one ``get`` on ``{keys}/models``), or ``None`` when no valid answer
        came within ``timeout_s``: the robot reads the active model's coverage from it."""
        for reply in self._session.get(wire.models_key(self.keys), timeout=timeout_s):
            if reply.ok is not None:
                try:
                    return wire.ModelList.model_validate_json(reply.ok.payload.to_bytes())
                except ValidationError as e:
                    log.warning("ignoring a malformed model list: %s", e)
        return None

    def close(self) -> None:
        """Withdraw the liveliness token, undeclare everything and close the session."""
        for undeclare in (self._token.undeclare, self._estimates.undeclare, self._publisher.undeclare):
            try:
                undeclare()
            except zenoh.ZError as e:
                log.debug("ignoring error during close: %s", e)
        self._session.close()

    def __enter__(self) -> RobotLink:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
