"""``bearloc serve``: run the localization service (REST via uvicorn + the zenoh node) in one process.

Settings come from the environment / ``BEARLOC_CONFIG`` (see the README);
the flags override the few that are handy on a command line.  The runtime
starts before uvicorn, so a start-up failure is one line on stderr and exit
status 2.  uvicorn owns SIGINT/SIGTERM: it stops serving and runs the app's
lifespan shutdown, which closes the zenoh node, the engine and the store.
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import sys
from pathlib import Path
from typing import Any

import uvicorn
import zenoh
from pydantic import ValidationError
from pydantic_settings import SettingsError

from service.api.app import create_app
from service.bootstrap import build
from service.core.errors import BearlocError
from service.settings import Settings, unknown_environment
from service.store import StoreOpenError
from service.wire import first_complaint
from service.zenoh_config import zenoh_reason


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``bearloc serve`` (each overrides the matching setting)."""
    parser.add_argument("--host", help="address to bind (settings: api.host, default 127.0.0.1)")
    parser.add_argument("--port", type=int, help="TCP port (settings: api.port, default 8000)")
    parser.add_argument("--db", type=Path, help="SQLite file (settings: store.path, default ./data/bearloc.db)")
    parser.add_argument(
        "--site",
        action="append",
        type=Path,
        metavar="FILE",
        help="a site document (.json / .toml) to serve, repeatable (settings: sites)",
    )
    parser.add_argument("--default-site", help="the site of the routes without /sites/{site} (default paper)")
    parser.add_argument("--no-zenoh", action="store_true", help="serve REST only (settings: zenoh.enabled)")
    parser.add_argument(
        "--zenoh-listen", action="append", metavar="ENDPOINT", help="zenoh listen endpoint, repeatable (tcp/H:P)"
    )
    parser.add_argument("--log-level", help="log level (settings: log_level, default info)")


def settings_from_args(args: argparse.Namespace) -> Settings:
    """Settings from the environment / config file, with the command-line flags applied on top."""
    base = Settings()
    data: dict[str, Any] = base.model_dump()
    if args.host is not None:
        data["api"]["host"] = args.host
    if args.port is not None:
        data["api"]["port"] = args.port
    if args.db is not None:
        data["store"]["path"] = args.db
    if args.site:
        data["sites"] = [*data["sites"], *(str(p) for p in args.site)]
    if args.default_site is not None:
        data["default_site"] = args.default_site
    if args.no_zenoh:
        data["zenoh"]["enabled"] = False
    if args.zenoh_listen:
        data["zenoh"]["listen"] = list(args.zenoh_listen)
    if args.log_level is not None:
        data["log_level"] = args.log_level
    data["api_key"] = base.api_key
    if base.zenoh.password is not None:
        data["zenoh"]["password"] = base.zenoh.password
    return Settings.model_validate(data)


def serve(settings: Settings, sock: socket.socket) -> None:
    """Build and start the runtime, then serve it on ``sock`` (see :func:`bind_port`) until SIGINT/SIGTERM.

    Everything that can refuse to start happens before uvicorn runs, so that it
    reaches :func:`run` as one error rather than as uvicorn's or the lifespan's
    traceback: :func:`run` binds the port first, then the store and the zenoh
    node open here.  The app's lifespan finds the runtime started and closes it
    on shutdown, before uvicorn re-raises the signal that stopped it;
    ``runtime.close`` is safe to call twice, and the ``finally`` covers a
    uvicorn that failed on its own.
    """
    runtime = build(settings)
    try:
        runtime.start()
        config = uvicorn.Config(create_app(runtime), log_level=settings.log_level, access_log=False, lifespan="on")
        host, port = sock.getsockname()[:2]
        logging.getLogger("bearloc").info("serving REST on http://%s:%d (OpenAPI at /docs)", host, port)
        uvicorn.Server(config).run(sockets=[sock])
    finally:
        runtime.close()


def bind_port(host: str, port: int) -> socket.socket:
    """A TCP socket bound to ``host:port`` for uvicorn to listen on (``SO_REUSEADDR``, as uvicorn binds its own).

    Raises ``OSError`` when the port is taken or the host does not resolve.
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    return sock


def run(args: argparse.Namespace) -> int:
    """Entry point of ``bearloc serve``; exit status 2 with one clear line when it cannot start (bad settings, a
    store that cannot be opened, a bad site document or an unknown default site, a zenoh endpoint that is
    malformed or taken)."""
    log = logging.getLogger("bearloc")
    try:
        settings = settings_from_args(args)
    except ValidationError as exc:
        field, message = first_complaint(exc)
        print(f"bearloc serve: invalid settings: {field}: {message}", file=sys.stderr)
        return 2
    except SettingsError as exc:  # an environment value that is not the JSON a list or group field needs
        hint = "lists and groups are JSON, e.g. BEARLOC_ZENOH__LISTEN='[\"tcp/127.0.0.1:7447\"]'"
        print(f"bearloc serve: invalid settings: {exc} ({hint})", file=sys.stderr)
        return 2
    except (OSError, ValueError) as exc:  # the BEARLOC_CONFIG file: missing, unreadable, not TOML / JSON
        print(f"bearloc serve: cannot read the settings file: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    for name in unknown_environment(os.environ):
        log.warning("%s names no setting and is ignored (a typo?)", name)
    try:
        sock = bind_port(settings.api.host, settings.api.port)
    except OSError as exc:  # the port is taken, the host does not resolve
        log.error("cannot serve on %s:%d: %s", settings.api.host, settings.api.port, exc.strerror or exc)
        return 2
    try:
        serve(settings, sock)
    except (StoreOpenError, BearlocError) as exc:
        log.error("%s", exc)
        return 2
    except zenoh.ZError as exc:
        log.error("cannot open the zenoh session on %s: %s", settings.zenoh.listen, zenoh_reason(exc))
        return 2
    finally:
        sock.close()
    return 0
