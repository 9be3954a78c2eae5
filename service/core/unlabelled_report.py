"""The JSON-able train report of the geometric measure learned without labels (:mod:`service.core.unlabelled`).

Shaped like the surveyed measure's (:func:`service.core.geometric.train_report`):
per landmark the learned position, its standard deviations, sightings, whether it
is determined and why not, and, where the site document gives x/y, the
difference; then what is particular to a map learned without labels:
``learned_without_labels: true``, how the site's frame was fixed (``frame_from``:
``room``, ``room+step``, ``landmarks`` or ``labels``, with the similarity), the
scale from the step length where it was known (and, when the frame came from
elsewhere, how far the two scales disagree), the walk model, and the streams.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .geometric import GeometricModel
from .unlabelled_frame import Similarity
from .unlabelled_path import WalkFit


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def unlabelled_report(
    model: GeometricModel,
    cov: NDArray[np.float64],
    sightings: NDArray[np.int64],
    why: list[str | None],
    given: NDArray[np.float64],
    frame: str,
    sim: Similarity,
    walk: WalkFit | None,
    scale_from_step: float | None,
    segments: NDArray[np.int64],
    ordered: NDArray[np.bool_],
    n_rows: int,
) -> dict[str, Any]:
    """The report: ``model`` with its landmark covariances ``cov`` ``(L, 2, 2)`` (m², the frame held),
    ``sightings`` ``(L,)``, ``why`` (poorly determined), the site's ``given`` x/y ``(L, 2)`` (NaN: unknown),
    the bearing ``frame``, the similarity ``sim``, the walk fit and the streams."""
    rows = []
    errors = []
    for j in range(model.n_landmarks):
        lm = model.landmarks[j]
        entry: dict[str, Any] = {
            "index": j,
            "x": _num(lm[0]),
            "y": _num(lm[1]),
            "std_x_m": None,
            "std_y_m": None,
            "std_major_m": None,
            "sightings": int(sightings[j]),
            "determined": bool(model.usable[j]),
            "why": why[j],
            "given": None,
            "difference_m": None,
        }
        if np.isfinite(cov[j]).all():
            entry["std_x_m"], entry["std_y_m"] = _num(math.sqrt(cov[j, 0, 0])), _num(math.sqrt(cov[j, 1, 1]))
            entry["std_major_m"] = _num(math.sqrt(max(float(np.linalg.eigvalsh(cov[j])[-1]), 0.0)))
        if np.isfinite(given[j]).all():
            entry["given"] = {"x": float(given[j, 0]), "y": float(given[j, 1])}
            if np.isfinite(lm).all():
                diff = float(np.hypot(*(lm - given[j])))
                entry["difference_m"] = diff
                if model.usable[j]:
                    errors.append(diff)
        rows.append(entry)
    counts = np.bincount(segments, minlength=ordered.size) if segments.size else np.zeros(0, dtype=np.int64)
    report: dict[str, Any] = {
        "learned_without_labels": True,
        "frame": frame,
        "headings": "learned" if frame == "robot" else None,
        "n_observations": n_rows,
        "n_streams": int(np.count_nonzero(counts)),
        "n_ordered_streams": int(np.count_nonzero(ordered & (counts > 0))),
        "sigma_rad": model.sigma,
        "sigma_deg": math.degrees(model.sigma),
        "n_determined": int(model.usable.sum()),
        "landmarks": rows,
        "landmark_rms_error_m": math.sqrt(float(np.mean(np.square(errors)))) if errors else None,
        "frame_from": sim.source,
        "similarity": {
            "scale": sim.scale,
            "rotation_rad": sim.rotation,
            "translation_m": [float(v) for v in sim.translation],
            "room_noise_factor": _num(sim.noise_factor),
            "half_turn_ambiguous": sim.ambiguous,
        },
        "landmark_std_note": "with the frame held: how well the map's shape fixes each landmark (the frame's own "
        "uncertainty is not in it)",
        "scale_from_step": scale_from_step,
        "walk": None,
    }
    if scale_from_step is not None and not sim.source.endswith("step"):
        report["step_scale_disagreement"] = scale_from_step / sim.scale - 1.0
    if walk is not None:
        report["walk"] = {"step_map_units": walk.step, "rho": walk.rho, "noise_factor": walk.noise_factor}
    return report
