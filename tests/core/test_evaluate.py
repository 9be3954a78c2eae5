"""The paper's experiment, accuracy tables, confusion matrices, and the evaluate / plot commands."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from service.cli import main
from service.core.classifier import MEASURES, CellClassifier
from service.core.errors import InvalidInputError
from service.core.evaluate import (
    ExperimentConfig,
    accuracy_report,
    confusion,
    ground_partition,
    most_confused,
    run_experiment,
)
from service.core.world import World

Data = tuple[NDArray[np.float64], NDArray[np.int64]]
PAPER = {"euclidean": 92.17, "naive_bayes": 97.14, "mahalanobis": 99.32}


def test_accuracy_report_and_confusion_agree(paper_train: Data, paper_test: Data) -> None:
    X, cells = paper_train
    XT, test_cells = paper_test
    clf = CellClassifier(15).fit(X, cells)
    report = accuracy_report(clf, XT, test_cells)
    assert set(report) == set(MEASURES)
    for metric in MEASURES:
        matrix = confusion(clf, XT, test_cells, metric)
        assert matrix.shape == (15, 15) and matrix.sum() == XT.shape[0]
        np.testing.assert_array_equal(matrix.sum(axis=1), np.bincount(test_cells, minlength=16)[1:])
        assert report[metric] == pytest.approx(np.trace(matrix) / matrix.sum())
    with pytest.raises(InvalidInputError) as err:
        confusion(clf, XT, test_cells, "manhattan")
    assert err.value.field == "metric"
    with pytest.raises(InvalidInputError) as err:
        accuracy_report(clf, XT, test_cells[:-1])
    assert err.value.field == "cells"


def test_most_confused_lists_the_largest_off_diagonal_pairs() -> None:
    matrix = np.array([[50, 3, 0], [7, 40, 1], [0, 0, 60]])
    assert most_confused(matrix, top=2) == [(2, 1, 7), (1, 2, 3)]
    assert most_confused(np.diag([5, 5, 5])) == []


def test_paper_experiment_lands_near_the_published_table(paper: World) -> None:
    results = run_experiment(paper, ExperimentConfig(seeds=(0, 1)))
    for metric, published in PAPER.items():
        assert abs(results[metric].mean - published) < 1.0, (metric, results[metric].mean)
        assert len(results[metric].per_seed) == 2
        assert results[metric].confusion.sum() == 2 * 15 * 250


def test_noise_and_random_training_change_the_numbers(paper: World) -> None:
    base = run_experiment(paper, ExperimentConfig(per_side=8, per_cell=60, seeds=(0,)))
    noisy = run_experiment(paper, ExperimentConfig(per_side=8, per_cell=60, seeds=(0,), noise_deg=2.0))
    random = run_experiment(paper, ExperimentConfig(per_side=8, per_cell=60, seeds=(0,), train="random"))
    assert noisy["mahalanobis"].mean < base["mahalanobis"].mean
    assert random["mahalanobis"].per_seed != base["mahalanobis"].per_seed


def test_experiment_config_rejects_bad_values() -> None:
    for bad in ({"per_side": 0}, {"per_cell": 0}, {"seeds": ()}, {"noise_deg": -1.0}, {"train": "grid"}):
        with pytest.raises(InvalidInputError):
            ExperimentConfig(**bad)  # type: ignore[arg-type]


def test_ground_partition_covers_the_room(paper: World, paper_train: Data) -> None:
    X, cells = paper_train
    clf = CellClassifier(15).fit(X, cells)
    xs, ys, predicted, accuracy = ground_partition(clf, paper, "mahalanobis", resolution=20)
    assert predicted.shape == (ys.size, xs.size) == (100, 60)
    assert set(np.unique(predicted)) == set(range(1, 16))
    assert 0.97 < accuracy <= 1.0


def test_evaluate_command_prints_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate", "--seeds", "2", "--per-cell", "100", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc) == set(MEASURES)
    for metric in MEASURES:
        assert {"mean", "std"} <= set(doc[metric])
        assert 85.0 < doc[metric]["mean"] <= 100.0
    assert doc["euclidean"]["mean"] < doc["naive_bayes"]["mean"] < doc["mahalanobis"]["mean"]


def test_evaluate_command_table_and_options(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["evaluate", "--seeds", "1", "--per-side", "6", "--per-cell", "40", "--noise-deg", "0.5"]
    assert main([*argv, "--train", "random", "--landmarks", "0.25,-1.75;2.75,-1.75;2.75,6.75"]) == 0
    out = capsys.readouterr().out
    assert "3 landmarks" in out and "train random 36/cell" in out and "noise 0.5 deg" in out
    for metric in MEASURES:
        assert metric in out
    assert main(["evaluate", "--landmarks", "1,2;oops"]) == 2
    assert "landmarks" in capsys.readouterr().err
    with pytest.raises(SystemExit) as usage:  # a usage error: argparse exits 2 with one line
        main(["evaluate", "--seeds", "0"])
    assert usage.value.code == 2


def test_plot_command_writes_one_png_per_measure(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "figs"
    assert main(["plot", "--out", str(out), "--resolution", "20", "--per-side", "8", "--dpi", "40"]) == 0
    for metric in MEASURES:
        data = (out / f"{metric}.png").read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert "Mahalanobis" in capsys.readouterr().out


def test_evaluate_sweep_prints_a_markdown_row_per_noise_and_layout(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate", "--sweep", "--seeds", "1", "--per-side", "4", "--per-cell", "20"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("| noise (deg) | training | Euclidean | Naive Bayes | Mahalanobis")
    rows = [line.split(" | ")[:2] for line in lines[2:]]
    assert rows == [[f"| {n}", t] for n in ("0", "0.1", "0.5", "2") for t in ("lattice", "random")]
