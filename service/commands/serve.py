"""``bearloc serve``: run the localization service (REST via uvicorn + the zenoh node) in one process.

Settings come from the environment / ``BEARLOC_CONFIG`` (see the README);
the flags override the few that are handy on a command line.  uvicorn owns
SIGINT/SIGTERM: it stops serving and runs the app's lifespan shutdown, which
closes the zenoh node, the engine and the store.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

import uvicorn

from service.api.app import create_app
from service.bootstrap import build
from service.settings import Settings
from service.store import StoreOpenError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``bearloc serve`` (each overrides the matching setting)."""
    parser.add_argument("--host", help="address to bind (settings: api.host, default 127.0.0.1)")
    parser.add_argument("--port", type=int, help="TCP port (settings: api.port, default 8000)")
    parser.add_argument("--db", type=Path, help="SQLite file (settings: store.path, default ./data/bearloc.db)")
    parser.add_argument("--world", help="world preset (settings: model.world, default paper)")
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
    if args.world is not None:
        data["model"]["world"] = args.world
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


def serve(settings: Settings) -> None:
    """Build the runtime and serve it until SIGINT/SIGTERM."""
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    app = create_app(build(settings))
    uvicorn.run(
        app,
        host=settings.api.host,
        port=settings.api.port,
        log_level=settings.log_level.lower(),
        access_log=False,
        lifespan="on",
    )


def run(args: argparse.Namespace) -> int:
    """Entry point of ``bearloc serve``; exit status 2 with one clear line when the store cannot be opened."""
    try:
        serve(settings_from_args(args))
    except StoreOpenError as exc:
        logging.getLogger("bearloc").error("%s", exc)
        return 2
    return 0
