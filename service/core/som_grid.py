"""Pieces both SOMs share: the neuron grid, neighbourhood functions, the width schedule, and MDS.

Neurons are numbered like cells: neuron ``k`` (0-based here, 1-based in the
public API) sits at grid row ``k // cols``, column ``k % cols``.
Options are dicts from a name to a function, with an error listing the
choices, as in MiniSom.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray
from scipy.sparse.linalg import eigsh

from .errors import InvalidInputError

Neighborhood = Callable[[NDArray[np.float64], float], NDArray[np.float64]]
_Option = TypeVar("_Option")


def _gaussian(grid_dist: NDArray[np.float64], sigma: float) -> NDArray[np.float64]:
    return np.asarray(np.exp(-0.5 * (grid_dist / sigma) ** 2), dtype=np.float64)


def _bubble(grid_dist: NDArray[np.float64], sigma: float) -> NDArray[np.float64]:
    return np.asarray(grid_dist <= sigma, dtype=np.float64)


#: neighbourhood name -> h(grid distance, width)
NEIGHBORHOODS: dict[str, Neighborhood] = {"gaussian": _gaussian, "bubble": _bubble}


def choose(options: dict[str, _Option], name: str, what: str) -> _Option:
    """``options[name]`` or an :class:`InvalidInputError` (field ``what``) listing the choices."""
    try:
        return options[name]
    except KeyError:
        raise InvalidInputError(f"unknown {what} {name!r}; choose one of {sorted(options)}", field=what) from None


def grid_coords(rows: int, cols: int) -> NDArray[np.float64]:
    """``(rows * cols, 2)`` (row, col) of each neuron."""
    k = np.arange(rows * cols)
    return np.column_stack((k // cols, k % cols)).astype(np.float64)


def grid_distances(rows: int, cols: int) -> NDArray[np.float64]:
    """``(K, K)`` Euclidean distances between neurons on the grid."""
    g = grid_coords(rows, cols)
    return np.asarray(np.linalg.norm(g[:, None] - g[None], axis=2), dtype=np.float64)


def widths(epochs: int, start: float, end: float) -> NDArray[np.float64]:
    """Geometric schedule of neighbourhood widths, ``epochs`` values from ``start`` down to ``end``."""
    if epochs < 1:
        raise InvalidInputError("epochs must be at least 1", field="epochs")
    if not (start > 0 and end > 0):
        raise InvalidInputError("neighbourhood widths must be positive", field="sigma")
    return np.asarray(start * (end / start) ** (np.arange(epochs) / max(epochs - 1, 1)), dtype=np.float64)


def classical_mds(D: NDArray[np.float64], dims: int = 2) -> NDArray[np.float64]:
    """Classical (Torgerson) MDS of a finite distance matrix ``D (N, N)`` -> ``(N, dims)`` coordinates.

    Axes come out sorted by decreasing eigenvalue, i.e. the longest extent
    first, with a deterministic sign.
    """
    n = len(D)
    D2 = D**2
    B = -0.5 * (D2 - D2.mean(axis=0)[None, :] - D2.mean(axis=1)[:, None] + D2.mean())
    if n <= dims + 1:
        lam, V = np.linalg.eigh(B)
    else:
        start = np.sin(np.arange(1, n + 1, dtype=np.float64))  # fixed start vector: ARPACK's is random
        lam, V = eigsh(B, k=dims, which="LA", v0=start)
    order = np.argsort(lam)[::-1][:dims]
    Y = V[:, order] * np.sqrt(np.maximum(lam[order], 0.0))
    # eigenvectors have no sign: fix it (largest-magnitude coordinate positive) so results are reproducible
    signs = np.sign(Y[np.argmax(np.abs(Y), axis=0), np.arange(Y.shape[1])])
    return np.asarray(Y * np.where(signs == 0, 1.0, signs), dtype=np.float64)


def grid_on_plane(Y: NDArray[np.float64], rows: int, cols: int) -> NDArray[np.float64]:
    """Target points ``(K, 2)`` in a 2-D embedding ``Y``: a rows x cols grid at the data's quantiles.

    The embedding's first axis (longest) goes along the longer grid side.
    """
    along_rows, along_cols = (0, 1) if rows >= cols else (1, 0)
    qr = np.quantile(Y[:, along_rows], (np.arange(rows) + 0.5) / rows)
    qc = np.quantile(Y[:, along_cols], (np.arange(cols) + 0.5) / cols)
    g = grid_coords(rows, cols).astype(np.int64)
    out = np.empty((rows * cols, 2))
    out[:, along_rows] = qr[g[:, 0]]
    out[:, along_cols] = qc[g[:, 1]]
    return out
