"""Plan latency over HTTP, ``surface`` (the default) against ``lookup`` side by side, and the planner's start-up.

    python -m bench.planner.bench_plan_latency [--n 200] [--pool DIR] [--startups 3] [--label NAME]

The planner runs as its own process (``python -m labpour.planner``, as deployed), started ``--startups`` times:
each start is timed from the spawn to the first ``GET /ready`` that answers 200 (imports, pool, surfaces and
caches), and, in a separate fresh interpreter, the planner's build alone (``Planner(Pool.load(...))``). The last
server then answers ``--n`` random requests per plannable pair, each planned by both methods one after the other,
so that whatever else the machine does hits both alike; the lookup (a scan of the pool's rows, no model) is the
baseline. Besides each request's wall time, the server's CPU time during it (its event loop's thread, where a plan
runs, from ``/proc/PID/schedstat``; none where that is missing): on a shared machine the wall time grows with the
load, the CPU time much less. Results: ``bench/results/planner_plan_latency[_LABEL].json`` and ``.md``, with date,
commit and machine.
"""

from __future__ import annotations

import argparse
import os
import random
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

import labpour.planner
from bench.results import write_json, write_markdown
from labpour.core.provenance import commit, date, machine, machine_facts
from labpour.core.stack import REPO_ROOT
from labpour.core.testing import free_port
from labpour.planner.pool import shipped_pool_dir

READY_TIMEOUT_S = 120.0
WARM_UP = 5  # requests per pair and method before timing (first use of a pair's caches)
BUILD_SNIPPET = """
import sys, time
t0 = time.perf_counter()
from labpour.planner.planner import Planner
from labpour.planner.pool import Pool
t1 = time.perf_counter()
Planner(Pool.load(__import__("pathlib").Path(sys.argv[1])))
print(t1 - t0, time.perf_counter() - t1)
"""


def cpu_ns(pid: int) -> int | None:
    """CPU time (ns) the main thread of process ``pid`` has run, or None where the kernel does not say."""
    try:
        return int(Path(f"/proc/{pid}/schedstat").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def percentile(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q / 100 * (len(s) - 1))))]


def planner_build_s(pool: Path) -> tuple[float, float]:
    """(import, build) seconds of the planner in a fresh interpreter."""
    out = subprocess.run(
        [sys.executable, "-c", BUILD_SNIPPET, str(pool)],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )
    imports, build = (float(v) for v in out.stdout.split())
    return imports, build


class PlannerProcess:
    """``python -m labpour.planner`` on a free port; ``ready_s``: spawn to the first 200 from ``/ready``."""

    def __init__(self, pool: Path, state: Path) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        env = {
            **os.environ,
            "PYTHONPATH": os.pathsep.join(sys.path),
            "LABPOUR_PLANNER_PORT": str(self.port),
            "LABPOUR_PLANNER_POOL_DIR": str(pool),
            "LABPOUR_PLANNER_STATE_DIR": str(state),
            "LABPOUR_PLANNER_LOG_LEVEL": "WARNING",
        }
        t0 = time.perf_counter()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "labpour.planner"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        deadline = t0 + READY_TIMEOUT_S
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the planner exited with {self.proc.returncode} before it was ready")
            try:
                if httpx.get(f"{self.url}/ready", timeout=1.0).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.perf_counter() > deadline:
                self.stop()
                raise RuntimeError(f"the planner was not ready in {READY_TIMEOUT_S} s")
            time.sleep(0.005)  # polling the condition, not waiting for a guess
        self.ready_s = time.perf_counter() - t0

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def latencies(url: str, n: int, seed: int, pid: int) -> list[dict[str, Any]]:
    rng = random.Random(seed)
    rows = []
    with httpx.Client(base_url=url, timeout=60) as client:
        pairs = [(c["name"], r) for c in client.get("/containers").json()["containers"] for r in c["receivers"]]
        for name, r in pairs:
            lo, hi = r["start_volume_ml"]["low"], r["start_volume_ml"]["high"]
            bodies = []
            for _ in range(n + WARM_UP):
                start = rng.uniform(lo, hi)
                bodies.append(
                    {
                        "container": name,
                        "receiver": r["receiver"],
                        "start_volume_ml": start,
                        "target_volume_ml": rng.uniform(0.05, 0.5) * start,
                    }
                )
            times: dict[str, list[float]] = {"surface": [], "lookup": []}
            cpu: dict[str, list[float]] = {"surface": [], "lookup": []}
            planned = {"surface": 0, "lookup": 0}
            for i, body in enumerate(bodies):
                for method in ("surface", "lookup"):
                    # the default method is the surface: its requests name no method, as a client's do
                    payload = body if method == "surface" else {**body, "method": "lookup"}
                    c0, t0 = cpu_ns(pid), time.perf_counter()
                    resp = client.post("/plan-pour", json=payload)
                    dt, c1 = (time.perf_counter() - t0) * 1000, cpu_ns(pid)
                    if resp.status_code not in (200, 422):
                        raise RuntimeError(f"{resp.status_code}: {resp.text[:300]}")
                    if i >= WARM_UP:
                        times[method].append(dt)
                        if c0 is not None and c1 is not None:
                            cpu[method].append((c1 - c0) / 1e6)
                        planned[method] += resp.status_code == 200
            for method, t in times.items():
                rows.append(
                    {
                        "pair": f"{name} → {r['receiver']}",
                        "method": method,
                        "requests": len(t),
                        "planned": planned[method],
                        "p50_ms": round(percentile(t, 50), 3),
                        "p99_ms": round(percentile(t, 99), 3),
                        "mean_ms": round(statistics.fmean(t), 3),
                        "server_cpu_ms_mean": round(statistics.fmean(cpu[method]), 3) if cpu[method] else None,
                    }
                )
    return rows


