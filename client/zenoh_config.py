"""A ``zenoh.Config`` for client-side sessions (robots, the zenoh client, tests).

Every session bearloc opens outside the service goes through :func:`session_config`,
so none of them ever scouts by multicast: peers are found only through the
explicit ``connect`` / ``listen`` endpoints (e.g. ``tcp/127.0.0.1:7447`` or, in
compose, ``tcp/router:7447``).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any, Literal

import zenoh

Mode = Literal["peer", "client", "router"]


def config_dict(
    connect: Sequence[str] = (),
    listen: Sequence[str] | None = None,
    mode: Mode = "peer",
    username: str | None = None,
    password: str | None = None,
) -> dict[str, Any]:
    """The session's configuration as a plain dict (JSON-serialisable, easy to inspect).

    Args:
        connect: endpoints to connect to, e.g. ``["tcp/127.0.0.1:7447"]``.
        listen: endpoints to listen on.  ``None`` means ``["tcp/127.0.0.1:0"]``
            for a peer (a free loopback port: in zenoh 1.x a router does not
            forward between two peers, so peers that meet through a router's
            gossip must be able to open links to each other) and nothing for
            a client; a router must be given its endpoints.
        mode: ``"peer"`` (default), ``"client"`` (everything goes through the
            endpoint it connects to) or ``"router"`` (tests stand one in for the
            router container).
        username, password: zenoh user/password authentication, both or neither.
    """
    cfg: dict[str, Any] = {
        "mode": mode,
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}},
    }
    if listen is None and mode == "peer":
        listen = ["tcp/127.0.0.1:0"]
    if listen is not None:
        cfg["listen"] = {"endpoints": list(listen)}
    if (username is None) != (password is None):
        raise ValueError("zenoh username and password go together: give both or neither")
    if username is not None and password is not None:
        cfg["transport"] = {"auth": {"usrpwd": {"user": username, "password": password}}}
    return cfg


def session_config(
    connect: Sequence[str] = (),
    listen: Sequence[str] | None = None,
    mode: Mode = "peer",
    username: str | None = None,
    password: str | None = None,
) -> zenoh.Config:
    """A ``zenoh.Config`` built from :func:`config_dict` (multicast scouting always off)."""
    return zenoh.Config.from_json5(json.dumps(config_dict(connect, listen, mode, username, password)))
