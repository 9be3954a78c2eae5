"""Access control on a real zenoh router built from ``docker/zenoh-acl.json5``.

A router session is opened from that very file (only its listen endpoint and
users file are swapped for a free loopback port and a temporary file); the
service connects to it as client ``bearloc-service``, robots as clients
``robot-r1`` / ``robot-r2``, all with user/password.  Allowed: a robot
publishes its own observations and receives its own estimates, asks
``bearloc/localize``.  Refused: anything under ``bearloc/models`` (the model
list, and a stand-in ``bearloc/models/train`` queryable an admin session
declares so that a refusal cannot be mistaken for "nothing there"), publishing
as another robot, reading another robot's estimates, logging in with a wrong
password.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from service import wire
from service.settings import GraphSettings, Settings, StoreSettings, ZenohSettings
from tests.zenoh.conftest import Service, ask, connect, free_port, ok_json, recv, session_config, survey

ACL_FILE = Path(__file__).resolve().parents[2] / "docker" / "zenoh-acl.json5"
USERS = {"bearloc-service": "svc-secret", "robot-r1": "r1-secret", "robot-r2": "r2-secret"}
BLOCK = zenoh.CongestionControl.BLOCK
QUIET_S = 1.0  # how long a refused get waits for replies that must never come


@dataclass
class Deployment:
    """Router (from the ACL file) + service behind it, and how to reach the router."""

    router: zenoh.Session
    port: int
    service: Service

    def robot(self, robot_id: str, password: str | None = None) -> zenoh.Session:
        """A robot's client session, logged in as ``robot-<id>``, once the service is visible to it."""
        user = f"robot-{robot_id}"
        return connect(self.port, mode="client", user=user, password=password or USERS[user])

    def admin(self) -> zenoh.Session:
        """A session with the service's own credentials (full access)."""
        return connect(self.port, mode="client", user="bearloc-service", password=USERS["bearloc-service"])


@pytest.fixture(scope="module")
def deployment(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Deployment]:
    tmp = tmp_path_factory.mktemp("acl")
    users = tmp / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    port = free_port()
    cfg = zenoh.Config.from_file(str(ACL_FILE))
    cfg.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    cfg.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(users)))
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    router = zenoh.open(cfg)
    settings = Settings(
        store=StoreSettings(path=tmp / "bearloc.db", synchronous="NORMAL"),
        graph=GraphSettings(enabled=False),
        zenoh=ZenohSettings(
            mode="client",
            listen=[f"tcp/127.0.0.1:{free_port()}"],  # unused by a client; Service reads a port from it
            connect=[f"tcp/127.0.0.1:{port}"],
            username="bearloc-service",
            password=USERS["bearloc-service"],  # type: ignore[arg-type]
        ),
    )
    svc = Service(settings)
    svc.train()
    svc.node.start()
    yield Deployment(router=router, port=port, service=svc)
    svc.close()
    router.close()


def _observation(robot_id: str, t: float) -> str:
    obs = survey(1, seed=int(t))[0]
    return obs.model_copy(update={"robot_id": robot_id, "t": t}).model_dump_json(exclude_none=True)


def _put_and_get_estimate(session: zenoh.Session, robot_id: str, t: float) -> wire.Estimate:
    """Publish one own observation and wait for its estimate (the service handles samples in order)."""
    sub = session.declare_subscriber(wire.estimate_key(robot_id), zenoh.handlers.FifoChannel(256))
    time.sleep(0.2)  # the subscriber declaration travels to the router before the put
    session.put(wire.observation_key(robot_id), _observation(robot_id, t), congestion_control=BLOCK)
    while True:
        est = wire.Estimate.model_validate_json(recv(sub.handler, f"{robot_id}'s estimate").payload.to_bytes())
        if est.t == t:
            sub.undeclare()
            return est


def test_a_robot_publishes_its_observations_and_receives_its_estimates(deployment: Deployment) -> None:
    with deployment.robot("r1") as r1:
        est = _put_and_get_estimate(r1, "r1", 1001.0)
        assert est.robot_id == "r1" and 1 <= est.cell <= 15
        answer = ok_json(ask(r1, wire.localize_key(), json.dumps({"bearings": survey(1)[0].bearings})))
        assert isinstance(answer, dict) and answer["model_version"] >= 1
    stored = deployment.service.store.list_observations(robot_id="r1")
    assert 1001.0 in {o.t for o in stored}


def test_a_robot_cannot_reach_models_while_the_service_user_can(deployment: Deployment) -> None:
    with deployment.admin() as admin, deployment.robot("r1") as r1:
        admin.declare_queryable("bearloc/models/train", lambda q: q.reply(q.key_expr, b"trained"))
        writes = admin.declare_subscriber("bearloc/models/**", zenoh.handlers.FifoChannel(16))
        time.sleep(0.3)
        # the admin is answered on both keys...
        assert wire.ModelList.model_validate(ok_json(ask(admin, wire.models_key()))).active is not None
        assert ask(admin, "bearloc/models/train").ok is not None
        # ...the robot on neither: the router drops its queries
        assert list(r1.get(wire.models_key(), timeout=QUIET_S)) == []
        assert list(r1.get("bearloc/models/train", payload=b"{}", timeout=QUIET_S)) == []
        # and its writes there never arrive (its own observation, sent after, does: order is kept)
        r1.put("bearloc/models/train", b"{}", congestion_control=BLOCK)
        r1.delete("bearloc/models/1", congestion_control=BLOCK)
        _put_and_get_estimate(r1, "r1", 1002.0)
        assert writes.handler.try_recv() is None


def test_a_robot_cannot_publish_as_another_robot_nor_read_its_estimates(deployment: Deployment) -> None:
    with deployment.robot("r1") as r1, deployment.robot("r2") as r2:
        spy = r1.declare_subscriber(wire.estimate_key("r2"), zenoh.handlers.FifoChannel(16))
        r1.put(wire.observation_key("r2"), _observation("r2", 2001.0), congestion_control=BLOCK)
        _put_and_get_estimate(r1, "r1", 2002.0)  # r1's own traffic after it went through
        _put_and_get_estimate(r2, "r2", 2003.0)  # r2 is served...
        assert spy.handler.try_recv() is None  # ...and r1 saw none of r2's estimates
    r2_rows = {o.t for o in deployment.service.store.list_observations(robot_id="r2")}
    assert 2003.0 in r2_rows and 2001.0 not in r2_rows


def test_a_robot_with_a_wrong_password_is_not_let_in(deployment: Deployment) -> None:
    with pytest.raises(zenoh.ZError):
        zenoh.open(session_config(deployment.port, mode="client", user="robot-r1", password="guess"))
