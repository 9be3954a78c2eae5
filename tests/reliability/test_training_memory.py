"""Memory of a retrain and of the activation replay stays bounded by one chunk, whatever is stored.

Found by ``bench/soak.py``: every background retrain read *all* labelled rows
stored so far (and, for the graph, all rows) into memory at once, so each
retrain's peak, and the service's resident memory, grew with the data.  Now
labelled rows stream from SQLite ``model.read_chunk_rows`` at a time and the
graph query reads only the newest ``graph.max_observations`` complete rows.

Measured with :mod:`tracemalloc` (numpy's buffers are traced too): the peak
of ``engine.train()`` (or of the replay in ``engine.activate()``) with 20k and
with 80k labelled rows stored must differ by less than :data:`BOUND`.  The
same measurement with a chunk larger than the data (the old "read it all"
behaviour) must grow by more than it, so the test can tell the two apart.
"""

from __future__ import annotations

import tracemalloc
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from service import wire
from service.core.world import World, noisy_bearings, paper_world
from service.engine import Engine
from service.store import NewObservation, Store
from tests.api.servers import settings_for

SMALL, LARGE = 20_000, 80_000
CHUNK = 1_000
#: allowed growth of the peak from SMALL to LARGE stored rows (the old behaviour grew by tens of MiB)
BOUND = 2 * 1024 * 1024


def labelled_rows(world: World, n: int, seed: int) -> list[NewObservation]:
    """``n`` labelled observations at uniform random points of ``world`` (noisy, every landmark seen)."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform((0.0, 0.0), (world.width, world.height), size=(n, 2))
    X = noisy_bearings(world, xy, 0.02, rng)
    cells = world.cell_of(xy)
    return [
        NewObservation(f"r{i % 3}", float(i), X[i], (float(xy[i, 0]), float(xy[i, 1])), int(cells[i]), "rest")
        for i in range(n)
    ]


def store_rows(store: Store, world: World, n: int, seed: int) -> None:
    """Store ``n`` labelled rows in transactions of 10k."""
    for start in range(0, n, 10_000):
        store.add_observations(labelled_rows(world, min(10_000, n - start), seed + start))


def traced_peak(fn: Callable[[], object]) -> int:
    """Peak traced bytes allocated while ``fn()`` runs (above what was allocated before)."""
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        before = tracemalloc.get_traced_memory()[0]
        fn()
        return tracemalloc.get_traced_memory()[1] - before
    finally:
        tracemalloc.stop()


@pytest.fixture
def make_engine(tmp_path: Path) -> Iterator[Callable[[int], Engine]]:
    """Engines over their own store with a given ``model.read_chunk_rows`` (small graph, no SOM, no retrain)."""
    stores: list[Store] = []

    def make(chunk_rows: int) -> Engine:
        settings = settings_for(
            tmp_path / f"bearloc-{len(stores)}.db",
            model={"read_chunk_rows": chunk_rows},
            graph={"min_observations": 100, "max_observations": 300, "som": False, "rebuild_every": None},
        )
        store = Store(settings.store.path, synchronous="NORMAL")
        stores.append(store)
        return Engine(store, settings)

    yield make
    for store in stores:
        store.close()


def train_growth(engine: Engine) -> int:
    """Peak of ``engine.train()`` with LARGE labelled rows stored minus its peak with SMALL."""
    world = paper_world()
    store_rows(engine.store, world, SMALL, seed=0)
    small = traced_peak(lambda: engine.train(wire.TrainRequest(activate=False)))
    store_rows(engine.store, world, LARGE - SMALL, seed=SMALL)
    large = traced_peak(lambda: engine.train(wire.TrainRequest(activate=False)))
    return large - small


def replay_growth(engine: Engine) -> int:
    """Peak of activating a version with LARGE labelled rows after its watermark minus with SMALL."""
    world = paper_world()
    store_rows(engine.store, world, 500, seed=1)
    version = engine.train(wire.TrainRequest(activate=False)).version
    store_rows(engine.store, world, SMALL, seed=2)
    small = traced_peak(lambda: engine.activate(version))
    store_rows(engine.store, world, LARGE - SMALL, seed=3)
    large = traced_peak(lambda: engine.activate(version))
    snap = engine.snapshot
    assert snap is not None and snap.online == LARGE  # every row after the watermark was replayed
    return large - small


def test_train_peak_does_not_grow_with_stored_labelled_rows(make_engine: Callable[[int], Engine]) -> None:
    growth = train_growth(make_engine(CHUNK))
    assert growth < BOUND, f"train() peak grew by {growth / 2**20:.1f} MiB from {SMALL} to {LARGE} rows"


def test_train_peak_grows_when_everything_is_read_at_once(make_engine: Callable[[int], Engine]) -> None:
    growth = train_growth(make_engine(10**9))  # one chunk holding every row: the measurement must see it
    assert growth > BOUND, f"train() peak grew by only {growth / 2**20:.1f} MiB reading all rows at once"


def test_replay_peak_does_not_grow_with_rows_after_the_watermark(make_engine: Callable[[int], Engine]) -> None:
    growth = replay_growth(make_engine(CHUNK))
    assert growth < BOUND, f"activate() replay peak grew by {growth / 2**20:.1f} MiB from {SMALL} to {LARGE} rows"
