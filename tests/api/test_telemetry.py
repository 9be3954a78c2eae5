"""The grouped zenoh latency histogram renders exactly what prometheus_client's Histogram renders."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Histogram, generate_latest

from service.telemetry import LATENCY_BUCKETS, GroupedHistogram, Telemetry


def _samples(registry: CollectorRegistry, name: str) -> list[str]:
    """The exposition lines of ``name``'s buckets, count and sum (without the ``_created`` time)."""
    text = generate_latest(registry).decode()
    return [line for line in text.splitlines() if line.startswith(name) and "_created" not in line]


def test_n_equal_observations_at_once_equal_n_histogram_observations() -> None:
    grouped_registry, reference_registry = CollectorRegistry(), CollectorRegistry()
    grouped = GroupedHistogram("lat", "latency", "key", LATENCY_BUCKETS, grouped_registry)
    reference = Histogram("lat", "latency", ("key",), buckets=LATENCY_BUCKETS, registry=reference_registry)
    # on a bucket bound, between bounds, beyond the last one, zero; groups of one and of many
    groups = [("a", 0.00025, 3), ("a", 0.0003, 1), ("b", 45.0, 2), ("a", 0.0, 5), ("b", 0.1, 1), ("a", 10.0, 64)]
    for key, seconds, n in groups:
        grouped.observe(key, seconds, n)
        for _ in range(n):
            reference.labels(key=key).observe(seconds)
    got = _samples(grouped_registry, "lat")
    assert got == _samples(reference_registry, "lat")
    assert 'lat_count{key="a"} 73.0' in got and 'lat_bucket{key="b",le="+Inf"} 3.0' in got


def test_zenoh_queries_are_counted_and_timed_per_query() -> None:
    telemetry = Telemetry()
    telemetry.observe_queries("bearloc/localize", True, 0.0004, 17)
    telemetry.observe_query("bearloc/localize", False, 0.002)
    text = telemetry.render().decode()
    assert 'bearloc_zenoh_queries_total{key="bearloc/localize",ok="true"} 17.0' in text
    assert 'bearloc_zenoh_queries_total{key="bearloc/localize",ok="false"} 1.0' in text
    assert 'bearloc_zenoh_query_duration_seconds_count{key="bearloc/localize"} 18.0' in text
    assert 'bearloc_zenoh_query_duration_seconds_bucket{key="bearloc/localize",le="0.0005"} 17.0' in text
