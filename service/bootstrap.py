"""The one composition root: settings in, a wired :class:`Runtime` out.

``build(settings)`` opens the :class:`~service.sites.Sites` (the main store and
every site's store and engine) and, when ``settings.zenoh.enabled`` and the
zenoh front door is installed (``service/zenoh_node.py``), the ``ZenohNode``
over the same sites.  Nothing else constructs these, so REST and zenoh always
share one engine and one store per site.
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

from service.engine import Engine
from service.settings import Settings
from service.sites import Sites
from service.store import Store
from service.telemetry import Telemetry

if TYPE_CHECKING:
    from service.cluster import Cluster

log = logging.getLogger(__name__)

ZENOH_NODE_MODULE = "service.zenoh_node"


class FrontDoor(Protocol):
    """What the runtime needs of the zenoh node."""

    def start(self) -> Any:
        """Open the session, declare everything, start workers."""
        ...

    def close(self) -> None:
        """Undeclare, stop workers, close the session."""
        ...


@dataclass
class Runtime:
    """Everything one service process runs: the sites (a store and an engine each), optionally the zenoh node."""

    settings: Settings
    sites: Sites
    zenoh: FrontDoor | None = None
    #: replica mode (``cluster.replica_id``): site ownership and forwarding, :mod:`service.cluster`
    cluster: Cluster | None = None
    _started: bool = field(default=False, repr=False)

    @property
    def engine(self) -> Engine:
        """The default site's engine."""
        return self.sites.default

    @property
    def store(self) -> Store:
        """The main store (site documents, and the shipped site's data)."""
        return self.sites.main

    @property
    def telemetry(self) -> Telemetry:
        """The service's metrics (every site's)."""
        return self.sites.telemetry

    def start(self) -> None:
        """Load every site's active model, then open the zenoh front door (REST is served by uvicorn)."""
        if self._started:
            return
        self.sites.start()
        if self.zenoh is not None:
            self.zenoh.start()
        if self.cluster is not None:
            self.cluster.start()
        self._started = True

    def close(self) -> None:
        """Stop the zenoh node, the engine, then the store (safe to call twice)."""
        try:
            if self.cluster is not None and self._started:
                self.cluster.close()  # hands its sites back before the node goes
            if self.zenoh is not None and self._started:
                self.zenoh.close()
        finally:
            self.sites.close()
            self._started = False


def zenoh_node_available() -> bool:
    """Whether the zenoh front door module is installed."""
    return importlib.util.find_spec(ZENOH_NODE_MODULE) is not None


def build(settings: Settings) -> Runtime:
    """Wire the sites and (when enabled and installed) the zenoh node; no model is loaded yet."""
    if settings.cluster.replica_id is not None:
        from service.leases import starting_alone

        with starting_alone(settings):  # replicas started at once create the schemas and register one at a time
            sites = Sites(settings, Telemetry())
        return _replica(settings, sites)
    sites = Sites(settings, Telemetry())
    node: FrontDoor | None = None
    if settings.zenoh.enabled:
        if zenoh_node_available():
            module = importlib.import_module(ZENOH_NODE_MODULE)
            node = module.ZenohNode(settings.zenoh, sites)
        else:
            log.warning("zenoh is enabled but %s is not installed; serving REST only", ZENOH_NODE_MODULE)
    return Runtime(settings=settings, sites=sites, zenoh=node)


def _replica(settings: Settings, sites: Sites) -> Runtime:
    """Replica mode: the node declares each owned site's keys as the cluster takes it."""
    from service.cluster import Cluster
    from service.zenoh_node import ZenohNode

    node = ZenohNode(settings.zenoh, sites, replica=True)
    return Runtime(settings=settings, sites=sites, zenoh=node, cluster=Cluster(settings, sites, node))
