"""The numpy/scipy reference of the geometric measure's answer, to check the compiled path against.

Slow on purpose and built from other parts than :mod:`service.core.geometric_kernel`:
the pose from :func:`scipy.optimize.least_squares` on the wrapped residuals (from
the same kind of linear start), the covariance from a numpy inverse, each cell's
Laplace mass by adaptive quadrature (:func:`scipy.integrate.quad` over x of the
conditional normal's mass in y), and the unknown test from
:func:`scipy.stats.chi2.sf`.  :func:`reference_locate` answers with the same
:class:`~service.core.geometric.GeometricAnswer` as
:meth:`GeometricModel.locate <service.core.geometric.GeometricModel.locate>`.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import integrate, optimize, special, stats

from . import geometric_kernel as gk
from .angles import wrap
from .bearing_frames import check_frame, wrap_heading
from .geometric import GeometricAnswer, GeometricModel


def bearing_model(landmarks: NDArray[np.float64], pose: NDArray[np.float64]) -> NDArray[np.float64]:
    """Predicted bearings ``(s,)`` of ``landmarks`` ``(s, 2)`` from ``pose`` ``(x, y)``, or ``(x, y, h)`` in the
    robot frame."""
    d = landmarks - pose[None, :2]
    theta = np.arctan2(d[:, 1], d[:, 0])
    return theta - pose[2] if pose.size == 3 else theta


def model_jacobian(landmarks: NDArray[np.float64], pose: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(s, 2)`` or ``(s, 3)``: the derivative of :func:`bearing_model` with respect to the pose."""
    d = landmarks - pose[None, :2]
    d2 = np.sum(d**2, axis=1)
    J = np.column_stack((d[:, 1] / d2, -d[:, 0] / d2))
    return np.column_stack((J, -np.ones(len(d)))) if pose.size == 3 else J


def linear_start(landmarks: NDArray[np.float64], b: NDArray[np.float64], robot: bool) -> NDArray[np.float64] | None:
    """The linear start of :mod:`service.core.geometric_kernel` in numpy (SVD null vector in the robot frame)."""
    sn, cs = np.sin(b), np.cos(b)
    if not robot:
        n = np.column_stack((-sn, cs))
        N = n.T @ n
        if np.linalg.det(N) <= 1e-12 * np.trace(N) ** 2:
            return None
        return np.linalg.solve(N, n.T @ np.sum(n * landmarks, axis=1))
    lx, ly = landmarks[:, 0], landmarks[:, 1]
    A = np.column_stack((sn * lx - cs * ly, cs * lx + sn * ly, -sn, -cs))
    v = np.linalg.svd(A)[2][-1]
    norm = math.hypot(v[0], v[1])
    if norm <= 1e-12:
        return None
    c, s, a, bb = v / norm
    p = np.array([c * a + s * bb, s * a - c * bb])
    z = np.mean(np.exp(1j * (bearing_model(landmarks, p) - b)))
    h = math.atan2(z.imag, z.real)
    return np.array([p[0], p[1], h])


def rectangle_mass(
    mean: NDArray[np.float64], cov: NDArray[np.float64], x0: float, x1: float, y0: float, y1: float
) -> float:
    """The mass of ``N(mean, cov)`` (2-D) in ``[x0, x1] x [y0, y1]`` by quadrature over x of the conditional in y."""
    sx, sy = math.sqrt(cov[0, 0]), math.sqrt(cov[1, 1])
    rho = cov[0, 1] / (sx * sy)
    sc = sy * math.sqrt(max(1.0 - rho * rho, 0.0))
    lo, hi = max(x0, mean[0] - 12 * sx), min(x1, mean[0] + 12 * sx)
    if lo >= hi:
        return 0.0

    def f(x: float) -> float:
        m = mean[1] + rho * sy / sx * (x - mean[0])
        inner = special.ndtr((y1 - m) / sc) - special.ndtr((y0 - m) / sc) if sc > 0 else float(y0 <= m <= y1)
        return float(stats.norm.pdf(x, mean[0], sx) * inner)

    return float(integrate.quad(f, lo, hi, points=[mean[0]] if lo < mean[0] < hi else None, epsabs=1e-13, limit=200)[0])


def reference_locate(
    model: GeometricModel, bearings: ArrayLike, frame: str = "world", level: float = 1e-3
) -> GeometricAnswer:
    """The reference answers of bearing vectors ``(m, L)`` (radians, NaN = unseen); see the module docs."""
    robot = check_frame(frame) == "robot"
    X = np.atleast_2d(np.asarray(bearings, dtype=np.float64))
    m, K = X.shape[0], model.n_cells
    need = 3 if robot else 2
    out = np.full((m, K + gk.EXTRA), np.nan)
    xe, ye = model.x_edges, model.y_edges
    for i, row in enumerate(X):
        use = np.isfinite(row) & model.usable
        s = int(use.sum())
        o = out[i]
        o[K + gk.SEEN] = s
        o[K + gk.DOF] = max(s - need, 0)
        if s < need:
            o[:K] = 1.0 / K
            o[K + gk.CELL], o[K + gk.UNKNOWN], o[K + gk.REASON] = -1, 1, gk.TOO_FEW
            continue
        lm, b = model.landmarks[use], wrap(row[use])
        start = linear_start(lm, b, robot)
        if start is None:
            o[:K] = 1.0 / K
            o[K + gk.CELL], o[K + gk.UNKNOWN], o[K + gk.REASON] = -1, 1, gk.DEGENERATE_POSE
            continue
        fit = optimize.least_squares(
            lambda q, lm=lm, b=b: wrap(b - bearing_model(lm, q)),
            start,
            jac=lambda q, lm=lm: -model_jacobian(lm, q),
            method="lm",
            xtol=1e-15,
            ftol=1e-15,
            gtol=1e-15,
        )
        q = fit.x
        J = model_jacobian(lm, q)
        cost = float(np.sum(wrap(b - bearing_model(lm, q)) ** 2))
        C = model.sigma**2 * np.linalg.inv(J.T @ J)
        o[K + gk.X], o[K + gk.Y] = q[0], q[1]
        o[K + gk.SXX], o[K + gk.SXY], o[K + gk.SYY] = C[0, 0], C[0, 1], C[1, 1]
        if robot:
            o[K + gk.HEADING], o[K + gk.HEADING_VAR] = float(wrap_heading(q[2])), C[2, 2]
        masses = np.array(
            [
                rectangle_mass(q[:2], C[:2, :2], xe[c], xe[c + 1], ye[r], ye[r + 1])
                for r in range(model.rows)
                for c in range(model.cols)
            ]
        )
        o[:K] = masses / masses.sum()
        o[K + gk.CELL] = int(np.argmax(o[:K]))
        d2 = cost / model.sigma**2
        dof = s - need
        unknown = dof > 0 and float(stats.chi2.sf(d2, dof)) < level
        o[K + gk.D2], o[K + gk.UNKNOWN] = d2, float(unknown)
        o[K + gk.REASON] = gk.RESIDUALS if unknown else gk.OK
    return GeometricAnswer.from_rows(out, K)
