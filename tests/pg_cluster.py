"""A throwaway PostgreSQL cluster for the tests: ``initdb`` in a temporary folder, the server on a free loopback port.

Started and stopped with the server's own tools (``initdb``, ``pg_ctl``) found
under ``/usr/lib/postgresql/*/bin`` (the highest version; Debian's ``postgresql``
package), never the machine's service.  Its unix socket lives in the same
folder; clients connect over TCP to ``127.0.0.1:port`` as the superuser
``bearloc`` with trust authentication (loopback only, a test cluster).

PostgreSQL refuses to run as root.  As root (CI), the cluster belongs to an
unprivileged account (``postgres`` when it exists, else ``nobody``): the folder
is made in ``/tmp`` (not under pytest's ``tmp_path``, whose parents are private
to root) and handed to that account, and every server tool runs through
``runuser -u ACCOUNT --``.
"""

from __future__ import annotations

import glob
import os
import pwd
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

from client.local import free_port

SUPERUSER = "bearloc"


def find_bindir() -> Path | None:
    """The ``bin`` folder of the highest PostgreSQL version installed, or ``None`` when there is none."""
    found = [Path(p).parent for p in glob.glob("/usr/lib/postgresql/*/bin/initdb")]

    def version(bindir: Path) -> tuple[int, ...]:
        return tuple(int(n) for n in re.findall(r"\d+", bindir.parent.name)) or (0,)

    return max(found, key=version) if found else None


def _account() -> str | None:
    """The unprivileged account to run the server as when this process is root (``None``: run as ourselves)."""
    if os.geteuid() != 0:
        return None
    for name in ("postgres", "nobody"):
        try:
            pwd.getpwnam(name)
            return name
        except KeyError:
            continue
    raise RuntimeError("running as root and neither a 'postgres' nor a 'nobody' account exists to run PostgreSQL")


class Cluster:
    """One temporary cluster: :meth:`start` (initdb on first start), :meth:`stop`, :meth:`destroy`."""

    def __init__(self, bindir: Path) -> None:
        self.bindir = bindir
        self.account = _account()
        self.folder = Path(tempfile.mkdtemp(prefix="bearloc-pg-", dir="/tmp"))
        if self.account is not None:
            entry = pwd.getpwnam(self.account)
            os.chown(self.folder, entry.pw_uid, entry.pw_gid)
        self.data = self.folder / "data"
        self.log = self.folder / "server.log"
        self.port = free_port()
        self._initialised = False

    def _run(self, *args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
        cmd = [str(self.bindir / args[0]), *args[1:]]
        if self.account is not None:
            cmd = ["runuser", "-u", self.account, "--", *cmd]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=self.folder)
        if done.returncode != 0:
            tail = self.log.read_text()[-2000:] if self.log.exists() else ""
            raise RuntimeError(f"{' '.join(cmd)} failed ({done.returncode}): {done.stderr.strip()}\n{tail}")
        return done

    def url(self, dbname: str = "postgres") -> str:
        """The libpq URL of database ``dbname`` on this cluster."""
        return f"postgresql://{SUPERUSER}@127.0.0.1:{self.port}/{dbname}"

    def start(self) -> None:
        """Start the server (``initdb`` first, once) and wait until it accepts connections."""
        if not self._initialised:
            self._run("initdb", "-D", str(self.data), "-U", SUPERUSER, "--auth=trust", "-E", "UTF8", "--no-sync")
            self._initialised = True
        options = f"-p {self.port} -k {self.folder} -c listen_addresses=127.0.0.1 -c fsync=off -c max_connections=300"
        self._run("pg_ctl", "-D", str(self.data), "-l", str(self.log), "-w", "-t", "120", "-o", options, "start")

    def stop(self) -> None:
        """Stop the server (``pg_ctl stop -m fast``: open connections are ended, the data stays)."""
        self._run("pg_ctl", "-D", str(self.data), "-m", "fast", "-w", "-t", "120", "stop")

    def running(self) -> bool:
        """Whether the server is up (``pg_ctl status``)."""
        try:
            self._run("pg_ctl", "-D", str(self.data), "status")
        except RuntimeError:
            return False
        return True

    def destroy(self) -> None:
        """Stop the server when it runs and delete the folder."""
        try:
            if self._initialised and self.running():
                self.stop()
        finally:
            shutil.rmtree(self.folder, ignore_errors=True)
