"""Zenoh infrastructure going away and coming back: the service reconnects and resumes, robots resume.

* Router: the service and a robot are clients of a zenoh router (a router-mode
  session on a free loopback port).  The router is closed, a new one is opened
  on the same endpoint, and the robot's observations are answered again without
  restarting anything else.
* Service peer: a robot is a client of the service's own listen endpoint; the
  service's node is closed and a new one started on the same endpoint (a
  service restart, same store); the robot session, never reopened, is served again.

"Resumes" is checked by publishing observations with increasing ``t`` until
one of them is answered: a wait with a generous deadline, not a timing claim.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

import pytest
import zenoh

from service import wire
from service.settings import GraphSettings, Settings, StoreSettings, ZenohSettings
from service.zenoh_node import ZenohNode
from tests.zenoh.conftest import DEADLINE_S, Service, free_port, router_session, session_config, survey

BLOCK = zenoh.CongestionControl.BLOCK
RESUME_DEADLINE_S = 4 * DEADLINE_S


class Robot:
    """A client session that publishes observations and listens for its estimates."""

    def __init__(self, port: int, robot_id: str) -> None:
        self.robot_id = robot_id
        self.session = zenoh.open(session_config(port, mode="client"))
        self.estimates = self.session.declare_subscriber(wire.estimate_key(robot_id), zenoh.handlers.FifoChannel(4096))
        self.t = 0.0
        self.body = survey(1)[0]

    def answered(self) -> float:
        """Publish observations (t = 1, 2, ...) until one is answered; the ``t`` of the answer."""
        end = time.monotonic() + RESUME_DEADLINE_S
        while time.monotonic() < end:
            self.t += 1
            doc = self.body.model_copy(update={"robot_id": self.robot_id, "t": self.t})
            with contextlib.suppress(zenoh.ZError):  # no route right now: the next round tries again
                self.session.put(wire.observation_key(self.robot_id), doc.model_dump_json(), congestion_control=BLOCK)
            stop = time.monotonic() + 0.25
            while time.monotonic() < stop:
                sample = self.estimates.handler.try_recv()
                if sample is not None:
                    t = wire.Estimate.model_validate_json(sample.payload.to_bytes()).t
                    assert t is not None
                    return t
                time.sleep(0.01)
        raise AssertionError(f"{self.robot_id} was never answered")

    def drain(self) -> None:
        while self.estimates.handler.try_recv() is not None:
            pass

    def close(self) -> None:
        self.session.close()


def _settings(tmp: object, **zenoh_fields: object) -> Settings:
    return Settings(
        store=StoreSettings(path=f"{tmp}/bearloc.db", synchronous="NORMAL"),  # type: ignore[arg-type]
        graph=GraphSettings(enabled=False),
        zenoh=ZenohSettings(**zenoh_fields),  # type: ignore[arg-type]
    )


@pytest.fixture
def behind_router(tmp_path: object) -> Iterator[tuple[int, Service, zenoh.Session]]:
    rport = free_port()
    first = router_session(rport)
    svc = Service(
        _settings(tmp_path, mode="client", listen=[f"tcp/127.0.0.1:{free_port()}"], connect=[f"tcp/127.0.0.1:{rport}"])
    )
    svc.train()
    svc.node.start()
    yield rport, svc, first
    svc.close()
    first.close()  # the test closed it already; closing twice is harmless


def test_router_restart_service_and_robot_resume(behind_router: tuple[int, Service, zenoh.Session]) -> None:
    rport, svc, first = behind_router
    robot = Robot(rport, "via-router")
    try:
        before = robot.answered()
        stored = svc.store.count_observations()
        first.close()  # the router goes away: service and robot lose their only link
        replacement = router_session(rport)
        try:
            robot.drain()
            after = robot.answered()
            assert after > before
            assert svc.store.count_observations() > stored
        finally:
            replacement.close()
    finally:
        robot.close()


def test_service_restart_robot_resumes_without_reopening(tmp_path: object) -> None:
    port = free_port()
    settings = _settings(tmp_path, listen=[f"tcp/127.0.0.1:{port}"])
    svc = Service(settings)
    svc.train()
    svc.node.start()
    robot = Robot(port, "peer-robot")
    try:
        before = robot.answered()
        svc.node.close()  # the service's zenoh side goes away...
        svc.node = ZenohNode(settings.zenoh, svc.sites)
        svc.node.start()  # ...and comes back on the same endpoint
        robot.drain()
        after = robot.answered()
        assert after > before
        assert after in {o.t for o in svc.store.list_observations(robot_id="peer-robot")}
    finally:
        robot.close()
        svc.close()
