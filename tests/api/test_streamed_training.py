"""Streamed training gives the same model and report as reading every row at once, for any chunk size.

Pins the held-out rule (a seeded hash of the row id, see
:mod:`service.streamed_training`): reproducible, independent of chunking,
``holdout_fraction`` of the rows in expectation; and the store's chunked and
"newest complete" reads against plain reads of everything.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from service import wire
from service.core.classifier import CellClassifier
from service.core.evaluate import accuracy_report, confusion
from service.core.stats import CellStats
from service.core.world import paper_world
from service.engine import Engine
from service.store import NewObservation, Store
from service.streamed_training import held_out_mask
from tests.api.servers import settings_for

WORLD = paper_world()


def rows(n: int, seed: int, *, labelled: bool = True, p_unseen: float = 0.0) -> list[NewObservation]:
    """``n`` observations at random points of the paper world (labelled with their cell when asked)."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform((0.0, 0.0), (WORLD.width, WORLD.height), size=(n, 2))
    X = WORLD.bearings(xy) + rng.normal(0.0, 0.03, size=(n, WORLD.n_landmarks))
    X = np.where(rng.random(X.shape) < p_unseen, np.nan, np.mod(X + np.pi, 2 * np.pi) - np.pi)
    cells = WORLD.cell_of(xy)
    return [
        NewObservation(
            f"r{i % 2}",
            float(i),
            X[i],
            (float(xy[i, 0]), float(xy[i, 1])) if labelled else None,
            int(cells[i]) if labelled else None,
            "rest",
        )
        for i in range(n)
    ]


@pytest.fixture
def store(tmp_path: Path) -> Iterator[Store]:
    """A store with 1,500 labelled rows (some landmarks unseen) and 400 unlabelled ones between them."""
    s = Store(tmp_path / "bearloc.db", synchronous="NORMAL")
    s.add_observations(rows(900, 1, p_unseen=0.05))
    s.add_observations(rows(400, 2, labelled=False, p_unseen=0.1))
    s.add_observations(rows(600, 3, p_unseen=0.05))
    yield s
    s.close()


def engine(store: Store, chunk_rows: int) -> Engine:
    settings = settings_for(
        store.path,
        model={"read_chunk_rows": chunk_rows},
        graph={"min_observations": 100, "max_observations": 300, "rebuild_every": None},
    )
    return Engine(store, settings)


def test_held_out_mask_is_seeded_reproducible_and_chunk_independent() -> None:
    ids = np.arange(1, 20_001, dtype=np.int64)
    mask = held_out_mask(ids, 0.2, 0)
    assert np.array_equal(mask, held_out_mask(ids.copy(), 0.2, 0))
    assert np.array_equal(np.concatenate([held_out_mask(c, 0.2, 0) for c in np.array_split(ids, 7)]), mask)
    assert abs(mask.mean() - 0.2) < 0.01  # the fraction, in expectation
    assert not np.array_equal(held_out_mask(ids, 0.2, 1), mask)  # the seed matters
    assert np.all(held_out_mask(ids, 0.3, 0) >= mask)  # a larger fraction only adds rows
    assert not held_out_mask(ids, 0.0, 0).any()
    assert held_out_mask(ids, 0.2, -5).shape == ids.shape  # any integer seed
    # pinned values: the rule must not drift silently (reports would no longer be reproducible)
    assert np.flatnonzero(held_out_mask(ids[:40], 0.2, 0)).tolist() == PINNED_HELD_OUT_IDS_SEED0


#: 0-based positions among ids 1..40 held out with fraction 0.2 and seed 0
PINNED_HELD_OUT_IDS_SEED0: list[int] = [0, 3, 17, 24, 26, 30, 34, 37]


