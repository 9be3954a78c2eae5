"""Benchmark: the Mahalanobis CellClassifier against scikit-learn's QDA, same run, same data.

Measures (1) single-vector latency of ``predict_proba`` and (2) batch
throughput on 100,000 vectors, on the paper's world (15 cells, 4 landmarks,
16 x 16 training lattice per cell, noise-free bearings), and prints the ratios
(sklearn time / bearloc time: above 1 means bearloc is faster), of the best
rounds and the median round (rounds of the two alternate).  Both are
``predict_proba`` of the numpy reference path (the service's per-query answers
take the compiled locator instead).  Targets: at least 10x on both.  Run with
``make bench`` or ``python -m bench.core``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
from sklearn.discriminant_analysis import QuadraticDiscriminantAnalysis

from service.core.classifier import CellClassifier
from service.core.world import paper_world

TARGET = 10.0


def interleaved(
    ours: Callable[[], object], theirs: Callable[[], object], repeat: int, numbers: tuple[int, int]
) -> tuple[float, float, float]:
    """Mean seconds per call of ``ours`` and ``theirs``, each the best of ``repeat`` rounds of ``numbers`` calls,
    and the median of the rounds' ratios (theirs / ours).

    Each round of ``ours`` runs right before one of ``theirs``, so a spell of load
    from other processes slows both rather than one of them.
    """
    ours()
    theirs()
    best_ours = best_theirs = float("inf")
    ratios = []
    for _ in range(repeat):
        start = time.perf_counter()
        for _ in range(numbers[0]):
            ours()
        a = (time.perf_counter() - start) / numbers[0]
        start = time.perf_counter()
        for _ in range(numbers[1]):
            theirs()
        b = (time.perf_counter() - start) / numbers[1]
        best_ours, best_theirs = min(best_ours, a), min(best_theirs, b)
        ratios.append(b / a)
    return best_ours, best_theirs, float(np.median(ratios))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=100_000, help="vectors in the batch test (default 100000)")
    parser.add_argument("--repeat", type=int, default=9, help="interleaved timing rounds (default 9)")
    args = parser.parse_args()

    world = paper_world()
    train_xy, train_cells = world.lattice_positions(16)
    X_train = world.bearings(train_xy)
    rng = np.random.default_rng(0)
    test_xy, _ = world.random_positions(-(-args.batch // world.n_cells), rng)
    X_batch = world.bearings(test_xy)[: args.batch]
    x_one = X_batch[:1]

    ours = CellClassifier(world.n_cells).fit(X_train, train_cells)
    qda = QuadraticDiscriminantAnalysis(reg_param=0.0, tol=0.0, priors=np.full(world.n_cells, 1 / world.n_cells))
    qda.fit(X_train, train_cells)
    agree = np.mean(ours.predict(X_batch, "mahalanobis") == qda.predict(X_batch))
    max_diff = np.abs(ours.predict_proba(X_batch, "mahalanobis") - qda.predict_proba(X_batch)).max()

    single_ours, single_qda, single_median = interleaved(
        lambda: ours.predict_proba(x_one, "mahalanobis"), lambda: qda.predict_proba(x_one), args.repeat, (2000, 300)
    )
    batch_ours, batch_qda, batch_median = interleaved(
        lambda: ours.predict_proba(X_batch, "mahalanobis"), lambda: qda.predict_proba(X_batch), args.repeat, (3, 1)
    )
    # The same comparison without the exp() of predict_proba (scikit-learn's exp() of very negative
    # log-probabilities runs into slow subnormal results; this line shows the ratio without that effect).
    log_ours, log_qda, _ = interleaved(
        lambda: ours.predict_log_proba(X_batch, "mahalanobis"),
        lambda: qda.predict_log_proba(X_batch),
        args.repeat,
        (3, 1),
    )
    single_ratio = single_qda / single_ours
    batch_ratio = batch_qda / batch_ours
    print(f"data: paper world, {world.n_cells} cells, {world.n_landmarks} landmarks, batch {X_batch.shape[0]} vectors")
    print(f"agreement with QDA: predictions {100 * agree:.3f}%, max |proba diff| {max_diff:.2e}")
    print(f"single vector  bearloc {1e6 * single_ours:9.1f} us   sklearn QDA {1e6 * single_qda:9.1f} us")
    print(
        f"   ratio {single_ratio:6.1f}x of the best rounds, {single_median:.1f}x median round  (target >= {TARGET:g}x)"
    )
    print(
        f"batch          bearloc {X_batch.shape[0] / batch_ours:12,.0f} vec/s   "
        f"sklearn QDA {X_batch.shape[0] / batch_qda:12,.0f} vec/s"
    )
    print(f"   ratio {batch_ratio:6.1f}x of the best rounds, {batch_median:.1f}x median round  (target >= {TARGET:g}x)")
    print(f"batch, log posteriors (predict_log_proba, no exp of the posterior): ratio {log_qda / log_ours:6.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
