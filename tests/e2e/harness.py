"""Real services for the e2e, client and sim_robot tests.

* :class:`ServiceThread`: ``create_app(build(settings))`` under uvicorn in a
  thread of the test process, REST and the zenoh node on free loopback ports
  (gives the test the runtime, e.g. to read the engine).
* :func:`start_service_process`: ``python -m service`` as a subprocess, the way
  ``make demo`` and the containers run it.

Waiting helpers poll with a generous deadline and fail only when the thing
never happens; nothing asserts on how long anything took.
"""

from __future__ import annotations

import os
import subprocess
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import httpx
import numpy as np
from pydantic import SecretStr

from client.local import free_port
from service import wire
from service.core.world import paper_world
from service.settings import Settings
from sim_robot import survey
from tests.api.servers import ThreadServer

T = TypeVar("T")
DEADLINE_S = 45.0
REPO = Path(__file__).resolve().parents[2]


def wait_for(probe: Callable[[], T | None], what: str, deadline_s: float = DEADLINE_S, every_s: float = 0.05) -> T:
    """Poll ``probe`` until it returns something truthy; fail with ``what`` after ``deadline_s``."""
    end = time.monotonic() + deadline_s
    while True:
        value = probe()
        if value:
            return value
        if time.monotonic() > end:
            raise AssertionError(f"never happened: {what}")
        time.sleep(every_s)


def healthy(base_url: str) -> bool:
    """Whether ``GET /healthz`` answers 200 now."""
    try:
        return httpx.get(base_url + "/healthz", timeout=1.0).status_code == 200
    except httpx.TransportError:
        return False


def service_settings(db: Path, zenoh_port: int, **groups: dict[str, Any]) -> Settings:
    """Settings for a test service on ``db``: zenoh peer on ``tcp/127.0.0.1:zenoh_port``, quick snapshots."""
    data: dict[str, Any] = {
        "store": {"path": db, "synchronous": "NORMAL"},
        "zenoh": {"listen": [f"tcp/127.0.0.1:{zenoh_port}"]},
        "model": {"snapshot_every_s": 0.5},
        "graph": {"enabled": False},
    }
    for key, value in groups.items():
        data[key] = {**data.get(key, {}), **value}
    return Settings(**data)


class ServiceThread(ThreadServer):
    """The service (REST + zenoh node on its own free port) under uvicorn in a background thread."""

    def __init__(self, db: Path, *, api_key: str | None = None, **groups: dict[str, Any]) -> None:
        self.zenoh_port = free_port()
        self.zenoh_endpoint = f"tcp/127.0.0.1:{self.zenoh_port}"
        settings = service_settings(db, self.zenoh_port, **groups)
        if api_key is not None:
            settings = settings.model_copy(update={"api_key": SecretStr(api_key)})
        super().__init__(settings, join_s=DEADLINE_S, healthy_s=DEADLINE_S)

    @property
    def url(self) -> str:
        """The REST base URL, ``http://127.0.0.1:PORT``."""
        return self.base_url


def child_env(**extra: str) -> dict[str, str]:
    """The environment for a subprocess of the project (repo importable, quiet logs)."""
    return {**os.environ, "PYTHONPATH": str(REPO), "BEARLOC_LOG_LEVEL": "warning", **extra}


def start_service_process(cmd: Sequence[str], url: str, env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    """Start the service command ``cmd`` (stdout+stderr to ``log``) and wait until ``url`` is healthy."""
    with open(log, "wb") as out:
        proc = subprocess.Popen(list(cmd), env=env, cwd=REPO, stdout=out, stderr=subprocess.STDOUT)

    def up() -> bool:
        if proc.poll() is not None:
            raise AssertionError(f"service exited with {proc.returncode}:\n{log.read_text()}")
        return healthy(url)

    wait_for(up, f"service at {url} healthy")
    return proc


def survey_observations(n_per_cell: int, seed: int = 0, robot_id: str = "surveyor") -> list[wire.Observation]:
    """Labelled paper-world observations: ``n_per_cell`` noisy (1 degree) vectors at random spots of each cell."""
    return survey.survey_observations(
        paper_world(), n_per_cell, noise_rad=float(np.deg2rad(1.0)), seed=seed, robot_id=robot_id, with_cell=True
    )
