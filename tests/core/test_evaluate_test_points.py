"""The experiment scores bearings of fresh uniform random points, never the training lattice (issue 19).

A mutation that classified the training positions again (or another lattice)
passed the evaluation tests, because accuracy on them is just as high.  Here
the positions are observed where the experiment takes its bearings: every call
of ``noisy_bearings`` is recorded with its positions, and the bearings handed
to ``confusion`` (the scored ones) are traced back to the positions they came from.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy import stats

import service.core.evaluate as evaluate
from service.core.evaluate import ExperimentConfig, run_experiment
from service.core.world import World

PER_SIDE, PER_CELL, SEEDS = 4, 40, (0, 1)


def _scored_positions(world: World, monkeypatch: pytest.MonkeyPatch, config: ExperimentConfig) -> list[Any]:
    """Per seed: (scored positions, their cells as scored, training positions), from what the experiment really did."""
    made: list[tuple[NDArray[np.float64], NDArray[np.float64]]] = []  # (positions, bearings) per noisy_bearings call
    scored: list[tuple[NDArray[np.float64], NDArray[np.int64]]] = []
    real_noisy, real_confusion = evaluate.noisy_bearings, evaluate.confusion

    def noisy(w: World, xy: Any, *args: Any, **kw: Any) -> NDArray[np.float64]:
        out = real_noisy(w, xy, *args, **kw)
        made.append((np.array(xy, dtype=np.float64), out))
        return out

    def conf(clf: Any, X: Any, cells: Any, metric: str) -> NDArray[np.int64]:
        if not scored or scored[-1][0] is not X:
            scored.append((X, np.asarray(cells)))
        return real_confusion(clf, X, cells, metric)

    monkeypatch.setattr(evaluate, "noisy_bearings", noisy)
    monkeypatch.setattr(evaluate, "confusion", conf)
    run_experiment(world, config)
    assert len(scored) == len(config.seeds)
    runs = []
    for X, cells in scored:
        (source,) = [xy for xy, b in made if b is X]  # the scored bearings came from exactly one call
        others = [xy for xy, b in made if b is not X]
        runs.append((source, cells, others))
    return runs


@pytest.mark.parametrize("train", ["lattice", "random"])
def test_scored_points_are_fresh_uniform_random_points_in_every_cell(
    paper: World, monkeypatch: pytest.MonkeyPatch, train: str
) -> None:
    config = ExperimentConfig(per_side=PER_SIDE, per_cell=PER_CELL, seeds=SEEDS, train=train)  # type: ignore[arg-type]
    runs = _scored_positions(paper, monkeypatch, config)
    lattice, _ = paper.lattice_positions(PER_SIDE)
    cw, ch = paper.cell_size
    for xy, cells, others in runs:
        # per_cell points in every cell, each scored against the cell it lies in
        np.testing.assert_array_equal(np.bincount(cells, minlength=paper.n_cells + 1)[1:], [PER_CELL] * paper.n_cells)
        np.testing.assert_array_equal(paper.cell_of(xy), cells)
        # none of them is a training position (of this seed) or a point of the training lattice
        for train_xy in [lattice, *others]:
            gap = np.min(np.linalg.norm(xy[:, None, :] - train_xy[None, :, :], axis=2), axis=1)
            assert gap.min() > 1e-6, "a scored point is a training point"
        # no lattice of any pitch: the coordinates are all distinct
        assert len(np.unique(xy[:, 0])) == len(xy) and len(np.unique(xy[:, 1])) == len(xy)
        # uniform inside the cells: where each point sits in its cell, pooled over cells, is U(0, 1) on both axes
        x0 = ((cells - 1) % paper.cols) * cw
        y0 = ((cells - 1) // paper.cols) * ch
        for local in ((xy[:, 0] - x0) / cw, (xy[:, 1] - y0) / ch):
            assert stats.kstest(local, "uniform").pvalue > 1e-3
    # each seed draws its own points
    assert not np.allclose(runs[0][0], runs[1][0])
