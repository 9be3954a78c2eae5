"""JSON-able facts about a SOM part, kept in the model metadata (the train report and ``GET /models/{v}/som``)."""

from __future__ import annotations

from typing import Any

import numpy as np

from service.core.som_model import SomModel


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
