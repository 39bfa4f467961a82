"""The kit's request metrics read, on /metrics, as prometheus_client's own Counter and Histogram would."""

from __future__ import annotations

import re

from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest

from labpour.core.observability import LATENCY_BUCKETS_S, ServiceMetrics

# Bucket edges (a bound itself belongs to its bucket), between them, zero and past the last bound.
OBSERVATIONS = [
    ("/runs/{run_id}", "GET", 304, 0.001),
    ("/runs/{run_id}", "GET", 304, 0.0010001),
    ("/runs/{run_id}", "GET", 200, 0.0),
    ("/runs/{run_id}", "GET", 404, 0.3),
    ("/runs", "POST", 202, 30.0),
    ("/runs", "POST", 202, 41.5),
    ("/runs", "POST", 422, 0.0025),
]


def without_created_values(text: str) -> str:
    """The exposition with the ``_created`` timestamps blanked: they differ by when each series began."""
    return re.sub(r"^(\w+_created\{.*\}) \S+$", r"\1 T", text, flags=re.MULTILINE)


def test_the_exposition_equals_prometheus_clients_counter_and_histogram():
    kit = ServiceMetrics("test")
    reference = CollectorRegistry()
    requests = Counter(
        "labpour_http_requests_total",
        "HTTP requests by route, method and status.",
        ["route", "method", "status"],
        registry=reference,
    )
    latency = Histogram(
        "labpour_http_request_duration_seconds",
        "HTTP request latency by route and method.",
        ["route", "method"],
        registry=reference,
        buckets=LATENCY_BUCKETS_S,
    )
    for route, method, status, seconds in OBSERVATIONS:
        kit.requests.record(route, method, status, seconds)
        requests.labels(route, method, str(status)).inc()
        latency.labels(route, method).observe(seconds)

    ours = generate_latest(kit.registry).decode()
    assert without_created_values(ours) == without_created_values(generate_latest(reference).decode())
    assert 'labpour_http_request_duration_seconds_bucket{le="0.001",method="GET",route="/runs/{run_id}"} 2.0' in ours
    assert 'labpour_http_request_duration_seconds_bucket{le="30.0",method="POST",route="/runs"} 2.0' in ours
    assert 'labpour_http_request_duration_seconds_bucket{le="+Inf",method="POST",route="/runs"} 3.0' in ours
