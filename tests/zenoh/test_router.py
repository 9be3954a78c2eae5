"""The node as a client of a zenoh router: robots and callers reach it through the router only."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from service import wire

from .conftest import Service, ask, connect, free_port, make_settings, ok_json, recv, router_session, survey


@pytest.fixture
def routed(tmp_path: Path) -> Iterator[tuple[Service, int]]:
    """A zenoh router on a free port, and a trained service whose node is a client of it."""
    router_port = free_port()
    with router_session(router_port):
        settings = make_settings(tmp_path / "bearloc.db", free_port())
        settings.zenoh = settings.zenoh.model_copy(
            update={"mode": "client", "listen": [], "connect": [f"tcp/127.0.0.1:{router_port}"]}
        )
        svc = Service(settings)
        svc.train()
        svc.node.start()
        try:
            yield svc, router_port
        finally:
            svc.close()


def test_queries_and_observations_go_through_the_router(routed: tuple[Service, int]) -> None:
    svc, router_port = routed
    with connect(router_port, mode="client") as robot:
        models = wire.ModelList.model_validate(ok_json(ask(robot, wire.models_key())))
        assert models == svc.engine.list_models()
        estimates = robot.declare_subscriber(wire.estimate_key("via-router"), zenoh.handlers.FifoChannel(64))
        obs = survey(1, seed=12, robot_id="via-router")[0]
        robot.put(
            wire.observation_key("via-router"), obs.model_dump_json(), congestion_control=zenoh.CongestionControl.BLOCK
        )
        est = wire.Estimate.model_validate_json(
            recv(estimates.handler, "an estimate via the router").payload.to_bytes()
        )
        assert (est.robot_id, est.t) == ("via-router", obs.t)
