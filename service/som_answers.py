"""Localize answers from a snapshot's SOM part: the neuron fields, and whole estimates for a SOM-only model.

Kept apart from the engine's hot path so the cell model's estimate code stays
as it is: the engine asks :func:`neuron_fields` for the two extra fields of
each estimate when the snapshot has a SOM, and :func:`som_estimates` for the
whole answer when the snapshot has no usable cell model (trained from
unlabelled observations).

A SOM-only answer maps neurons to world cells only through the calibration
(training rows that carried a position or cell, see
:class:`~service.core.som_model.SomModel`): with one, ``cell`` /
``probabilities`` / ``position`` are filled from it; without one they are
``None`` and the estimate names the neuron only.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service import wire
from service.core.som_model import SomModel
from service.snapshot import Snapshot


def neuron_fields(som: SomModel | None, X: NDArray[np.float64], metric: str, level: float) -> list[dict[str, Any]]:
    """``{"neuron", "neuron_probabilities"}`` for each row of ``X`` ``(m, L)`` (empty dicts without a SOM)."""
    if som is None:
        return [{}] * X.shape[0]
    P, _ = som.neuron_proba(X, metric, level)
    best = np.argmax(P, axis=1) + 1
    return [{"neuron": int(best[i]), "neuron_probabilities": P[i].tolist()} for i in range(X.shape[0])]


def som_estimates(
    snap: Snapshot,
    X: NDArray[np.float64],
    metric: str,
    tags: Sequence[tuple[str | None, float | None]],
    level: float,
) -> list[wire.Estimate]:
    """Estimates for the rows of ``X`` ``(m, L)`` from the SOM part alone (the snapshot has no usable cells).

    ``unknown`` is the chi-square test on the best neuron.  Positions are the
    calibrated neurons' centroids weighted by probability, or the cell centres
    weighted by cell probability when the calibration had cells but no positions.
    """
    som = snap.som
    assert som is not None, "som_estimates needs a snapshot with a SOM part"
    P, unknown = som.neuron_proba(X, metric, level)
    best = np.argmax(P, axis=1) + 1
    cells: NDArray[np.float64] | None = None
    pos: NDArray[np.float64] | None = None
    if som.has_calibration:
        cells, pos = som.cell_estimate(P)
        if pos is None:
            pos = cells @ snap.centres
    out = []
    for i in range(X.shape[0]):
        out.append(
            wire.Estimate.model_construct(
                cell=None if cells is None else int(np.argmax(cells[i]) + 1),
                probabilities=None if cells is None else cells[i].tolist(),
                position=None if pos is None else wire.Position.model_construct(x=float(pos[i, 0]), y=float(pos[i, 1])),
                unknown=bool(unknown[i]),
                metric=metric,
                model_version=snap.version,
                robot_id=tags[i][0],
                t=tags[i][1],
                neuron=int(best[i]),
                neuron_probabilities=P[i].tolist(),
            )
        )
    return out


def som_summary(som: SomModel) -> dict[str, Any]:
    """JSON-able facts about a SOM part (kept in the model metadata; the report and ``GET /models/{v}/som`` read it)."""
    cells = som.majority_cells()
    neurons = []
    for k in range(som.n_neurons):
        c = som.centroids[k]
        neurons.append(
            {
                "neuron": k + 1,
                "row": k // som.som.cols,
                "col": k % som.som.cols,
                "n_observations": int(som.counts[k]),
                "centroid": {"x": float(c[0]), "y": float(c[1])} if np.all(np.isfinite(c)) else None,
                "cell": cells[k],
            }
        )
    return {
        "n_neurons": som.n_neurons,
        "rows": som.som.rows,
        "cols": som.som.cols,
        "calibrated": som.has_calibration,
        "purity": som.purity(),
        "neurons": neurons,
    }
