"""The core stays pure: importing it loads no adapter library, and plotting stays optional."""

from __future__ import annotations

import subprocess
import sys


def loaded_roots(imports: str, roots: tuple[str, ...]) -> list[str]:
    """Top-level packages among ``roots`` that a fresh interpreter has loaded after running ``imports``."""
    code = (
        f"import sys\n{imports}\nprint(','.join(sorted({{m.split('.')[0] for m in sys.modules}} & set({roots!r}))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    return [name for name in out.stdout.strip().split(",") if name]


def test_importing_the_core_loads_neither_zenoh_nor_fastapi() -> None:
    imports = (
        "import service.core, service.core.classifier, service.core.stats, service.core.metrics, service.core.locate, "
        "service.core.evaluate, service.core.world, service.core.angles"
    )
    assert loaded_roots(imports, ("zenoh", "fastapi", "uvicorn", "starlette", "matplotlib")) == []


def test_the_evaluate_and_plot_commands_import_matplotlib_only_when_plotting() -> None:
    imports = "import service.commands.evaluate, service.commands.plot"
    assert loaded_roots(imports, ("zenoh", "fastapi", "matplotlib")) == []
