"""Turn :class:`~service.settings.ZenohSettings` into a ``zenoh.Config``.

The basics (mode, explicit listen/connect endpoints, multicast scouting, the
``user``/``password`` this node presents when it opens a link) come from
``ZenohSettings.to_zenoh_config_json5`` so there is one description of them.
This module adds what only the node needs:

* ``auth_dictionary_file``: a file of ``user:password`` lines that sessions
  connecting to *this* node's listen endpoints must match.  Zenoh only checks
  credentials on the accepting side when such a dictionary is configured; the
  ``user``/``password`` pair alone is what a node *presents*, not what it
  *requires*.
* A guard that multicast scouting stays off unless the settings explicitly turn
  it on (zenoh's own default is on).

Kept apart from ``zenoh_node`` so the config can be inspected (and tested) as
plain JSON without opening a session.
"""

from __future__ import annotations

import json
import re
from typing import Any

import zenoh

from service.settings import ZenohSettings


def config_dict(settings: ZenohSettings) -> dict[str, Any]:
    """The zenoh configuration for ``settings`` as a plain, JSON-serialisable dict.

    Multicast scouting is written out explicitly (``false`` unless
    ``settings.multicast_scouting``), so zenoh's default (on) never applies.
    """
    cfg: dict[str, Any] = json.loads(settings.to_zenoh_config_json5())
    cfg.setdefault("scouting", {}).setdefault("multicast", {})["enabled"] = bool(settings.multicast_scouting)
    dictionary = settings.auth_dictionary_file
    if dictionary is not None:
        usrpwd = cfg.setdefault("transport", {}).setdefault("auth", {}).setdefault("usrpwd", {})
        usrpwd["dictionary_file"] = str(dictionary)
    return cfg


def redacted(cfg: dict[str, Any]) -> dict[str, Any]:
    """A copy of ``cfg`` with the password replaced by ``"***"``, safe to log."""
    out: dict[str, Any] = json.loads(json.dumps(cfg))
    usrpwd = out.get("transport", {}).get("auth", {}).get("usrpwd", {})
    if "password" in usrpwd:
        usrpwd["password"] = "***"
    return out


def build_config(settings: ZenohSettings) -> zenoh.Config:
    """A ``zenoh.Config`` for ``settings`` (see :func:`config_dict`)."""
    return zenoh.Config.from_json5(json.dumps(config_dict(settings)))


#: the `` at /path/file.rs:123`` zenoh appends to its error messages (a place in its sources, not the user's)
_RUST_LOCATION = re.compile(r"\s+at\s+\S+\.rs:\d+\.?")


def zenoh_reason(exc: Exception) -> str:
    """A zenoh error's message without the location in zenoh's Rust sources it ends with, for one-line reports."""
    return _RUST_LOCATION.sub("", str(exc)).strip()
