"""Settings: defaults, environment (nested with __), and the optional BEARLOC_CONFIG file (JSON or TOML)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from service.settings import Settings


def test_defaults() -> None:
    s = Settings()
    assert s.api_key is None
    assert str(s.store.path) == "data/bearloc.db" and s.store.synchronous == "FULL"
    assert (s.api.host, s.api.port, s.api.max_body_bytes) == ("127.0.0.1", 8000, 1 << 20)
    assert s.zenoh.multicast_scouting is False
    assert json.loads(s.zenoh.to_zenoh_config_json5())["scouting"]["multicast"]["enabled"] is False


def test_environment_and_config_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    toml = tmp_path / "bearloc.toml"
    toml.write_text("[model]\nsnapshot_every_n = 7\n[api]\nport = 9001\n")
    monkeypatch.setenv("BEARLOC_CONFIG", str(toml))
    monkeypatch.setenv("BEARLOC_API__PORT", "9002")  # the environment wins over the file
    monkeypatch.setenv("BEARLOC_API_KEY", "zq-secret-91")
    s = Settings()
    assert (s.model.snapshot_every_n, s.api.port) == (7, 9002)
    assert s.api_key is not None and s.api_key.get_secret_value() == "zq-secret-91" and "zq-secret-91" not in repr(s)
    cfg = tmp_path / "bearloc.json"
    cfg.write_text(json.dumps({"store": {"synchronous": "NORMAL"}}))
    monkeypatch.setenv("BEARLOC_CONFIG", str(cfg))
    assert Settings().store.synchronous == "NORMAL"
    monkeypatch.setenv("BEARLOC_CONFIG", str(tmp_path / "missing.json"))
    with pytest.raises(FileNotFoundError):
        Settings()


def test_unknown_fields_are_refused() -> None:
    with pytest.raises(ValueError, match="extra"):
        Settings(api={"prot": 1})  # type: ignore[arg-type]
