"""Settings: defaults, environment (nested with __), and the optional BEARLOC_CONFIG file (JSON or TOML)."""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path

import pytest
from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo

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


def test_query_poll_window_comes_from_the_environment_and_is_bounded(monkeypatch: pytest.MonkeyPatch) -> None:
    assert Settings().zenoh.query_poll_us == 0
    monkeypatch.setenv("BEARLOC_ZENOH__QUERY_POLL_US", "300")
    assert Settings().zenoh.query_poll_us == 300
    for bad in ("-1", "100001"):
        monkeypatch.setenv("BEARLOC_ZENOH__QUERY_POLL_US", bad)
        with pytest.raises(ValidationError, match="query_poll_us"):
            Settings()


def _leaf_fields(model: type[BaseModel], prefix: str = "") -> Iterator[tuple[str, FieldInfo]]:
    """``(dotted name, field)`` of every setting that is not itself a group of settings."""
    for name, field in model.model_fields.items():
        if isinstance(field.annotation, type) and issubclass(field.annotation, BaseModel):
            yield from _leaf_fields(field.annotation, f"{prefix}{name}.")
        else:
            yield prefix + name, field


def _documented_default(cell: str, default: object) -> object:
    """The settings doc's rendering of a default (``null``, ``true``, JSON lists, plain text), as a comparable value."""
    if cell == "null":
        return None
    if isinstance(default, bool):
        return {"true": True, "false": False}[cell]
    if isinstance(default, int | float):
        return float(cell)
    if isinstance(default, list):
        return json.loads(cell)
    if isinstance(default, Path):
        return Path(cell)
    return cell


def test_the_settings_doc_documents_every_setting_with_its_environment_variable_and_default() -> None:
    doc = (Path(__file__).resolve().parents[2] / "docs" / "settings.md").read_text()
    rows = {
        m[1]: (m[2], m[3]) for m in re.finditer(r"^\| `([a-z_.]+)` \| `(BEARLOC_[A-Z_]+)` \| `([^`]*)` \|", doc, re.M)
    }
    for name, field in _leaf_fields(Settings):
        assert name in rows, f"docs/settings.md lacks {name}"
        env, cell = rows[name]
        assert env == "BEARLOC_" + name.upper().replace(".", "__")
        default = field.get_default(call_default_factory=True)
        assert _documented_default(cell, default) == default, (
            f"{name}: docs/settings.md says {cell!r}, the default is {default!r}"
        )


@pytest.mark.parametrize("word", ["null", "None", " NULL "])
def test_optional_numbers_can_be_switched_off_from_the_environment(monkeypatch: pytest.MonkeyPatch, word: str) -> None:
    monkeypatch.setenv("BEARLOC_GRAPH__REBUILD_EVERY", word)
    monkeypatch.setenv("BEARLOC_GRAPH__STEP", word)
    graph = Settings().graph
    assert (graph.rebuild_every, graph.step) == (None, None)


def test_unknown_top_level_variables_are_found_for_a_warning() -> None:
    from service.settings import unknown_environment

    env = {
        "BEARLOC_API_KEYS": "x",
        "BEARLOC_API__PORT": "1",
        "BEARLOC_URL": "u",
        "BEARLOC_MODEL__REG": "0",
        "HOME": "/",
    }
    assert unknown_environment(env) == ["BEARLOC_API_KEYS"]
