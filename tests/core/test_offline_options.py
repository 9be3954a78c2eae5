"""The offline commands: numbers they were not made for are one-line usage errors (exit status 2); any site with
placed landmarks can be simulated (``--site-file``), one without positions is refused in one line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from service.cli import main
from tests.site_docs import BLIND, LAB, write_site_file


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


# -- any site: --site-file ----------------------------------------------------------------------

LAB_TOML = """id = "lab"
width = 6.0
height = 4.0
rows = 8
cols = 12
landmarks = [
  {id = "tag-1", x = -0.5, y = 0.5}, {id = "tag-2", x = -0.5, y = 3.5}, {id = "tag-3", x = 6.5, y = 0.5},
  {id = "tag-4", x = 6.5, y = 3.5}, {id = "tag-5", x = 3.0, y = 4.8},
]
"""


@pytest.fixture()
def site_files(tmp_path: Path) -> dict[str, str]:
    """The 6 x 4 m lab as JSON and as TOML, and the blind site (a landmark without x/y) as JSON."""
    (tmp_path / "lab.toml").write_text(LAB_TOML)
    return {
        "lab": str(write_site_file(tmp_path, LAB)),
        "lab.toml": str(tmp_path / "lab.toml"),
        "blind": str(write_site_file(tmp_path, BLIND)),
    }


def test_evaluate_runs_in_a_site_file_and_prints_its_accuracies(
    site_files: dict[str, str], capsys: pytest.CaptureFixture[str]
) -> None:
    small = ["--per-side", "4", "--per-cell", "10", "--seeds", "1"]
    assert main(["evaluate", "--site-file", site_files["lab"], *small]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("world 'lab': 12 x 8 cells, 5 landmarks; train lattice 16/cell, test 10/cell")
    rows = {line.split()[0]: line.split() for line in lines[3:]}
    assert set(rows) == {"euclidean", "naive_bayes", "mahalanobis"}
    for row in rows.values():
        assert 50.0 < float(row[1]) <= 100.0 and row[4] == "-"  # an accuracy, and no paper figure to compare
    assert main(["evaluate", "--site-file", site_files["lab.toml"], *small, "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["mahalanobis"]["mean"] == pytest.approx(float(rows["mahalanobis"][1]), abs=0.01)  # TOML == JSON


def test_evaluate_graph_and_plot_run_in_a_site_file(
    site_files: dict[str, str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    walk = ["--n", "200", "--seeds", "1", "--pairs", "100", "--methods", "euclidean,knn", "--json"]
    assert main(["evaluate-graph", "--site-file", site_files["lab.toml"], *walk]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc["methods"]) == {"euclidean", "knn"} and doc["methods"]["knn"]["spearman"] > 0.5
    pytest.importorskip("matplotlib")
    out = tmp_path / "plots"
    assert (
        main(["plot", "--out", str(out), "--site-file", site_files["lab"], "--resolution", "8", "--per-side", "4"]) == 0
    )
    assert sorted(p.name for p in out.iterdir()) == ["euclidean.png", "mahalanobis.png", "naive_bayes.png"]


@pytest.mark.parametrize("command", [["evaluate"], ["evaluate-graph", "--n", "200"], ["plot", "--out", "PLOTS"]])
def test_a_site_without_landmark_positions_is_a_one_line_error(
    command: list[str], site_files: dict[str, str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [str(tmp_path / "plots") if a == "PLOTS" else a for a in command]
    if command[0] == "plot":
        pytest.importorskip("matplotlib")
    assert main([*argv, "--site-file", site_files["blind"]]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert f"bearloc {command[0]}: site 'blind' has landmarks without x/y (tag-a)" in err


def test_landmarks_give_an_unplaced_site_its_positions_and_files_are_checked(
    site_files: dict[str, str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    small = ["--per-side", "4", "--per-cell", "5", "--seeds", "1", "--json"]
    assert main(["evaluate", "--site-file", site_files["blind"], "--landmarks", "0,-1;1,3", *small]) == 0
    assert set(json.loads(capsys.readouterr().out)) == {"euclidean", "naive_bayes", "mahalanobis"}
    assert main(["evaluate", "--site-file", str(tmp_path / "missing.json")]) == 2
    assert capsys.readouterr().err.startswith("bearloc evaluate: cannot read site file")
    (tmp_path / "bad.json").write_text('{"id": "x", "width": -1}')
    assert main(["evaluate", "--site-file", str(tmp_path / "bad.json")]) == 2
    assert "bad.json' at width: width must be positive" in capsys.readouterr().err
    with pytest.raises(SystemExit) as usage:  # one room: a site file or a preset
        main(["evaluate", "--site-file", site_files["lab"], "--preset", "paper"])
    assert usage.value.code == 2
    assert "not allowed with argument --site-file" in capsys.readouterr().err
