"""Reaching a bearloc service started on this machine: a free loopback port, and waiting until it is healthy.

The demo, the benchmarks and the tests all start real servers on 127.0.0.1;
they share these two helpers instead of each carrying its own copy.
"""

from __future__ import annotations

import signal
import socket
import subprocess
import time
from typing import Any

import httpx


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_healthy(base_url: str, proc: subprocess.Popen[bytes] | None = None, deadline_s: float = 60.0) -> None:
    """Poll ``GET {base_url}/healthz`` until it answers 200.

    Raises ``RuntimeError`` when ``proc`` (the server's process, if known) exits
    first, and ``TimeoutError`` when ``deadline_s`` seconds pass.
    """
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode} before it was healthy")
        try:
            if httpx.get(base_url + "/healthz", timeout=1.0).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.05)
    raise TimeoutError(f"{base_url} never became healthy within {deadline_s:g} s")


def stop_process(proc: subprocess.Popen[Any], timeout_s: float = 30.0, *, sig: int = signal.SIGTERM) -> int:
    """Send ``sig`` (SIGTERM) to ``proc`` and wait for its clean shutdown (SIGKILL after ``timeout_s``).

    Returns the exit status.
    """
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return int(proc.returncode)
