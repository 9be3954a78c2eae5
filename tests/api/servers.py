"""Real servers for the REST tests: uvicorn in a thread (fast) or in a subprocess (killable with -9).

Both listen on a free loopback port and are ready once ``GET /healthz`` answers;
both stop cleanly.  Waiting helpers poll with a generous deadline and fail only
if the thing never happens: nothing here asserts on how long it took.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Self

import numpy as np
import uvicorn

from client.local import free_port, stop_process, wait_healthy
from service import wire
from service.api.app import create_app
from service.bootstrap import Runtime, build
from service.core.world import World, noisy_bearings, paper_world
from service.engine import Engine
from service.settings import Settings
from service.store import Store
from sim_robot.survey import survey_observations

DEADLINE_S = 30.0
REPO = Path(__file__).resolve().parents[2]


def settings_for(db: Path, **overrides: Any) -> Settings:
    """Settings for a test server: its own SQLite file, zenoh off, small graph threshold."""
    data: dict[str, Any] = {
        "store": {"path": db},
        "zenoh": {"enabled": False},
        "graph": {"min_observations": 100, "max_observations": 400},
    }
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key] = {**data[key], **value}
        else:
            data[key] = value
    return Settings(**data)


class ThreadServer:
    """uvicorn serving ``create_app(build(settings))`` in a background thread of this process.

    ``join_s`` bounds the wait for the server thread to stop; ``healthy_s``, the
    wait for ``/healthz`` on entry.
    """

    def __init__(self, settings: Settings, *, join_s: float = DEADLINE_S, healthy_s: float = 60.0) -> None:
        self.port = free_port()
        self.runtime: Runtime = build(settings)
        self.app = create_app(self.runtime)
        config = uvicorn.Config(self.app, host="127.0.0.1", port=self.port, log_level="warning", lifespan="on")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, name="uvicorn-test", daemon=True)
        self.base_url = f"http://127.0.0.1:{self.port}"
        self._join_s, self._healthy_s = join_s, healthy_s

    def __enter__(self) -> Self:
        self.thread.start()
        wait_healthy(self.base_url, deadline_s=self._healthy_s)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=self._join_s)


class ProcessServer:
    """``python -m service`` in a subprocess, configured by environment variables (kill -9 able)."""

    def __init__(self, db: Path, *, env: dict[str, str] | None = None, port: int | None = None) -> None:
        self.db = db
        self.port = port or free_port()
        self.base_url = f"http://127.0.0.1:{self.port}"
        self.env = {
            **os.environ,
            "BEARLOC_ZENOH__ENABLED": "false",
            "BEARLOC_LOG_LEVEL": "warning",
            "PYTHONPATH": str(REPO),
            **(env or {}),
        }
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> ProcessServer:
        """Start the process and wait until it is healthy."""
        cmd = [sys.executable, "-m", "service", "--host", "127.0.0.1", "--port", str(self.port), "--db", str(self.db)]
        self.proc = subprocess.Popen(cmd, env=self.env, cwd=REPO)
        wait_healthy(self.base_url, proc=self.proc)
        return self

    def kill9(self) -> None:
        """SIGKILL: no shutdown code runs at all."""
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=DEADLINE_S)

    def stop(self) -> int:
        """SIGTERM and wait for a clean exit; returns the exit status."""
        assert self.proc is not None
        return stop_process(self.proc, DEADLINE_S)

    def __enter__(self) -> ProcessServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


# -- data -------------------------------------------------------------------------------


def survey(
    n_per_cell: int, *, seed: int = 0, noise: float = 0.02, robot: str = "surveyor", world: World | None = None
) -> list[dict[str, Any]]:
    """Labelled observations (JSON dicts): ``n_per_cell`` noisy bearing vectors at random spots of every cell."""
    observations = survey_observations(
        world or paper_world(), n_per_cell, noise_rad=noise, seed=seed, robot_id=robot, timed=True
    )
    return [o.model_dump(mode="json", exclude_none=True) for o in observations]


def walk(
    n: int, *, seed: int = 1, noise: float = 0.005, robot: str = "walker", step: float = 0.1
) -> list[dict[str, Any]]:
    """Unlabelled observations along one random walk of ``n`` steps."""
    from service.core.walk import random_walk

    w = paper_world()
    rng = np.random.default_rng(seed)
    X = noisy_bearings(w, random_walk(w, n, step, rng), noise, rng)
    return [{"robot_id": robot, "t": float(i), "bearings": list(map(float, X[i]))} for i in range(n)]


@contextmanager
def cells_engine(db: Path, **model: Any) -> Iterator[Engine]:
    """A started engine (no server) over a real SQLite file at ``db``, trained on a noisy survey of the paper's room
    with graph and SOM off (a cells-only model: the one-query path's case); ``model`` overrides model settings."""
    cfg = Settings(
        store={"path": db},  # type: ignore[arg-type]
        zenoh={"enabled": False},  # type: ignore[arg-type]
        graph={"enabled": False},  # type: ignore[arg-type]
        model=model,  # type: ignore[arg-type]
    )
    store = Store(db)
    engine = Engine(store, cfg)
    engine.start()
    try:
        engine.observe_many(survey_observations(paper_world(), 30, noise_rad=0.02, seed=3, robot_id="survey"))
        engine.train(wire.TrainRequest())
        yield engine
    finally:
        engine.close()
        store.close()