def test_store_chunks_concatenate_to_one_read(store: Store) -> None:
    whole = store.observation_arrays(WORLD.n_landmarks, labelled=True)
    chunks = list(store.iter_observation_arrays(WORLD.n_landmarks, chunk_rows=128, labelled=True))
    assert len(chunks) == -(-len(whole) // 128) and all(0 < len(c) <= 128 for c in chunks)
    assert np.array_equal(np.concatenate([c.ids for c in chunks]), whole.ids)
    assert np.array_equal(np.concatenate([c.X for c in chunks]), whole.X, equal_nan=True)
    assert np.array_equal(np.concatenate([c.cells for c in chunks]), whole.cells)
    after = list(store.iter_observation_arrays(WORLD.n_landmarks, chunk_rows=500, after_id=1000, upto_id=1700))
    assert np.array_equal(np.concatenate([c.ids for c in after]), np.arange(1001, 1701))
    with pytest.raises(ValueError):
        next(store.iter_observation_arrays(WORLD.n_landmarks, chunk_rows=0))


def test_store_newest_complete_rows_are_the_tail_of_the_complete_ones(store: Store) -> None:
    everything = store.observation_arrays(WORLD.n_landmarks, upto_id=1800)
    complete = np.flatnonzero(np.isfinite(everything.X).all(axis=1))
    assert complete.size < len(everything)  # the fixture has incomplete rows to skip
    newest = store.observation_arrays(WORLD.n_landmarks, upto_id=1800, complete=True, newest=300)
    assert np.array_equal(newest.ids, everything.ids[complete[-300:]])
    assert np.array_equal(newest.X, everything.X[complete[-300:]])
    assert newest.robot_ids == [everything.robot_ids[i] for i in complete[-300:]]


def test_training_is_the_same_for_any_chunk_size_and_matches_a_read_of_everything(store: Store) -> None:
    answers, reports, snaps = [], [], []
    for chunk_rows in (7, 256, 10**6):
        eng = engine(store, chunk_rows)
        answers.append(eng.train(wire.TrainRequest(activate=True)))
        reports.append(eng.report(answers[-1].version))
        snaps.append(eng.snapshot)
    for report in reports[1:]:
        for key in ("n_observations", "n_train", "n_held_out", "accuracy", "confusion", "counts", "best_metric"):
            assert report[key] == reports[0][key], key
    for snap in snaps[1:]:
        assert snap is not None and snaps[0] is not None
        for name, a in snap.stats.to_arrays().items():  # bit for bit: rows are added in the same order
            assert np.array_equal(a, snaps[0].stats.to_arrays()[name], equal_nan=True), name
        # the graph part the same way: these rows are random points (no walk), so none, for the same reason
        assert snap.graph is None and snaps[0].graph is None
        assert snap.meta["report"]["graph"] == snaps[0].meta["report"]["graph"]
        assert "not near neighbours" in snap.meta["report"]["graph"]

    # the reference: every labelled row at once, split by the same rule, scored by the core's evaluate
    data = store.observation_arrays(WORLD.n_landmarks, labelled=True)
    hold = held_out_mask(data.ids, 0.2, 0)
    reference = CellStats.from_data(data.X, data.cells, WORLD.n_cells)
    for name, a in reference.to_arrays().items():
        assert np.array_equal(a, snaps[0].stats.to_arrays()[name], equal_nan=True), name  # type: ignore[union-attr]
    clf = CellClassifier(WORLD.n_cells, reg=1e-12, min_samples=10).fit(data.X[~hold], data.cells[~hold])
    report = reports[0]
    assert (report["n_observations"], report["n_train"], report["n_held_out"]) == (
        1500,
        int((~hold).sum()),
        int(hold.sum()),
    )
    cells = {m: report["accuracy"][m] for m in wire.MEASURES}  # the cell measures' (geometric is scored beside)
    assert cells == accuracy_report(clf, data.X[hold], data.cells[hold])
    for metric in wire.MEASURES:
        assert report["confusion"][metric] == confusion(clf, data.X[hold], data.cells[hold], metric).tolist()


def test_replay_on_activation_is_the_same_for_any_chunk_size(store: Store) -> None:
    first = engine(store, 10**6)
    version = first.train(wire.TrainRequest(activate=False)).version
    store.add_observations(rows(700, 4, p_unseen=0.05))
    base = CellStats.from_data(
        store.observation_arrays(WORLD.n_landmarks, labelled=True, upto_id=1900).X,
        store.observation_arrays(WORLD.n_landmarks, labelled=True, upto_id=1900).cells,
        WORLD.n_cells,
    )
    new = store.observation_arrays(WORLD.n_landmarks, labelled=True, after_id=1900)
    expected = base.update(new.X, new.cells)
    for chunk_rows in (5, 10**6):
        eng = engine(store, chunk_rows)
        eng.activate(version)
        snap = eng.snapshot
        assert snap is not None and snap.online == 700 and snap.applied_through == 2600
        for name, a in expected.to_arrays().items():
            assert np.array_equal(a, snap.stats.to_arrays()[name], equal_nan=True), name
