"""The warning for people about a model that leaves cells uncovered (the robot's and the demo's summaries)."""

from __future__ import annotations

from service import wire


def coverage_warning(model: wire.ModelInfo) -> str | None:
    """``model vN leaves K cells uncovered (coverage X%): cells...; ...`` when ``model`` cannot predict some
    cells, else ``None``: a robot in such a cell is always localized somewhere else, whatever the held-out
    accuracy says."""
    if not model.uncovered:
        return None
    cells = ", ".join(map(str, model.uncovered[:10])) + (", ..." if len(model.uncovered) > 10 else "")
    share = "" if model.coverage is None else f" (coverage {100 * model.coverage:.1f}%)"
    return (
        f"model v{model.version} leaves {len(model.uncovered)} cells uncovered{share}: {cells}; "
        "estimates never land there (survey them and retrain)"
    )
