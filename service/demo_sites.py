"""The demo's sites: each one's share of the run, the checks of ``--site`` files, the coverage warning."""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from service import wire
from service.core.errors import BearlocError
from service.core.site import load_site_file

#: the site the service serves without ``--site`` (its default site, the paper's room)
PAPER_SITE = "paper"


@dataclass
class SiteRun:
    """One site's share of the demo: its robots' numbering, its training clock, its newest model and counts.

    Attributes:
        id: the site id (its routes are ``/sites/{id}/...``).
        number: 1-based position among the demo's sites; its robots are ``s{number}`` (survey) and
            ``l{number}`` (localizing), so robot ids stay unique across sites in the summary and the pid lines.
        last_train: monotonic time the last training attempt ended (0: none yet); the next waits from there.
        last_model: the newest model the demo trained here, as ``GET /sites/{id}/models`` describes it.
        n_observations: observations of the site's robots, from the last poll.
        localizers_started: whether its localizing robot was started (after its first model).
        training: the thread of its training in flight, if any (:meth:`Demo.train`).
    """

    id: str
    number: int
    last_train: float = 0.0
    last_model: wire.ModelInfo | None = None
    n_observations: int = 0
    localizers_started: bool = False
    training: threading.Thread | None = field(default=None, repr=False)

    @property
    def survey_id(self) -> str:
        """The id of the site's survey robot."""
        return f"s{self.number}"

    @property
    def localize_id(self) -> str:
        """The id of the site's localizing robot."""
        return f"l{self.number}"


def demo_sites(files: Sequence[Path]) -> list[str]:
    """The ids of the sites in ``files``, checked before anything starts (RuntimeError saying which file and
    why): each must parse, be no second ``paper`` or a repeated id, and place every landmark (robots simulate
    bearings from the positions)."""
    ids: list[str] = []
    for path in files:
        try:
            site = load_site_file(path)
        except BearlocError as e:
            raise RuntimeError(e.message) from None
        if site.id == PAPER_SITE or site.id in ids:
            raise RuntimeError(f"site file {str(path)!r}: the demo already serves a site {site.id!r}")
        if not site.placed:
            raise RuntimeError(
                f"site file {str(path)!r}: every landmark needs x and y for the simulated robots to walk there"
            )
        ids.append(site.id)
    return ids
