"""Helpers for tests: wait for a condition by polling, serve an app on a free loopback port in a background thread,
fuzz it with schemathesis."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import httpx
import uvicorn
from fastapi import FastAPI

from labpour.core.serve import UVICORN_OPTIONS

T = TypeVar("T")


def eventually(
    predicate: Callable[[], T],
    timeout_s: float = 10.0,
    *,
    what: str = "the condition",
    interval_s: float = 0.02,
    ignoring: tuple[type[BaseException], ...] = (),
) -> T:
    """Poll ``predicate`` until it returns a truthy value and return that value.

    Tests wait with this instead of sleeping and then asserting: it returns as soon as the system gets there, and
    on a loaded machine it waits up to ``timeout_s`` instead of failing. Exceptions of the types in ``ignoring``
    (e.g. a service still starting) count as "not yet"; any other propagates. On timeout it raises an
    AssertionError naming ``what`` and the last value seen."""
    deadline = time.monotonic() + timeout_s
    last: object = None
    while True:
        try:
            value = predicate()
        except ignoring as exc:
            last = exc
        else:
            if value:
                return value
            last = value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not reached within {timeout_s:g} s (last: {last!r})"[:2000])
        time.sleep(interval_s)


def holds_throughout(
    predicate: Callable[[], object], window_s: float = 1.0, *, what: str = "the condition", interval_s: float = 0.02
) -> None:
    """Assert that ``predicate`` stays truthy for a whole window, polled: how a test shows that something does
    *not* happen (nothing moves, no program starts). It fails at the first poll that sees it false."""
    deadline = time.monotonic() + window_s
    polls = 0
    while True:
        value = predicate()
        polls += 1
        if not value:
            raise AssertionError(f"{what}: broken after {polls} polls within {window_s:g} s (got {value!r})"[:2000])
        if time.monotonic() > deadline:
            return
        time.sleep(interval_s)


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


@contextmanager
def serve_app(app: FastAPI, host: str = "127.0.0.1", timeout_s: float = 60.0) -> Iterator[str]:
    """Run ``app`` with uvicorn on a free port; yield its base URL; stop it on exit."""
    port = free_port(host)
    server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, lifespan="on", **UVICORN_OPTIONS))
    thread = threading.Thread(target=server.run, name=f"uvicorn-{port}", daemon=True)
    thread.start()
    deadline = time.monotonic() + timeout_s
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError(f"server on port {port} did not start")
        time.sleep(0.02)
    try:
        yield f"http://{host}:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout_s)


# The fuzz checks a service must pass: schemathesis's defaults but positive_data_acceptance, which expects every
# schema-valid request to succeed; the services rightly answer 422 to what a schema cannot say (an unknown
# container name, a target beyond what the simulation pool covers, a volume above a flask's capacity).
FUZZ_EXCLUDED_CHECKS = ("positive_data_acceptance",)


def run_schemathesis(
    base_url: str,
    *,
    token: str | None,
    max_examples: int,
    seed: int,
    report_path: Path,
    timeout_s: float = 600.0,
    extra_args: Sequence[str] = (),
) -> dict[str, Any]:
    """Fuzz a live service with the schemathesis CLI (its default checks but FUZZ_EXCLUDED_CHECKS, every phase
    including stateful links); return its JSON run report (``test_cases``, ``failures``, ``running_time``)."""
    command = [
        sys.executable,
        "-c",
        "import sys; from schemathesis.cli import schemathesis; sys.exit(schemathesis())",
        "run",
        f"{base_url}/openapi.json",
        "--max-examples",
        str(max_examples),
        "--seed",
        str(seed),
        "--exclude-checks",
        ",".join(FUZZ_EXCLUDED_CHECKS),
        "--no-color",
        "--workers",
        "1",
        "--request-timeout",
        "60",
        "--report",
        "json",
        "--report-json-path",
        str(report_path),
        *extra_args,
    ]
    if token:
        command += ["--header", f"Authorization: Bearer {token}"]
    # The first /openapi.json builds the schema (seconds on a loaded machine; the CLI waits 10 s): build it here.
    httpx.get(f"{base_url}/openapi.json", timeout=300.0).raise_for_status()
    completed = subprocess.run(command, capture_output=True, text=True, timeout=timeout_s, cwd=report_path.parent, check=False)
    if not report_path.exists():
        raise RuntimeError(
            f"schemathesis wrote no report (exit {completed.returncode}): {completed.stdout[-2000:]}{completed.stderr[-2000:]}"
        )
    report: dict[str, Any] = json.loads(report_path.read_text())
    report["output_tail"] = completed.stdout[-6000:]
    return report
