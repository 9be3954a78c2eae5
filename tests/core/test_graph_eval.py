"""The evaluate-graph experiment: scoring functions and the CLI's JSON shape."""

from __future__ import annotations

import json

import numpy as np
import pytest

from service.cli import main
from service.core.graph_eval import fitted_mre, random_pairs, rank_scores, som_scores
from service.core.world import paper_world


def test_rank_scores_of_a_perfect_metric() -> None:
    g = np.random.default_rng(0).uniform(0.1, 5, 500)
    r = rank_scores(3.0 * g, g)
    assert r["spearman"] == pytest.approx(1.0)
    assert r["mre"] == pytest.approx(0.0, abs=1e-12)
    assert r["connected"] == 1.0


def test_disconnected_pairs_rank_last_and_count_as_full_error() -> None:
    g = np.linspace(1, 10, 100)
    d = g.copy()
    d[::2] = np.inf
    r = rank_scores(d, g)
    assert r["connected"] == 0.5
    assert r["mre"] >= 0.5
    assert fitted_mre(d, g) == r["mre"]


def test_random_pairs_are_distinct() -> None:
    i, j = random_pairs(10, 1000, np.random.default_rng(1))
    assert np.all(i != j) and i.max() < 10 and j.max() < 10


def test_som_scores_are_perfect_for_true_cells_under_any_numbering() -> None:
    world = paper_world()
    pos, cells = world.lattice_positions(4)
    perfect = som_scores(world, cells, pos)
    assert perfect["purity"] == 1.0 and perfect["spread"] == pytest.approx(0.0, abs=1e-9)
    relabel = np.random.default_rng(2).permutation(world.n_cells) + 1
    assert som_scores(world, relabel[cells - 1], pos) == perfect
    # everything on one neuron: empty neurons cost as much as the room's diagonal
    lumped = som_scores(world, np.ones_like(cells), pos)
    assert lumped["purity"] < 0.1 and lumped["spread"] > 4.0


def test_cli_json_shape(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["evaluate-graph", "--n", "200", "--seeds", "1", "--pairs", "300", "--step", "0.3", "--json"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc["methods"]) == {"euclidean", "knn", "paper", "walk"}
    for r in doc["methods"].values():
        assert {"spearman", "mre", "seconds"} <= set(r)
    assert {"euclidean", "walk"} <= set(doc["som"])
    for r in doc["som"].values():
        assert set(r) == {"spread", "purity"}
    assert doc["methods"]["walk"]["spearman"] > doc["methods"]["euclidean"]["spearman"]
    assert doc["config"]["n"] == 200


def test_cli_table_and_errors(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate-graph", "--n", "150", "--seeds", "1", "--pairs", "100", "--methods", "euclidean,walk"]) == 0
    out = capsys.readouterr().out
    assert "walk" in out and "paper" not in out.split("SOM")[0]
    assert main(["evaluate-graph", "--methods", "isomap"]) == 2
    assert "isomap" in capsys.readouterr().err
