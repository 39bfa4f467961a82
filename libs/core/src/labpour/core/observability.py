"""Structured JSON logs, the request id that ties them together across services, and metrics.

The request id arrives in ``X-Request-ID`` (or is made here), is stored in a context variable
for the duration of the request, is written into every log line, is echoed in the response,
and is forwarded by the typed clients so one LIMS request can be followed through all services.
"""

from __future__ import annotations

import contextvars
import json
import logging
import os
import random
import sys
import time
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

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


class ServiceMetrics:
    """A registry per app (so several apps can live in one test process) and its HTTP metrics.

    Services add their own domain counters with :meth:`counter`, :meth:`gauge`, :meth:`histogram`.
    """

    def __init__(self, service: str) -> None:
        self.service = service
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "labpour_http_requests_total",
            "HTTP requests by route, method and status.",
            ["route", "method", "status"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "labpour_http_request_duration_seconds",
            "HTTP request latency by route and method.",
            ["route", "method"],
            registry=self.registry,
            buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30),
        )

        # Each (route, method, status)'s counter and histogram series, bound once: prometheus_client's labels()
        # validates and hashes the label values and takes a lock on every call. Bounded by the route templates.
        self._request_series: dict[tuple[str, str, int], tuple[Counter, Histogram]] = {}

    def request_series(self, route: str, method: str, status: int) -> tuple[Counter, Histogram]:
        """The request counter's and latency histogram's series for one route template, method and status."""
        key = (route, method, status)
        series = self._request_series.get(key)
        if series is None:
            series = (self.requests.labels(route, method, str(status)), self.latency.labels(route, method))
            self._request_series[key] = series
        return series

    def counter(self, name: str, doc: str, labels: tuple[str, ...] = ()) -> Counter:
        return Counter(name, doc, list(labels), registry=self.registry)

    def gauge(self, name: str, doc: str, labels: tuple[str, ...] = ()) -> Gauge:
        return Gauge(name, doc, list(labels), registry=self.registry)

    def histogram(self, name: str, doc: str, labels: tuple[str, ...] = (), buckets: tuple[float, ...] | None = None) -> Histogram:
        if buckets is None:
            return Histogram(name, doc, list(labels), registry=self.registry)
        return Histogram(name, doc, list(labels), registry=self.registry, buckets=buckets)
