"""``GET /runs/{id}`` inside the orchestrator's process: microseconds per request through its ASGI app, no server.

The app is called directly (the scope uvicorn would pass, a receive and a send that do nothing), so what is timed is
the application's own work per request: for a conditional GET with the current tag (304) and for the cached full
view (200), 53-step change-media runs, engine off. Over HTTP the server's own cost is added to both and this
machine's throughput varies by up to 2 × from minute to minute; in process the same code times within a few per
cent. ``--baseline DIR`` measures another checkout (e.g. ``git archive <commit> | tar -x -C DIR``) in the same
run: each round starts a fresh interpreter per checkout, in turn, so drift of the machine falls on both alike.
Figures go to bench/results/orchestrator-run-view-asgi.md.

Usage: ``python -m bench.orchestrator.bench_run_view_asgi [--requests 20000] [--rounds 5] [--baseline DIR]``
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from bench.results import write_markdown
from labpour.core.provenance import machine
from tests.orchestrator.conftest import FLASK

ROOT = Path(__file__).resolve().parents[2]


def worker(requests: int) -> dict[str, float]:
    """Microseconds per request of this interpreter's orchestrator: conditional (304) and full (200)."""
    import asyncio
    import time

    from fastapi.testclient import TestClient

    from labpour.orchestrator.app import create_app
    from labpour.orchestrator.settings import OrchestratorSettings

    app = create_app(OrchestratorSettings())
    with TestClient(app) as client:
        client.put("/inventory/flask_1", json=FLASK).raise_for_status()
        run_id = client.post("/runs", json={"workflow": "change-media"}).json()["run_id"]
        etag = client.get(f"/runs/{run_id}").headers["etag"]
        path = f"/runs/{run_id}"

        def scope(conditional: bool) -> dict[str, object]:
            headers = [(b"host", b"127.0.0.1")] + ([(b"if-none-match", etag.encode())] if conditional else [])
            return {
                "type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "GET", "scheme": "http",
                "path": path, "raw_path": path.encode(), "root_path": "", "query_string": b"", "headers": headers,
                "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 2),
            }  # fmt: skip

        statuses: list[int] = []

        async def receive() -> dict[str, object]:
            return {"type": "http.request", "body": b"", "more_body": False}

        async def send(message: dict[str, object]) -> None:
            if message["type"] == "http.response.start":
                statuses.append(int(message["status"]))  # type: ignore[call-overload]

        async def loop(conditional: bool, n: int) -> float:
            started = time.perf_counter()
            for _ in range(n):
                await app(scope(conditional), receive, send)
            return time.perf_counter() - started

        result = {}
        for name, conditional in (("304", True), ("200", False)):
            asyncio.run(loop(conditional, requests // 10))  # warm-up
            statuses.clear()
            seconds = asyncio.run(loop(conditional, requests))
            expected = 304 if conditional else 200
            if set(statuses) != {expected}:
                raise SystemExit(f"expected only {expected}, got {sorted(set(statuses))}")
            result[name] = seconds / requests * 1e6
        return result


def run_worker(source: Path | None, requests: int) -> dict[str, float]:
    env = dict(os.environ, LABPOUR_ORCHESTRATOR_ENGINE="false", LABPOUR_ORCHESTRATOR_LOG_LEVEL="WARNING")
    if source is not None:
        parts = ("libs/core/src", "services/orchestrator/src")
        env["PYTHONPATH"] = os.pathsep.join([*(str(source / p) for p in parts), str(ROOT)])
    with tempfile.TemporaryDirectory() as state:
        env["LABPOUR_ORCHESTRATOR_STATE_DIR"] = state
        out = subprocess.run(
            [sys.executable, "-m", "bench.orchestrator.bench_run_view_asgi", "--worker", "--requests", str(requests)],
            env=env,
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    return dict(json.loads(out.strip().splitlines()[-1]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--requests", type=int, default=20000, help="requests per kind and round (at most 200000)")
    parser.add_argument("--rounds", type=int, default=5, help="fresh interpreters per checkout (at most 20)")
    parser.add_argument("--baseline", type=Path, help="another checkout, measured in turn with this one")
    parser.add_argument("--baseline-commit", default="", help="the commit --baseline was taken from")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args.requests)))
        return
    if args.requests > 200_000 or args.rounds > 20:
        raise SystemExit("bounded: at most 200000 requests and 20 rounds")
    started_on = machine()
    codes: dict[str, Path | None] = {"this checkout": None}
    if args.baseline is not None:
        codes[f"baseline {args.baseline_commit or args.baseline}"] = args.baseline
    samples: dict[str, list[dict[str, float]]] = {name: [] for name in codes}
    for round_ in range(args.rounds):
        for name, source in codes.items():
            samples[name].append(run_worker(source, args.requests))
            print(f"round {round_ + 1}/{args.rounds} {name}: {samples[name][-1]}", flush=True)
    lines = [
        f"{args.requests} requests per kind and round, {args.rounds} rounds (a fresh interpreter per checkout and "
        "round, the checkouts in turn); the app called in process, no server. Median over the rounds, range in brackets.",
        "",
        "| code | 304 µs | 200 (cached view) µs | 200 / 304 |",
        "|---|---|---|---|",
    ]
    for name, rows in samples.items():
        cond, full = ([r[k] for r in rows] for k in ("304", "200"))
        lines.append(
            f"| {name} | {statistics.median(cond):.1f} [{min(cond):.1f}–{max(cond):.1f}] | "
            f"{statistics.median(full):.1f} [{min(full):.1f}–{max(full):.1f}] | "
            f"{statistics.median(full) / statistics.median(cond):.2f} |"
        )
    print("\n".join(lines))
    command = "python -m bench.orchestrator.bench_run_view_asgi " + " ".join(sys.argv[1:])
    path = write_markdown(
        "orchestrator-run-view-asgi", "GET /runs/{id} in process", lines, started_on=started_on, command=command.strip()
    )
    print(f"written to {path.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
