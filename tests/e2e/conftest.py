"""The end-to-end tests' shared Docker engine: started once per session, only when a test asks for it."""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.e2e.docker_engine import Engine, build_images, cache_dir, missing, start_engine, stop_engine, unmount_below


@pytest.fixture(scope="session")
def docker_engine() -> Iterator[Engine]:
    """A dockerd of the tests' own with the base and project images built (:mod:`tests.e2e.docker_engine`);
    stopped and its folder removed at the end of the session.  Skips, saying why, where it cannot run."""
    if why := missing():
        pytest.skip(why)
    root = Path(tempfile.mkdtemp(prefix="bld-", dir="/tmp"))  # short: unix socket paths live under it
    engine: Engine | None = None
    try:
        engine = start_engine(root)
        build_images(engine, cache_dir())
        yield engine
    finally:
        if engine is not None:
            stop_engine(engine)
        unmount_below(root)
        shutil.rmtree(root, ignore_errors=True)
