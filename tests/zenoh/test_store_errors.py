"""The zenoh edge answers the store's errors like any core error: its status hint (503) and its message."""

from __future__ import annotations

from pathlib import Path

import pytest

from service import wire
from service.store import StoreReadOnlyError, StoreUnavailableError

from .conftest import Service, ask, connect, err_json, ok_json

READ_ONLY = StoreReadOnlyError(Path("/data/bearloc.db"), "/data is on a read-only file system")


@pytest.mark.parametrize(
    ("error", "message"),
    [
        (StoreUnavailableError("disk I/O error"), "store unavailable: disk I/O error"),
        (
            READ_ONLY,
            "store /data/bearloc.db is read-only (/data is on a read-only file system): reads are served, "
            "writes are refused",
        ),
    ],
)
def test_a_store_error_in_a_query_is_a_503_reply_err_with_its_reason(
    service: Service, monkeypatch: pytest.MonkeyPatch, error: StoreUnavailableError, message: str
) -> None:
    real = service.engine.list_models

    def broken() -> wire.ModelList:
        raise error

    monkeypatch.setattr(service.engine, "list_models", broken)
    with connect(service.port) as session:
        err = err_json(ask(session, wire.models_key()))
        assert (err.status, err.error) == (503, message)
        monkeypatch.setattr(service.engine, "list_models", real)
        assert wire.ModelList.model_validate(ok_json(ask(session, wire.models_key()))) == real()
