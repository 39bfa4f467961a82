"""``GET /runs/{id}`` under 100 concurrent clients: p50/p99 latency and errors.

The orchestrator runs as its own process (uvicorn, like in the stack) on a fresh store, with the
cell entered by hand and a queue of runs whose engine is off, so only the API is measured.
Usage: ``python -m bench.orchestrator.bench_get_run_latency [--clients 100] [--seconds 20]``
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

from labpour.core.testing import free_port

ROOT = Path(__file__).resolve().parents[2]


def start_orchestrator(state_dir: str) -> tuple[subprocess.Popen[bytes], str]:
    port = free_port()
    env = dict(os.environ, LABPOUR_ORCHESTRATOR_PORT=str(port), LABPOUR_ORCHESTRATOR_STATE_DIR=state_dir,
               LABPOUR_ORCHESTRATOR_ENGINE="false", LABPOUR_ORCHESTRATOR_LOG_LEVEL="WARNING")
    proc = subprocess.Popen([sys.executable, "-m", "labpour.orchestrator"], env=env, cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            if httpx.get(url + "/ready", timeout=1).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    proc.kill()
    raise SystemExit("orchestrator did not start")


def stock(url: str, runs: int) -> list[str]:
    flask = {"kind": "flask", "container": "Cell_Flask_160mL", "location": "incubator_shelf_1", "contents": "cells",
             "volume_ml": 50.0, "capped": True}
    with httpx.Client(base_url=url, timeout=10) as client:
        client.put("/inventory/flask_1", json=flask).raise_for_status()
        ids = []
        for i in range(runs):
            reply = client.post("/runs", json={"workflow": "change-media" if i % 2 else "analyze-growth"})
            reply.raise_for_status()
            ids.append(reply.json()["run_id"])
        return ids


async def hammer(url: str, run_ids: list[str], clients: int, seconds: float,
                 path: str = "/runs/{}") -> tuple[list[float], int, int]:
    latencies: list[float] = []
    errors = 0
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=url, timeout=10, limits=limits) as client:
        stop = time.monotonic() + seconds

        async def one(worker: int) -> None:
            nonlocal errors
            i = worker
            while time.monotonic() < stop:
                started = time.perf_counter()
                try:
                    reply = await client.get(path.format(run_ids[i % len(run_ids)]))
                    ok = reply.status_code == 200
                except httpx.HTTPError:
                    ok = False
                latencies.append(time.perf_counter() - started)
                errors += 0 if ok else 1
                i += clients

        await asyncio.gather(*(one(w) for w in range(clients)))
    return latencies, errors, len(latencies)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--clients", type=int, default=100)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--runs", type=int, default=20, help="runs in the store (change-media has 53 steps)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as state_dir:
        proc, url = start_orchestrator(state_dir)
        try:
            ids = stock(url, args.runs)
            asyncio.run(hammer(url, ids, 10, 1.0))  # warm-up
            latencies, errors, total = asyncio.run(hammer(url, ids, args.clients, args.seconds))
            # Baseline in the same run: the kit's /health, which touches nothing.
            base, base_errors, base_total = asyncio.run(hammer(url, ids, args.clients, args.seconds, "/health"))
        finally:
            proc.terminate()
            proc.wait(10)
    ms = sorted(x * 1000 for x in latencies)
    p50 = statistics.median(ms)
    p99 = ms[min(len(ms) - 1, int(0.99 * len(ms)))]
    print(f"GET /runs/{{id}}: {args.clients} concurrent clients for {args.seconds:.0f} s, {args.runs} runs in the store")
    print(f"  requests {total}  ({total / args.seconds:.0f}/s)  errors {errors}")
    print(f"  latency p50 {p50:.1f} ms  p99 {p99:.1f} ms  max {ms[-1]:.1f} ms")
    bms = sorted(x * 1000 for x in base)
    print(f"baseline GET /health, same clients: requests {base_total} ({base_total / args.seconds:.0f}/s) "
          f"errors {base_errors}  p50 {statistics.median(bms):.1f} ms  p99 {bms[min(len(bms) - 1, int(0.99 * len(bms)))]:.1f} ms")
    print(f"  GET /runs/{{id}} throughput = {total / max(base_total, 1):.2f} × /health")


if __name__ == "__main__":
    main()
