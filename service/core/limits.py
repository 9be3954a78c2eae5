"""Reference limits from the TRUE geometry: the Bayes-optimal cell accuracy and the Cramér-Rao bound.

Both know the true landmarks and the true bearing noise ``sigma`` (radians), which
no measure does; they say how well any measure could do on the same test points.

* **Bayes limit** (:func:`bayes_cells`).  World frame: the cell of largest exact
  posterior mass, the likelihood ``prod_j N(wrap(b_j - theta_j(p)); 0, sigma^2)``
  under a uniform prior over the room, integrated over each cell with
  ``n x n`` Gauss-Legendre nodes on the part of the cell inside a window of
  :data:`WINDOW` Laplace standard deviations around the ML point (the whole room
  when the window misses it).  Robot frame: the cell of the ML pose ``(x, y, h)``.
  Noise-free: the cell of the ML point (the true point).
* **Cramér-Rao bound** (:func:`crb`, :func:`crb_rmse`): the inverse Fisher
  information ``sigma^2 (J^T J)^-1`` at the true pose (``J`` the bearings'
  derivative in ``x, y`` and, in the robot frame, the heading); the RMSE bound of
  the position is ``sqrt(mean trace)`` of its 2 x 2 block over the test points.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray
from scipy.special import chdtri

from .bearing_frames import check_frame
from .pose_kernel import robust_pose
from .world import World

#: half-width of the integration window, in Laplace standard deviations of each coordinate
WINDOW = 9.0
#: Gauss-Legendre nodes per axis and cell piece
NODES = 24

_TWO_PI = 2.0 * math.pi


def crb(landmarks: ArrayLike, xy: ArrayLike, sigma: float, frame: str = "world") -> NDArray[np.float64]:
    """The Cramér-Rao bound at each true position ``xy`` ``(m, 2)``: ``(m, 2, 2)`` (world) or ``(m, 3, 3)``
    (robot: ``x, y, heading``; the heading does not change it), m² and rad²."""
    robot = check_frame(frame) == "robot"
    lm = np.asarray(landmarks, dtype=np.float64)
    p = np.atleast_2d(np.asarray(xy, dtype=np.float64))
    d = lm[None, :, :] - p[:, None, :]
    d2 = np.sum(d**2, axis=2)
    J = np.stack((d[..., 1] / d2, -d[..., 0] / d2), axis=2)
    if robot:
        J = np.concatenate((J, -np.ones((*d2.shape, 1))), axis=2)
    info = np.einsum("mli,mlj->mij", J, J)
    return np.asarray(sigma**2 * np.linalg.inv(info))


def crb_rmse(landmarks: ArrayLike, xy: ArrayLike, sigma: float, frame: str = "world") -> tuple[float, float | None]:
    """``(position RMSE bound m, heading RMSE bound rad or None in the world frame)`` over the points ``xy``."""
    if sigma == 0:
        return 0.0, (0.0 if check_frame(frame) == "robot" else None)
    C = crb(landmarks, xy, sigma, frame)
    pos = math.sqrt(float(np.mean(C[:, 0, 0] + C[:, 1, 1])))
    return pos, (math.sqrt(float(np.mean(C[:, 2, 2]))) if C.shape[1] == 3 else None)


@njit(cache=True, nogil=True)
def _loglik(
    lm: NDArray[np.float64], b: NDArray[np.float64], x: float, y: float, inv2var: float
) -> float:  # pragma: no cover - compiled
    q = 0.0
    for j in range(lm.shape[0]):
        r = (b[j] - math.atan2(lm[j, 1] - y, lm[j, 0] - x) + math.pi) % _TWO_PI - math.pi
        q += r * r
    return -q * inv2var


@njit(cache=True, nogil=True)
def _piece(
    lm: NDArray[np.float64],
    b: NDArray[np.float64],
    inv2var: float,
    ref: float,
    x0: float,
    x1: float,
    y0: float,
    y1: float,
    nodes: NDArray[np.float64],
    weights: NDArray[np.float64],
) -> float:  # pragma: no cover - compiled
    """``int exp(loglik - ref)`` over ``[x0, x1] x [y0, y1]`` with the tensor Gauss-Legendre rule."""
    hx, hy = (x1 - x0) / 2.0, (y1 - y0) / 2.0
    cx, cy = (x1 + x0) / 2.0, (y1 + y0) / 2.0
    acc = 0.0
    for u in range(nodes.shape[0]):
        x = cx + hx * nodes[u]
        for v in range(nodes.shape[0]):
            acc += weights[u] * weights[v] * math.exp(_loglik(lm, b, x, cy + hy * nodes[v], inv2var) - ref)
    return acc * hx * hy


@njit(cache=True, nogil=True)
def exact_posterior_rows(
    lm: NDArray[np.float64],
    X: NDArray[np.float64],
    sigma: float,
    x_edges: NDArray[np.float64],
    y_edges: NDArray[np.float64],
    nodes: NDArray[np.float64],
    weights: NDArray[np.float64],
    accept: float,
    out: NDArray[np.float64],
) -> None:  # pragma: no cover - compiled
    """Write into ``out`` ``(m, K)`` each row's exact cell posterior (world frame, every landmark seen); see the
    module docs."""
    L = lm.shape[0]
    nc, nr = x_edges.shape[0] - 1, y_edges.shape[0] - 1
    idx = np.arange(L)
    H = np.empty((3, 3))
    C = np.empty((4, 4))
    inv2var = 0.5 / (sigma * sigma)
    for i in range(X.shape[0]):
        b = X[i]
        px, py, _, cost, ok = robust_pose(lm, b, idx, L, False, H, C, x_edges, y_edges, accept)
        ref = -cost * inv2var if ok else 0.0
        wx0, wx1, wy0, wy1 = x_edges[0], x_edges[nc], y_edges[0], y_edges[nr]
        if ok:
            sx = sigma * math.sqrt(C[0, 0])
            sy = sigma * math.sqrt(C[1, 1])
            wx0, wx1 = max(wx0, px - WINDOW * sx), min(wx1, px + WINDOW * sx)
            wy0, wy1 = max(wy0, py - WINDOW * sy), min(wy1, py + WINDOW * sy)
        whole = not (wx0 < wx1 and wy0 < wy1)
        if whole:
            wx0, wx1, wy0, wy1 = x_edges[0], x_edges[nc], y_edges[0], y_edges[nr]
        if whole or not ok:  # the best node's log-likelihood as the reference, so exp() cannot underflow to 0
            ref = -math.inf
            for r in range(nr):
                for c in range(nc):
                    for u in range(nodes.shape[0]):
                        x = (x_edges[c] + x_edges[c + 1]) / 2.0 + (x_edges[c + 1] - x_edges[c]) / 2.0 * nodes[u]
                        for v in range(nodes.shape[0]):
                            y = (y_edges[r] + y_edges[r + 1]) / 2.0 + (y_edges[r + 1] - y_edges[r]) / 2.0 * nodes[v]
                            ref = max(ref, _loglik(lm, b, x, y, inv2var))
        total = 0.0
        for r in range(nr):
            for c in range(nc):
                x0, x1 = max(x_edges[c], wx0), min(x_edges[c + 1], wx1)
                y0, y1 = max(y_edges[r], wy0), min(y_edges[r + 1], wy1)
                m = 0.0
                if x0 < x1 and y0 < y1:
                    m = _piece(lm, b, inv2var, ref, x0, x1, y0, y1, nodes, weights)
                out[i, r * nc + c] = m
                total += m
        for k in range(nr * nc):
            out[i, k] = out[i, k] / total if total > 0 else 1.0 / (nr * nc)


def exact_posterior(
    world: World, X: ArrayLike, sigma: float, landmarks: ArrayLike | None = None, nodes: int = NODES
) -> NDArray[np.float64]:
    """``(m, K)`` the exact cell posterior of world-frame bearings ``X`` ``(m, L)`` (every landmark seen) under
    noise ``sigma`` > 0 rad and the true ``landmarks`` (default: the world's)."""
    lm = np.ascontiguousarray(world.landmarks if landmarks is None else landmarks, dtype=np.float64)
    Xa = np.ascontiguousarray(np.atleast_2d(np.asarray(X, dtype=np.float64)))
    g, w = np.polynomial.legendre.leggauss(nodes)
    out = np.empty((Xa.shape[0], world.n_cells))
    x_edges = np.linspace(0.0, world.width, world.cols + 1)
    y_edges = np.linspace(0.0, world.height, world.rows + 1)
    accept = _accept(sigma, lm.shape[0] - 2)
    exact_posterior_rows(lm, Xa, float(sigma), x_edges, y_edges, g, w, accept, out)
    return out


def _accept(sigma: float, dof: int) -> float:
    """The cost (rad²) above which the ML search restarts: the chi-square quantile at 1e-3 of ``dof``."""
    return float(max(sigma, 1e-12) ** 2 * chdtri(dof, 1e-3)) if dof > 0 else math.inf


def ml_poses(world: World, X: ArrayLike, sigma: float, frame: str = "world") -> NDArray[np.float64]:
    """``(m, 3)`` the ML pose ``(x, y, heading)`` of each bearing row (every landmark seen) with the world's
    landmarks (heading 0 in the world frame; NaN where the pose is degenerate)."""
    robot = check_frame(frame) == "robot"
    lm = np.ascontiguousarray(world.landmarks, dtype=np.float64)
    Xa = np.atleast_2d(np.asarray(X, dtype=np.float64))
    out = np.full((Xa.shape[0], 3), np.nan)
    idx = np.arange(lm.shape[0])
    H, C = np.empty((3, 3)), np.empty((4, 4))
    x_edges = np.linspace(0.0, world.width, world.cols + 1)
    y_edges = np.linspace(0.0, world.height, world.rows + 1)
    accept = _accept(sigma, lm.shape[0] - (3 if robot else 2))
    for i, b in enumerate(Xa):
        row = np.ascontiguousarray(b)
        px, py, h, _, ok = robust_pose(lm, row, idx, lm.shape[0], robot, H, C, x_edges, y_edges, accept)
        if ok:
            out[i] = px, py, h
    return out


def bayes_cells(world: World, X: ArrayLike, sigma: float, frame: str = "world") -> NDArray[np.int64]:
    """``(m,)`` the 1-based cell the Bayes-limit rule names for each bearing row ``X`` (every landmark seen)
    with the world's true landmarks and noise ``sigma``; see the module docs."""
    fr = check_frame(frame)
    if fr == "world" and sigma > 0:
        return np.asarray(np.argmax(exact_posterior(world, X, sigma), axis=1) + 1, dtype=np.int64)
    pose = ml_poses(world, X, sigma, fr)
    cells = world.cell_of(np.nan_to_num(pose[:, :2], nan=-1.0))
    return np.asarray(np.where(np.isnan(pose[:, 0]), 0, cells), dtype=np.int64)
