"""Prometheus metrics of one service instance.

Each :class:`Telemetry` owns its own ``CollectorRegistry`` (never the global
one), so tests can build many engines in one process without duplicate-metric
errors, and ``GET /metrics`` shows exactly one service's numbers.
"""

from __future__ import annotations

from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

#: latency buckets, seconds: sub-millisecond resolution for /localize, seconds for training
LATENCY_BUCKETS: tuple[float, ...] = (
    0.0001,
    0.00025,
    0.0005,
    0.001,
    0.0025,
    0.005,
    0.01,
    0.025,
    0.05,
    0.1,
    0.25,
    0.5,
    1.0,
    2.5,
    5.0,
    10.0,
    30.0,
)

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


class Telemetry:
    """Counters, histograms and gauges of requests, ingest, drops and the model version."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self._requests = Counter(
            "bearloc_http_requests", "HTTP requests answered", ("route", "method", "status"), registry=r
        )
        self._latency = Histogram(
            "bearloc_http_request_duration_seconds",
            "HTTP request latency, seconds, by route template",
            ("route", "method"),
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self._observations = Counter(
            "bearloc_observations_ingested", "observations durably stored", ("source",), registry=r
        )
        self._bad = Counter(
            "bearloc_bad_samples_dropped", "bad samples refused or dropped", ("source", "reason"), registry=r
        )
        self._queries = Counter("bearloc_zenoh_queries", "zenoh queries answered", ("key", "ok"), registry=r)
        self._query_latency = Histogram(
            "bearloc_zenoh_query_duration_seconds",
            "zenoh query latency, seconds",
            ("key",),
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self._model_version = Gauge("bearloc_model_version", "active model version (0 = none)", registry=r)
        self._request_children: dict[tuple[str, str, int], tuple[Any, Any]] = {}
        self._query_children: dict[tuple[str, bool], tuple[Any, Any]] = {}
        self._snapshots = Counter(
            "bearloc_snapshots_published", "model snapshots published (training, activation, online)", registry=r
        )

    def count_observations(self, n: int, source: str) -> None:
        """``n`` observations from ``source`` ("rest" | "zenoh") were committed to the store."""
        if n > 0:
            self._observations.labels(source=source).inc(n)

    def count_bad_sample(self, source: str, reason: str) -> None:
        """One bad sample from ``source`` was refused or dropped, e.g. reason "validation"."""
        self._bad.labels(source=source, reason=reason).inc()

    def observe_request(self, route: str, method: str, status: int, seconds: float) -> None:
        """One HTTP request on route template ``route`` answered ``status`` after ``seconds``."""
        key = (route, method, status)
        children = self._request_children.get(key)
        if children is None:  # labels() costs a lock and a dict walk; cache the children per label set
            children = (
                self._requests.labels(route=route, method=method, status=str(status)),
                self._latency.labels(route=route, method=method),
            )
            self._request_children[key] = children
        children[0].inc()
        children[1].observe(seconds)

    def observe_query(self, key: str, ok: bool, seconds: float) -> None:
        """One zenoh query on ``key`` answered (``ok`` = not ``reply_err``) after ``seconds``."""
        children = self._query_children.get((key, ok))
        if children is None:  # as in observe_request: one labels() lookup per label set, not per query
            children = (
                self._queries.labels(key=key, ok="true" if ok else "false"),
                self._query_latency.labels(key=key),
            )
            self._query_children[(key, ok)] = children
        children[0].inc()
        children[1].observe(seconds)

    def observe_queries(self, key: str, ok: bool, seconds: float, n: int) -> None:
        """``n`` zenoh queries on ``key`` answered together, each after ``seconds`` (one label lookup for all)."""
        children = self._query_children.get((key, ok))
        if children is None:
            self.observe_query(key, ok, seconds)
            n -= 1
            children = self._query_children[(key, ok)]
        if n <= 0:
            return
        children[0].inc(n)
        observe = children[1].observe
        for _ in range(n):
            observe(seconds)

    def set_model_version(self, version: int) -> None:
        """The active model version is now ``version`` (0 when none)."""
        self._model_version.set(version)

    def count_snapshot(self) -> None:
        """A new snapshot was published."""
        self._snapshots.inc()

    def render(self) -> bytes:
        """Prometheus text exposition (``CONTENT_TYPE``) of every metric of this instance."""
        return generate_latest(self.registry)
