"""The offline commands refuse numbers they were not made for, as one-line usage errors (exit status 2)."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.cli import main


@pytest.mark.parametrize(
    "argv",
    [
        ["evaluate", "--top", "-1"],
        ["evaluate", "--per-cell", "10000000000"],
        ["evaluate", "--per-side", "100000"],
        ["evaluate", "--noise-deg", "nan"],
        ["evaluate-graph", "--noise-deg", "nan"],
        ["evaluate-graph", "--step", "inf"],
        ["evaluate-graph", "--pairs", "1000000000"],
        ["evaluate-graph", "--n", "100000000"],
        ["plot", "--out", "", "--resolution", "5"],
        ["plot", "--out", "x", "--dpi", "0"],
        ["plot", "--out", "x", "--resolution", "100000"],
    ],
)
def test_out_of_range_options_are_usage_errors(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as usage:
        main(argv)
    assert usage.value.code == 2
    err = capsys.readouterr().err
    assert "error: argument" in err and "Traceback" not in err


def test_plot_into_a_path_it_cannot_write_says_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("matplotlib")
    (tmp_path / "afile").write_text("in the way")
    assert main(["plot", "--out", str(tmp_path / "afile"), "--resolution", "5", "--per-side", "2"]) == 2
    assert "cannot write to" in capsys.readouterr().err