def markdown(result: dict[str, Any]) -> tuple[str, list[str]]:
    """The Markdown result's title and lines (below the date, commit and machine ``bench.results`` writes)."""
    s = result["startup"]
    title = f"Plan latency over HTTP and planner start-up{' (' + result['label'] + ')' if result['label'] else ''}"
    lines = [
        *([f"- note: {result['note']}"] if result["note"] else []),
        f"- planner code: `{result['planner_source']}`",
        f"- pool: {result['pool_hash']}; {result['n']} random requests per pair (targets 5-50 % of the start), "
        "each planned by both methods one after the other; lookup is the baseline",
        "",
        "| pair | method | p50 ms | p99 ms | mean ms | planned | p50 / lookup's | server CPU ms (mean) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    base = {r["pair"]: r["p50_ms"] for r in result["latency"] if r["method"] == "lookup"}
    for r in result["latency"]:
        lines.append(
            f"| {r['pair']} | {r['method']} | {r['p50_ms']:.2f} | {r['p99_ms']:.2f} | {r['mean_ms']:.2f} | "
            f"{r['planned']}/{r['requests']} | {r['p50_ms'] / base[r['pair']]:.2f} | {_cpu(r.get('server_cpu_ms_mean'))} |"
        )
    lines += [
        "",
        "Start-up (median of the starts; each value in brackets):",
        "",
        f"- spawn to the first 200 from `/ready`: {s['ready_s_median']:.2f} s {s['ready_s']}",
        f"- planner build alone, fresh interpreter: {s['build_s_median']:.3f} s {s['build_s']} "
        f"(after {s['import_s_median']:.2f} s of imports)",
        "",
    ]
    return title, lines


def _cpu(value: float | None) -> str:
    return "–" if value is None else f"{value:.2f}"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--pool", type=Path, default=None)
    ap.add_argument("--startups", type=int, default=3)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--label", default="", help="suffix of the results files, e.g. a baseline's name")
    ap.add_argument("--note", default="", help="what the run measured, in the results (e.g. which planner code)")
    args = ap.parse_args()
    pool = (args.pool or shipped_pool_dir()).resolve()
    started_on = machine()
    result: dict[str, Any] = {
        "label": args.label,
        "date": date(),
        "commit": commit(REPO_ROOT),
        "machine": machine_facts(),
        "n": args.n,
        "note": args.note,
        "planner_source": str(Path(labpour.planner.__file__).parent),
    }
    builds = [planner_build_s(pool) for _ in range(args.startups)]
    ready = []
    with tempfile.TemporaryDirectory() as state:
        for k in range(args.startups):
            server = PlannerProcess(pool, Path(state) / str(k))
            ready.append(round(server.ready_s, 3))
            if k < args.startups - 1:
                server.stop()
        try:
            result["pool_hash"] = httpx.get(f"{server.url}/pool").json()["pool_hash"]
            result["latency"] = latencies(server.url, args.n, args.seed, server.proc.pid)
        finally:
            server.stop()
    result["startup"] = {
        "ready_s": ready,
        "ready_s_median": statistics.median(ready),
        "build_s": [round(b, 3) for _, b in builds],
        "build_s_median": statistics.median(b for _, b in builds),
        "import_s_median": statistics.median(i for i, _ in builds),
    }
    result["load_average_end"] = machine_facts()["load_average"]
    name = f"planner_plan_latency{'_' + args.label if args.label else ''}"
    title, lines = markdown(result)
    print("\n".join(lines))
    path = write_markdown(name, title, lines, started_on=started_on)
    write_json(name, result, started_on=started_on)
    print(f"written: {path.with_suffix('.json')}, {path}")


if __name__ == "__main__":
    main()
