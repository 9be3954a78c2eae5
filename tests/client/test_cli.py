"""The client subcommands through the real ``bearloc`` dispatcher."""

from __future__ import annotations

import json

import numpy as np
import pytest

from service.cli import main
from tests.client.test_http_client import centre_bearings
from tests.e2e.harness import ServiceThread, free_port


def deg(cell: int) -> list[str]:
    return [f"{np.rad2deg(v):.3f}" for v in centre_bearings(cell) if v is not None]


def test_localize_prints_the_cell_over_http_and_zenoh(
    trained: ServiceThread, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["localize", *deg(9), "--deg", "--url", trained.url]) == 0
    assert capsys.readouterr().out.startswith("cell 9 ")
    assert (
        main(["localize", *deg(9)[:3], "null", "--deg", "--metric", "euclidean", "--zenoh", trained.zenoh_endpoint])
        == 0
    )
    assert "cell 9 " in capsys.readouterr().out
    assert main(["localize", *deg(4), "--deg", "--json", "--url", trained.url]) == 0
    assert json.loads(capsys.readouterr().out)["cell"] == 4


def test_distance_and_models(trained: ServiceThread, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["distance", "--a", *deg(1), "--b", *deg(15), "--deg", "--url", trained.url]) == 0
    assert capsys.readouterr().out.startswith("distance ")
    assert main(["models", "--url", trained.url]) == 0
    assert capsys.readouterr().out.startswith("* v1 ")


def test_errors_print_the_reason_and_exit_nonzero(trained: ServiceThread, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["localize", "0.1", "0.2", "--url", trained.url]) == 1
    assert "expected 4 bearings" in capsys.readouterr().err
    assert main(["localize", "0.1", "north", "0.3", "0.4", "--url", trained.url]) == 1
    assert "('north') is not a finite number" in capsys.readouterr().err
    assert main(["localize", "nan", "0.2", "0.3", "0.4", "--url", trained.url]) == 1  # NaN is refused, null is unseen
    assert "('nan') is not a finite number" in capsys.readouterr().err
    assert main(["localize", "0.1", "0.2", "0.3", "0.4", "--robot-id", "no spaces", "--url", trained.url]) == 1
    err = capsys.readouterr().err
    assert "robot_id" in err and err.count("\n") == 1  # one line, not pydantic's dump
    assert main(["models", "--zenoh", "garbage"]) == 3
    assert "garbage" in capsys.readouterr().err
    with pytest.raises(SystemExit) as usage:
        main(["models", "--timeout", "0", "--url", trained.url])
    assert usage.value.code == 2
    assert main(["models", "--url", f"http://127.0.0.1:{free_port()}", "--timeout", "1"]) == 3
    assert "failed" in capsys.readouterr().err


def test_zenoh_commands_take_the_services_prefix(trained: ServiceThread, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["models", "--zenoh", trained.zenoh_endpoint, "--prefix", "bearloc"]) == 0
    assert capsys.readouterr().out.startswith("* v1 ")
    assert main(["models", "--zenoh", trained.zenoh_endpoint, "--prefix", "elsewhere", "--timeout", "1"]) == 3
    assert "elsewhere/models" in capsys.readouterr().err
