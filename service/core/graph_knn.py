"""Isomap-style baseline: the k-nearest-neighbour graph in (wrapped) Euclidean bearing space.

This is the construction the paper warns about: on a manifold curved very
differently along two directions, the k nearest neighbours line up along the
flat direction, so shortest paths follow the wrong routes.  It stays here as
the baseline the other methods are measured against.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .errors import InvalidInputError
from .graph_parts import GraphParts, euclidean_edges, identity_metrics, periodic_tree, tree_query, unique_edges


def knn_graph(X: NDArray[np.float64], *, k: int = 10) -> GraphParts:
    """Symmetrised kNN graph over the rows of ``X`` ``(N, L)`` radians; edge weight = wrapped Euclidean.

    Native unit: radians of bearing (no step scale is known).
    """
    if k < 1:
        raise InvalidInputError("k must be at least 1", field="k")
    n = len(X)
    _, nb = tree_query(periodic_tree(X), X, k + 1)
    rows = np.repeat(np.arange(n, dtype=np.int64), nb.shape[1])
    cols = nb.ravel()
    edges, weights = unique_edges(rows, cols, euclidean_edges(X, rows, cols))
    return GraphParts(X.copy(), identity_metrics(n, X.shape[1]), edges, weights, None, {"k": float(k)})
