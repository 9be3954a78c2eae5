"""Fixtures for the zenoh front door: a real Engine on a SQLite file, the node on a free loopback port,
and plain zenoh sessions connecting to it (multicast scouting off everywhere).

Waiting helpers poll with a generous deadline: they wait for something to
happen and fail only if it never does; no test asserts on how long it took.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TypeVar

import numpy as np
import pytest
import zenoh

from client.local import free_port
from service import wire
from service.core.walk import random_walk
from service.core.world import noisy_bearings, preset
from service.settings import GraphSettings, Settings, StoreSettings, ZenohSettings
from service.sites import Sites
from service.telemetry import Telemetry
from service.zenoh_config import build_config
from service.zenoh_node import ZenohNode
from sim_robot.survey import survey_observations

T = TypeVar("T")
DEADLINE_S = 15.0


def session_config(
    port: int, *, mode: str = "peer", user: str | None = None, password: str | None = None
) -> zenoh.Config:
    """A test session that connects to ``tcp/127.0.0.1:port``, listens nowhere, never scouts by multicast."""
    cfg: dict[str, object] = {
        "mode": mode,
        "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}},
    }
    if user is not None:
        cfg["transport"] = {"auth": {"usrpwd": {"user": user, "password": password}}}
    return zenoh.Config.from_json5(json.dumps(cfg))


def router_session(port: int) -> zenoh.Session:
    """A zenoh router on ``tcp/127.0.0.1:port``, multicast scouting off, built like the service's own sessions."""
    return zenoh.open(build_config(ZenohSettings(mode="router", listen=[f"tcp/127.0.0.1:{port}"])))


def wait_for(probe: Callable[[], T | None], what: str, deadline_s: float = DEADLINE_S) -> T:
    """Poll ``probe`` until it returns something other than ``None``/``False``; fail after ``deadline_s``."""
    end = time.monotonic() + deadline_s
    while True:
        value = probe()
        if value is not None and value is not False:
            return value
        if time.monotonic() > end:
            raise AssertionError(f"never happened: {what}")
        time.sleep(0.01)


def recv(handler: zenoh.handlers.Handler[T], what: str) -> T:
    """The next item of a channel, waiting up to the deadline."""
    return wait_for(handler.try_recv, what)


def make_settings(db: Path, port: int, *, graph: bool = False, **zenoh_fields: object) -> Settings:
    """Service settings on ``db`` with the node listening on ``tcp/127.0.0.1:port``; graph off unless asked."""
    return Settings(
        store=StoreSettings(path=db, synchronous="NORMAL"),
        graph=GraphSettings(enabled=graph, min_observations=200),
        zenoh=ZenohSettings(listen=[f"tcp/127.0.0.1:{port}"], **zenoh_fields),  # type: ignore[arg-type]
    )


def survey(n_per_cell: int, seed: int = 0, robot_id: str = "surveyor") -> list[wire.Observation]:
    """Labelled observations (true position known) in every cell of the paper world, bearings with 0.05 rad noise."""
    return survey_observations(preset("paper"), n_per_cell, noise_rad=0.05, seed=seed, robot_id=robot_id, timed=True)


def walk(n: int, seed: int = 0, robot_id: str = "walker") -> list[wire.Observation]:
    """``n`` time-ordered observations of a 0.2 m-step random walk in the paper world (0.01 rad noise)."""
    world = preset("paper")
    rng = np.random.default_rng(seed)
    xy = random_walk(world, n, 0.2, rng)
    bearings = noisy_bearings(world, xy, 0.01, rng)
    return [
        wire.Observation(
            robot_id=robot_id, bearings=b.tolist(), position=wire.Position(x=float(p[0]), y=float(p[1])), t=float(i)
        )
        for i, (b, p) in enumerate(zip(bearings, xy, strict=True))
    ]


class Service:
    """A running service: store + engine + zenoh node, and the port test sessions connect to."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        endpoints = settings.zenoh.listen or settings.zenoh.connect
        self.port = int(endpoints[0].rsplit(":", 1)[1])  # where test sessions connect: the node or its router
        self.sites = Sites(settings, Telemetry())
        self.sites.start()
        self.engine = self.sites.default
        self.store = self.engine.store
        self.node = ZenohNode(settings.zenoh, self.sites)

    def train(self, n_per_cell: int = 12) -> int:
        """Store a labelled survey and train; returns the active version."""
        self.engine.observe_many(survey(n_per_cell))
        return self.engine.train(wire.TrainRequest()).version

    def close(self) -> None:
        self.node.close()
        self.sites.close()


def connect(port: int, **kwargs: object) -> zenoh.Session:
    """Open a test session to the node and wait until the node's declarations have reached it.

    The node declares its liveliness token after its subscriber and queryables,
    so once the token is visible here, everything declared before it is too.
    """
    session = zenoh.open(session_config(port, **kwargs))  # type: ignore[arg-type]
    tokens = session.liveliness().declare_subscriber(
        wire.service_liveliness_key(), zenoh.handlers.FifoChannel(16), history=True
    )
    recv(tokens.handler, "the service's liveliness token")
    tokens.undeclare()
    return session


@pytest.fixture
def service(tmp_path: Path) -> Iterator[Service]:
    """An untrained service with its node started."""
    svc = Service(make_settings(tmp_path / "bearloc.db", free_port()))
    svc.node.start()
    yield svc
    svc.close()


@pytest.fixture
def trained(tmp_path: Path) -> Iterator[Service]:
    """A service with an active model (labelled survey of the paper world) and its node started."""
    svc = Service(make_settings(tmp_path / "bearloc.db", free_port()))
    svc.train()
    svc.node.start()
    yield svc
    svc.close()


@pytest.fixture
def client(trained: Service) -> Iterator[zenoh.Session]:
    """A plain zenoh session connected to the trained service's node."""
    with connect(trained.port) as session:
        yield session


def ask(session: zenoh.Session, key: str, body: str | bytes | None = None) -> zenoh.Reply:
    """One ``get`` on ``key`` with ``body``; asserts exactly one reply came back."""
    replies = list(session.get(key, payload=body, timeout=DEADLINE_S))
    assert len(replies) == 1, f"expected one reply on {key}, got {len(replies)}"
    return replies[0]


def ok_json(reply: zenoh.Reply) -> object:
    """The JSON body of a successful reply (fails with the error body otherwise)."""
    assert reply.err is None, reply.err.payload.to_string()
    assert reply.ok is not None
    return json.loads(reply.ok.payload.to_bytes())


def err_json(reply: zenoh.Reply) -> wire.ErrorReply:
    """The ErrorReply of a ``reply_err`` (fails if the reply was not an error)."""
    assert reply.err is not None, f"expected reply_err, got {reply.ok.payload.to_string() if reply.ok else None}"
    return wire.ErrorReply.model_validate_json(reply.err.payload.to_bytes())


def metric_value(text: str, name: str, **labels: str) -> float:
    """The value of sample ``name{labels}`` in a Prometheus text exposition (0 when absent)."""
    want = ",".join(f'{k}="{v}"' for k, v in sorted(labels.items()))
    for line in text.splitlines():
        if line.startswith(name + "{") or line.startswith(name + " "):
            head, _, value = line.rpartition(" ")
            got = head[len(name) :].strip("{}")
            if ",".join(sorted(got.split(","))) == want:
                return float(value)
    return 0.0
