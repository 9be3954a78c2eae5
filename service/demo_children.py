"""The demo's child processes (the service and the robots): starting ports, following, stopping, the stop line."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import IO, Any

from client.local import free_port

#: how long a child gets to stop after its signal before it is killed, seconds
STOP_TIMEOUT_S = 15.0


def _port_is_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def pick_port(wanted: int) -> int:
    """``wanted`` when it is free on 127.0.0.1, otherwise any free port (``0`` also means any)."""
    return wanted if wanted and _port_is_free(wanted) else free_port()


@dataclass
class Child:
    """A subprocess the demo started, the site it works in (robots), and the newest JSON status line it printed."""

    name: str
    role: str
    proc: subprocess.Popen[str]
    site: str | None = None
    report: dict[str, Any] = field(default_factory=dict)
    reader: threading.Thread | None = None

    def follow(self, passthrough: IO[str] | None) -> None:
        """Read the child's stdout in a thread: JSON lines become ``report``, anything else is passed through."""

        def read() -> None:
            assert self.proc.stdout is not None
            for line in self.proc.stdout:
                try:
                    doc = json.loads(line)
                except ValueError:
                    doc = None
                if isinstance(doc, dict):
                    self.report = doc
                elif passthrough is not None and line.strip():
                    print(f"  {self.name}: {line.rstrip()}", file=passthrough, flush=True)

        self.reader = threading.Thread(target=read, name=f"demo-read-{self.name}", daemon=True)
        self.reader.start()

    def stop(self, sig: int | None = signal.SIGINT, timeout: float = STOP_TIMEOUT_S) -> int:
        """Signal the child (once: ``sig=None`` when it was already signalled), wait, kill it after ``timeout``.

        A second signal must not follow the first: Python restores the default
        handlers while it finalises, so a late second SIGINT would kill a child
        that is already exiting cleanly.  Returns the exit status.
        """
        if self.proc.poll() is None:
            if sig is not None:
                self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.reader is not None:
            self.reader.join(timeout=5)
        return int(self.proc.returncode)


def stopped_cleanly(code: int) -> bool:
    """Whether a child's exit status is a clean stop: 0, or ended by the demo's own SIGTERM / SIGINT."""
    return code in (0, -signal.SIGTERM, -signal.SIGINT)


def stop_line(codes: Sequence[tuple[str, int]]) -> str:
    """The summary's last line: ``stopped cleanly: ...`` naming every process, or which ones failed and how."""
    if not codes:  # --attach: the processes are someone else's
        return "stopped cleanly: no processes of its own (attached)"
    names = ", ".join(name for name, _ in codes)
    failed = [f"{name} (exit status {code})" for name, code in codes if not stopped_cleanly(code)]
    return f"failed to stop cleanly: {', '.join(failed)}" if failed else f"stopped cleanly: {names}"


def robot_table(children: Sequence[Child]) -> list[str]:
    """The summary's table: per robot its site, role, sent, estimates, accuracy, mean error, model (from the
    newest JSON status line it printed), a rule under the header."""
    rows = [("robot", "site", "role", "sent", "estimates", "accuracy", "last 100", "mean error", "model")]
    for c in children:
        if c.role == "service":
            continue
        r = c.report
        acc, recent, err = r.get("accuracy"), r.get("recent_accuracy"), r.get("mean_error_m")
        rows.append(
            (
                c.name,
                c.site or "-",
                c.role,
                str(r.get("sent", 0)),
                str(r.get("estimates", 0)),
                "-" if acc is None else f"{100 * acc:.1f}%",
                "-" if recent is None else f"{100 * recent:.1f}%",
                "-" if err is None else f"{err:.2f} m",
                "-" if r.get("model_version") is None else f"v{r['model_version']}",
            )
        )
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip() for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return lines
