"""SSE subscribers on one running workflow: every event delivered to each, in order, and what the
subscribers cost the orchestrator's CPU.

The whole stack runs on free ports (the twin at max speed). For each subscriber count (default 1,
then 50) one workflow run is started and that many clients follow ``GET /runs/{id}/events`` from
the start until the stream ends with the run. Each client's events are compared with the run's
full list, read afterwards by a fresh stream (from the database). The orchestrator's CPU seconds
(user + system, /proc) from the POST to the last stream's end are reported beside the run with
one subscriber. ``--source DIR`` serves another checkout's orchestrator (e.g. an older commit,
unpacked with ``git archive``) for a before/after. Figures go to bench/results/orchestrator-run-events.md.

Usage: ``python -m bench.orchestrator.bench_run_events [--subscribers 1,50] [--workflow change-media]``
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx

from bench.orchestrator.common import OUT, TERMINAL, Lims, cpu_seconds, source_name
from bench.results import write_markdown
from labpour.core.provenance import machine
from labpour.core.stack import REPO_ROOT
from labpour.orchestrator.demo import demo_stack


@dataclass
class Outcome:
    subscribers: int
    status: str
    events: int
    complete: int  # subscribers that got every event, in order
    cpu_s: float
    wall_s: float
    client_cpu_s: float

    def line(self, baseline_cpu_s: float) -> str:
        return (
            f"| {self.subscribers} | {self.status} | {self.events} | {self.complete} / {self.subscribers} | "
            f"{self.wall_s:.1f} | {self.cpu_s:.2f} | {self.cpu_s / baseline_cpu_s:.2f} | "
            f"{1000 * self.cpu_s / max(self.events, 1):.1f} | {self.client_cpu_s:.2f} |"
        )


async def follow(url: str, run_id: str, subscribers: int, timeout_s: float) -> list[list[tuple[int, str]]]:
    received: list[list[tuple[int, str]]] = [[] for _ in range(subscribers)]
    limits = httpx.Limits(max_connections=subscribers + 2, max_keepalive_connections=subscribers + 2)
    timeout = httpx.Timeout(30.0, read=60.0)
    async with httpx.AsyncClient(base_url=url, limits=limits, timeout=timeout) as client:

        async def one(into: list[tuple[int, str]]) -> None:
            async with client.stream("GET", f"/runs/{run_id}/events") as reply:
                async for line in reply.aiter_lines():
                    if line.startswith("data: "):
                        event = json.loads(line[6:])
                        into.append((event["seq"], event["type"]))

        await asyncio.wait_for(asyncio.gather(*(one(r) for r in received)), timeout_s)
    return received


def one_run(lims: Lims, url: str, pid: int, workflow: str, subscribers: int, timeout_s: float) -> Outcome:
    cpu0, client0, wall0 = cpu_seconds(pid), time.process_time(), time.monotonic()
    reply = lims.orchestrator.post("/runs", json={"workflow": workflow})
    reply.raise_for_status()
    run_id = reply.json()["run_id"]
    received = asyncio.run(follow(url, run_id, subscribers, timeout_s))
    cpu, client_cpu, wall = cpu_seconds(pid) - cpu0, time.process_time() - client0, time.monotonic() - wall0
    run = lims.orchestrator.get(f"/runs/{run_id}").json()
    if run["status"] not in TERMINAL:  # e.g. waiting for an operator: end it, the next run needs the cell
        lims.orchestrator.post(f"/runs/{run_id}/abort", json={"note": "benchmark"})
    with lims.orchestrator.stream("GET", f"/runs/{run_id}/events") as full:
        everything = [
            (e["seq"], e["type"]) for e in (json.loads(line[6:]) for line in full.iter_lines() if line.startswith("data: "))
        ]
    return Outcome(subscribers, run["status"], len(everything), sum(r == everything for r in received), cpu, wall, client_cpu)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--subscribers",
        default="1,50,1",
        help="subscriber counts, one run each, comma-separated (at most 200); the runs with the fewest are the baseline",
    )
    parser.add_argument("--workflow", default="change-media")
    parser.add_argument("--timeout", type=float, default=900.0, help="seconds one run may take")
    parser.add_argument("--source", type=Path, help="serve the orchestrator of this checkout instead")
    parser.add_argument("--source-commit", default="", help="the commit --source was taken from, for the results")
    parser.add_argument("--label", default="orchestrator-run-events", help="name of the results file")
    args = parser.parse_args()
    counts = [int(c) for c in args.subscribers.split(",")]
    if max(counts) > 200:
        raise SystemExit("bounded: at most 200 subscribers")
    started_on = machine()
    stack = demo_stack(OUT / f"{args.label}-stack", "max")
    stack.down()  # a stack a killed run left behind
    if args.source is not None:
        stack.extra_env["orchestrator"] = {"PYTHONPATH": f"{args.source}/libs/core/src:{args.source}/services/orchestrator/src"}
    outcomes = []
    try:
        stack.up()
        lims = Lims(stack)
        pid = stack.running_pid("orchestrator")
        assert pid is not None
        for subscribers in counts:
            lims.reset()
            outcomes.append(one_run(lims, stack.config.url("orchestrator"), pid, args.workflow, subscribers, args.timeout))
            print(f"{subscribers} subscribers: {outcomes[-1]}", flush=True)
    finally:
        stack.down()
    fewest = min(counts)
    baseline = [o.cpu_s for o in outcomes if o.subscribers == fewest]
    baseline_cpu_s = sum(baseline) / len(baseline)
    lines = [
        f"Orchestrator from {source_name(args)}; one `{args.workflow}` run per row, in this order, on the twin "
        "at max speed, every subscriber following its SSE stream from the POST to the run's end. CPU: the "
        "orchestrator process's user + system seconds over that time (it also drives the run, which costs "
        "the most); the clients' CPU is the benchmark process's.",
        "",
        "| subscribers | run | events | got every event in order | wall s | orchestrator CPU s | "
        f"× the runs with {fewest} (mean {baseline_cpu_s:.2f} s) | orchestrator CPU ms per event | "
        "clients' CPU s |",
        "|---|---|---|---|---|---|---|---|---|",
        *(o.line(baseline_cpu_s) for o in outcomes),
        "",
    ]
    text = "\n".join(lines)
    print(text)
    command = "python -m bench.orchestrator.bench_run_events " + " ".join(sys.argv[1:])
    path = write_markdown(
        args.label, "SSE subscribers on one running workflow", lines, started_on=started_on, command=command.strip()
    )
    print(f"written to {path.relative_to(REPO_ROOT)}")


if __name__ == "__main__":
    main()
