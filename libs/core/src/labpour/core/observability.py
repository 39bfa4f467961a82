"""Structured JSON logs, the request id that ties them together across services, and metrics.

The request id arrives in ``X-Request-ID`` (or is made here), is stored in a context variable
for the duration of the request, is written into every log line, is echoed in the response,
and is forwarded by the typed clients so one LIMS request can be followed through all services.
"""

from __future__ import annotations

import bisect
import contextvars
import json
import logging
import os
import random
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.core import CounterMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector
from prometheus_client.samples import Sample

REQUEST_ID_HEADER = "X-Request-ID"
request_id_var: contextvars.ContextVar[str | None] = contextvars.ContextVar("labpour_request_id", default=None)

_STD_ATTRS = set(vars(logging.LogRecord("", 0, "", 0, "", (), None))) | {"message", "asctime"}


# Request ids need to be unique, not unpredictable: 128 bits from a generator seeded once from the OS (and again
# in a forked child) spare every request the system call of uuid4's os.urandom, the largest single cost of a 304.
_request_ids = random.Random(os.urandom(32))
os.register_at_fork(after_in_child=lambda: _request_ids.seed(os.urandom(32)))


def new_request_id() -> str:
    """32 hex digits (128 random bits), as uuid4's hex had."""
    return f"{_request_ids.getrandbits(128):032x}"


class JsonFormatter(logging.Formatter):
    def __init__(self, service: str) -> None:
        super().__init__()
        self.service = service

    def format(self, record: logging.LogRecord) -> str:
        entry: dict[str, Any] = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)) + f".{int(record.msecs):03d}Z",
            "level": record.levelname,
            "service": self.service,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        request_id = request_id_var.get()
        if request_id:
            entry["request_id"] = request_id
        for key, value in record.__dict__.items():
            if key not in _STD_ATTRS and not key.startswith("_"):
                entry[key] = value if isinstance(value, (str, int, float, bool, type(None))) else repr(value)
        if record.exc_info:
            entry["exc"] = self.formatException(record.exc_info)
        return json.dumps(entry)


def configure_logging(service: str, level: str = "INFO") -> None:
    """Send every logger's records to stderr as one JSON object per line."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter(service))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        logging.getLogger(name).handlers[:] = []
        logging.getLogger(name).propagate = True
    logging.getLogger("httpx").setLevel(logging.WARNING)
    # Access lines are replaced by our own request log with the request id.
    logging.getLogger("uvicorn.access").setLevel(logging.WARNING)


LATENCY_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class HttpRequestMetrics(Collector):
    """The kit's two series of every HTTP request, as one Prometheus collector: ``labpour_http_requests_total``
    (by route template, method and status) and ``labpour_http_request_duration_seconds`` (a histogram by route
    template and method), exposed as prometheus_client's ``Counter`` and ``Histogram`` expose them, ``_created``
    included.

    Every request is recorded, so recording is the hot path's: one lock and one bisect, where a bound ``Counter``
    and ``Histogram`` take a lock per value and walk the buckets in Python. The series are bounded by the route
    templates.
    """

    def __init__(self, registry: CollectorRegistry) -> None:
        self._lock = threading.Lock()
        # (route, method, status) -> [count, created]; (route, method) -> [per-bucket counts..., +Inf count, sum, created]
        self._requests: dict[tuple[str, str, int], list[float]] = {}
        self._latency: dict[tuple[str, str], list[float]] = {}
        registry.register(self)

    def record(self, route: str, method: str, status: int, seconds: float) -> None:
        with self._lock:
            count = self._requests.get((route, method, status))
            if count is None:
                count = self._requests[(route, method, status)] = [0.0, time.time()]
            count[0] += 1
            latency = self._latency.get((route, method))
            if latency is None:
                latency = self._latency[(route, method)] = [0.0] * (len(LATENCY_BUCKETS_S) + 2) + [time.time()]
            latency[bisect.bisect_left(LATENCY_BUCKETS_S, seconds)] += 1  # le: the first bound >= seconds
            latency[-2] += seconds

    def collect(self) -> Iterator[Metric]:
        with self._lock:
            requests = {key: list(value) for key, value in self._requests.items()}
            latency = {key: list(value) for key, value in self._latency.items()}
        total = CounterMetricFamily(
            "labpour_http_requests", "HTTP requests by route, method and status.", labels=["route", "method", "status"]
        )
        for (route, method, status), (count, created) in requests.items():
            total.add_metric([route, method, str(status)], count, created=created)
        yield total
        name = "labpour_http_request_duration_seconds"
        histogram = HistogramMetricFamily(name, "HTTP request latency by route and method.", labels=["route", "method"])
        bounds = [*(str(bound) for bound in LATENCY_BUCKETS_S), "+Inf"]
        for (route, method), values in latency.items():
            cumulative, buckets = 0.0, []
            for bound, count in zip(bounds, values[: len(bounds)], strict=True):
                cumulative += count
                buckets.append((bound, cumulative))
            histogram.add_metric([route, method], buckets, sum_value=values[-2])
            histogram.samples.append(Sample(f"{name}_created", {"route": route, "method": method}, values[-1]))
        yield histogram


class ServiceMetrics:
    """A registry per app (so several apps can live in one test process) and its HTTP metrics.

    Services add their own domain counters with :meth:`counter`, :meth:`gauge`, :meth:`histogram`.
    """

    def __init__(self, service: str) -> None:
        self.service = service
        self.registry = CollectorRegistry()
        self.requests = HttpRequestMetrics(self.registry)

    def counter(self, name: str, doc: str, labels: tuple[str, ...] = ()) -> Counter:
        return Counter(name, doc, list(labels), registry=self.registry)

    def gauge(self, name: str, doc: str, labels: tuple[str, ...] = ()) -> Gauge:
        return Gauge(name, doc, list(labels), registry=self.registry)

    def histogram(self, name: str, doc: str, labels: tuple[str, ...] = (), buckets: tuple[float, ...] | None = None) -> Histogram:
        if buckets is None:
            return Histogram(name, doc, list(labels), registry=self.registry)
        return Histogram(name, doc, list(labels), registry=self.registry, buckets=buckets)
