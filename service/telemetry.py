"""Prometheus metrics of one service instance.

Each :class:`Telemetry` owns its own ``CollectorRegistry`` (never the global
one), so tests can build many engines in one process without duplicate-metric
errors, and ``GET /metrics`` shows exactly one service's numbers.
"""

from __future__ import annotations

import threading
from bisect import bisect_left
from collections.abc import Iterator, Sequence
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.core import HistogramMetricFamily
from prometheus_client.registry import Collector
from prometheus_client.utils import floatToGoString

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


class GroupedHistogram(Collector):
    """A histogram by one label whose :meth:`observe` takes ``n`` equal observations at once.

    The zenoh localize worker answers the queries it finds waiting as one group, and
    each of them took the group's time: ``prometheus_client.Histogram`` would need
    ``n`` ``observe`` calls (a lock and a bucket walk each, about 2 µs apiece),
    this one bucket search and one lock.  A custom collector (the client's public
    extension point) rendered like a ``Histogram``: cumulative ``_bucket`` samples
    with ``le`` labels, ``_count`` and ``_sum``.
    """

    def __init__(
        self, name: str, documentation: str, label: str, buckets: Sequence[float], registry: CollectorRegistry
    ) -> None:
        self._name = name
        self._documentation = documentation
        self._label = label
        self._bounds = list(buckets)
        self._lock = threading.Lock()
        self._series: dict[str, tuple[list[int], list[float]]] = {}  # label value -> (bucket counts + inf, [sum])
        registry.register(self)

    def observe(self, value: str, seconds: float, n: int = 1) -> None:
        """``n`` observations of ``seconds`` under label ``value``."""
        i = bisect_left(self._bounds, seconds)  # the first bucket whose bound is >= seconds (len: only +Inf)
        with self._lock:
            series = self._series.get(value)
            if series is None:
                series = self._series[value] = ([0] * (len(self._bounds) + 1), [0.0])
            series[0][i] += n
            series[1][0] += seconds * n

    def describe(self) -> Iterator[HistogramMetricFamily]:
        """The metric family without samples (what ``auto_describe`` registries ask for)."""
        yield HistogramMetricFamily(self._name, self._documentation, labels=[self._label])

    def collect(self) -> Iterator[HistogramMetricFamily]:
        """The current samples, one histogram per label value."""
        with self._lock:
            series = {k: (list(counts), total[0]) for k, (counts, total) in self._series.items()}
        family = HistogramMetricFamily(self._name, self._documentation, labels=[self._label])
        for value, (counts, total) in series.items():
            buckets, running = [], 0
            for bound, count in zip([*map(floatToGoString, self._bounds), "+Inf"], counts, strict=True):
                running += count
                buckets.append((bound, float(running)))
            family.add_metric([value], buckets, total)
        yield family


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
        self._query_latency = GroupedHistogram(
            "bearloc_zenoh_query_duration_seconds", "zenoh query latency, seconds", "key", LATENCY_BUCKETS, r
        )
        self._model_version = Gauge(
            "bearloc_model_version", "active model version of each site (0 = none)", ["site"], registry=r
        )
        self._request_children: dict[tuple[str, str, int], tuple[Any, Any]] = {}
        self._query_counters: dict[tuple[str, bool], Any] = {}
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
        self.observe_queries(key, ok, seconds, 1)

    def observe_queries(self, key: str, ok: bool, seconds: float, n: int) -> None:
        """``n`` zenoh queries on ``key`` answered together, each after ``seconds`` (one label lookup for all)."""
        counter = self._query_counters.get((key, ok))
        if counter is None:  # as in observe_request: one labels() lookup per label set, not per query
            counter = self._query_counters[(key, ok)] = self._queries.labels(key=key, ok="true" if ok else "false")
        counter.inc(n)
        self._query_latency.observe(key, seconds, n)

    def set_model_version(self, site: str, version: int) -> None:
        """The active model version of ``site`` is now ``version`` (0 when none)."""
        self._model_version.labels(site=site).set(version)

    def count_snapshot(self) -> None:
        """A new snapshot was published."""
        self._snapshots.inc()

    def render(self) -> bytes:
        """Prometheus text exposition (``CONTENT_TYPE``) of every metric of this instance."""
        return generate_latest(self.registry)
