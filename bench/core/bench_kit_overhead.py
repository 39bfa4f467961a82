"""Latency the service kit adds to a request, against a bare FastAPI app, over real HTTP.

Both apps serve the same JSON route with uvicorn on loopback; the kit's app also does request ids,
metrics, the body limit, auth and (for the POST) the Idempotency-Key store. Written, with date, commit and machine,
to bench/results/core_kit_overhead.md.
"""

from __future__ import annotations

import statistics
import tempfile
import time
import uuid
from pathlib import Path

import httpx
from fastapi import APIRouter, FastAPI
from pydantic import BaseModel

from bench.results import ResultLog
from labpour.core.app import create_app
from labpour.core.settings import ServiceSettings
from labpour.core.testing import serve_app

REQUESTS = 400


class Echo(BaseModel):
    value: float


def routes(router: APIRouter | FastAPI) -> None:
    @router.get("/value")
    def value() -> dict[str, float]:
        return {"value": 1.0}

    @router.post("/echo")
    def echo(body: Echo) -> dict[str, float]:
        return {"value": body.value}


def measure(url: str, method: str, path: str, idempotent: bool = False) -> list[float]:
    samples = []
    with httpx.Client(base_url=url) as client:
        for i in range(REQUESTS):
            headers = {"Idempotency-Key": uuid.uuid4().hex} if idempotent else {}
            started = time.perf_counter()
            if method == "GET":
                client.get(path)
            else:
                client.post(path, json={"value": i}, headers=headers)
            samples.append((time.perf_counter() - started) * 1000)
    return samples[20:]  # drop warm-up


def pct(samples: list[float], q: float) -> float:
    return statistics.quantiles(samples, n=100)[int(q) - 1]


def main() -> None:
    log = ResultLog("core_kit_overhead", "Service kit: latency it adds to a request against a bare FastAPI app")
    bare = FastAPI()
    routes(bare)
    router = APIRouter()
    routes(router)
    kit = create_app(name="bench", version="0", settings=ServiceSettings(state_dir=Path(tempfile.mkdtemp())), routers=[router])
    rows = []
    with serve_app(bare) as bare_url, serve_app(kit) as kit_url:
        for label, method, path, idem in [
            ("GET /value", "GET", "/value", False),
            ("POST /echo", "POST", "/echo", False),
            ("POST /echo + Idempotency-Key", "POST", "/echo", True),
        ]:
            base = measure(bare_url, method, path)
            ours = measure(kit_url, method, path, idem)
            rows.append((label, pct(base, 50), pct(ours, 50), pct(base, 99), pct(ours, 99)))
    log.print(f"{REQUESTS} sequential requests each over loopback HTTP (ms)")
    log.print(f"{'request':32} {'bare p50':>9} {'kit p50':>9} {'ratio':>6} {'bare p99':>9} {'kit p99':>9}")
    for label, b50, k50, b99, k99 in rows:
        log.print(f"{label:32} {b50:9.2f} {k50:9.2f} {k50 / b50:6.2f} {b99:9.2f} {k99:9.2f}")
    log.write()


if __name__ == "__main__":
    main()
