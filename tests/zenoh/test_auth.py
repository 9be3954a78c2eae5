"""User/password authentication (zenoh usrpwd, built into eclipse-zenoh 1.10's wheel).

The node listens with ``auth_dictionary_file``; a client session must present
a matching user/password or its links are refused (in client mode,
``zenoh.open`` then fails because it cannot reach any endpoint).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from service import wire

from .conftest import Service, ask, connect, free_port, make_settings, ok_json, session_config


@pytest.fixture
def guarded(tmp_path: Path) -> Iterator[Service]:
    users = tmp_path / "zenoh-users.txt"
    users.write_text("robot:right-password\n")
    svc = Service(make_settings(tmp_path / "bearloc.db", free_port(), auth_dictionary_file=users))
    svc.node.start()
    yield svc
    svc.close()


def test_a_client_with_the_right_password_is_served(guarded: Service) -> None:
    with connect(guarded.port, mode="client", user="robot", password="right-password") as session:
        models = wire.ModelList.model_validate(ok_json(ask(session, wire.models_key())))
    assert models == guarded.engine.list_models()


@pytest.mark.parametrize(
    ("user", "password"), [("robot", "wrong-password"), ("intruder", "right-password"), (None, None)]
)
def test_a_client_without_matching_credentials_cannot_connect(
    guarded: Service, user: str | None, password: str | None
) -> None:
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(session_config(guarded.port, mode="client", user=user, password=password))


def test_a_refused_peer_never_reaches_the_service(guarded: Service) -> None:
    # a peer (unlike a client) opens even when its links fail; it must still see no queryable
    with zenoh.open(session_config(guarded.port, mode="peer", user="robot", password="nope")) as session:
        assert session.info.peers_zid() == []
        assert list(session.get(wire.models_key(), timeout=0.5)) == []
    assert json.loads(json.dumps(guarded.engine.robots().model_dump())) == {"robots": []}
