"""``python -m service`` (the command the container runs) refusing to start: one line on stderr, exit status 2."""

from __future__ import annotations

import socket
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from tests.e2e.harness import REPO, child_env, free_port


def _serve(*args: str, port: int | None = None, **env: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "service", "--port", str(port or free_port()), *args],
        env=child_env(**env), cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def _assert_refused(done: subprocess.CompletedProcess[str], says: str) -> None:
    """Exit status 2, ``says`` on stderr, and no traceback."""
    assert done.returncode == 2 and says in done.stderr, done.stderr
    assert "Traceback" not in done.stderr


@contextmanager
def _taken_port() -> Iterator[int]:
    """A loopback port something else listens on."""
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        yield taken.getsockname()[1]


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--default-site", "nope", "--no-zenoh"], "default_site 'nope' is not a site"),
        (["--log-level", "bogus", "--no-zenoh"], "log_level"),
        (["--zenoh-listen", "garbage"], "cannot open the zenoh session on ['garbage']"),
    ],
)
def test_bad_start_up_options_are_one_line_and_exit_2(tmp_path: Path, args: list[str], says: str) -> None:
    done = _serve("--db", str(tmp_path / "b.db"), *args)
    _assert_refused(done, says)


def test_a_zenoh_endpoint_already_taken_is_one_line_and_exit_2(tmp_path: Path) -> None:
    with _taken_port() as port:
        done = _serve("--db", str(tmp_path / "b.db"), "--zenoh-listen", f"tcp/127.0.0.1:{port}")
    _assert_refused(done, "Address already in use")


def test_a_store_folder_that_cannot_be_made_is_one_line_and_exit_2(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("not a folder")
    _assert_refused(_serve("--db", str(tmp_path / "file" / "b.db"), "--no-zenoh"), "cannot create its folder")


@pytest.mark.parametrize(
    ("env", "file_text", "says"),
    [
        ({"BEARLOC_ZENOH__LISTEN": "tcp/127.0.0.1:7447"}, None, "lists and groups are JSON"),
        ({"BEARLOC_CONFIG": "/nonexistent/bearloc.toml"}, None, "is not a file"),
        ({}, "model = [", "cannot read the settings file"),
    ],
    ids=["list-not-json", "missing-file", "bad-toml"],
)
def test_settings_that_cannot_be_read_are_one_line_and_exit_2(
    tmp_path: Path, env: dict[str, str], file_text: str | None, says: str
) -> None:
    if file_text is not None:
        (tmp_path / "bearloc.toml").write_text(file_text)
        env = {**env, "BEARLOC_CONFIG": str(tmp_path / "bearloc.toml")}
    done = _serve("--db", str(tmp_path / "b.db"), "--no-zenoh", **env)
    _assert_refused(done, says)


def test_a_rest_port_already_taken_is_one_line_and_exit_2(tmp_path: Path) -> None:
    with _taken_port() as port:
        done = _serve("--db", str(tmp_path / "b.db"), "--no-zenoh", port=port)
    _assert_refused(done, f"cannot serve on 127.0.0.1:{port}")


@pytest.mark.parametrize(
    ("env", "says"),
    [
        ({"BEARLOC_API_KEY": ""}, "the API key is empty"),
        ({"BEARLOC_GRAPH__MIN_OBSERVATIONS": "1000", "BEARLOC_GRAPH__MAX_OBSERVATIONS": "300"}, "exceeds"),
        ({"BEARLOC_MODEL__REG": "inf"}, "model.reg"),
        ({"BEARLOC_GRAPH__METHOD": "bogus"}, "graph.method"),
        ({"BEARLOC_ZENOH__USERNAME": "u"}, "username and password go together"),
        ({"BEARLOC_ZENOH__WORKERS": "100000"}, "zenoh.workers"),
    ],
    ids=["empty-key", "min-over-max", "inf", "method", "user-alone", "workers"],
)
def test_settings_that_cannot_work_are_refused_at_start(tmp_path: Path, env: dict[str, str], says: str) -> None:
    done = _serve("--db", str(tmp_path / "b.db"), "--no-zenoh", **env)
    _assert_refused(done, says)
