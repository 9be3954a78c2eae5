"""ZenohSettings -> zenoh config: multicast off, explicit endpoints, credentials, no password in logs."""

from __future__ import annotations

import json
from pathlib import Path

from pydantic import SecretStr

from service.settings import ZenohSettings
from service.zenoh_config import build_config, config_dict, redacted


def test_multicast_scouting_is_off_unless_asked_for() -> None:
    assert config_dict(ZenohSettings())["scouting"]["multicast"]["enabled"] is False
    assert config_dict(ZenohSettings(multicast_scouting=True))["scouting"]["multicast"]["enabled"] is True
    # the built zenoh.Config carries it too (zenoh's own default is on); get_json answers JSON text
    assert json.loads(build_config(ZenohSettings()).get_json("scouting/multicast/enabled")) is False


def test_endpoints_and_mode_are_explicit() -> None:
    s = ZenohSettings(mode="client", listen=[], connect=["tcp/127.0.0.1:7999"])
    cfg = build_config(s)
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(cfg.get_json("listen/endpoints")) == []


def test_credentials_and_dictionary(tmp_path: Path) -> None:
    users = tmp_path / "users.txt"
    users.write_text("robot:s3cret\n")
    s = ZenohSettings(username="svc", password=SecretStr("hunter2"), auth_dictionary_file=users)
    usrpwd = config_dict(s)["transport"]["auth"]["usrpwd"]
    assert usrpwd == {"user": "svc", "password": "hunter2", "dictionary_file": str(users)}
    assert json.loads(build_config(s).get_json("transport/auth/usrpwd/dictionary_file")) == str(users)


def test_redacted_hides_the_password_only() -> None:
    cfg = config_dict(ZenohSettings(username="svc", password=SecretStr("hunter2")))
    safe = redacted(cfg)
    assert "hunter2" not in str(safe)
    assert safe["transport"]["auth"]["usrpwd"]["user"] == "svc"
    assert cfg["transport"]["auth"]["usrpwd"]["password"] == "hunter2"  # the original is untouched


def test_no_auth_section_without_credentials() -> None:
    assert "transport" not in config_dict(ZenohSettings())
