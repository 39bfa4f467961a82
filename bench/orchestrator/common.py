"""Shared by the orchestrator benchmarks: a stack on free ports, the cell reset, resumable rows (the results
files are ``bench.results``'s)."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path
from typing import Any

import httpx

from labpour.core.stack import REPO_ROOT, Stack
from labpour.orchestrator.demo import demo_stack

OUT = REPO_ROOT / "var" / "bench" / "orchestrator"
TERMINAL = {"finishedSuccessfully", "finishedWithError", "cancelled"}


def _exit_on_sigterm(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)  # so that the caller's ``finally: stack.down()`` runs


def start(name: str, speed: str = "max", gateway_env: dict[str, str] | None = None) -> Stack:
    """The benchmark's own stack on fresh free ports (``gateway_env``: settings of the gateway beside the
    demo's). Services left by a benchmark that was killed (their pid files are still there) are stopped
    first: they listen on the old run's ports, and "already running" would otherwise leave this run waiting
    on ports nobody serves."""
    stack = demo_stack(OUT / f"{name}-stack", speed)
    stack.extra_env["robot-gateway"].update(gateway_env or {})
    stack.down()
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    stack.up()
    return stack


class Lims:
    def __init__(self, stack: Stack) -> None:
        self.orchestrator = httpx.Client(base_url=stack.config.url("orchestrator"), timeout=30.0)
        self.gateway = httpx.Client(base_url=stack.config.url("robot-gateway"), timeout=30.0)

    def reset(self, overrides: dict[str, Any] | None = None) -> None:
        reply = self.gateway.post("/reset", json=overrides) if overrides else self.gateway.post("/reset")
        reply.raise_for_status()
        self.orchestrator.post("/inventory/sync").raise_for_status()

    def run(self, workflow: str, parameters: dict[str, Any] | None = None, timeout_s: float = 1800) -> dict[str, Any]:
        reply = self.orchestrator.post("/runs", json={"workflow": workflow, "parameters": parameters or {}})
        reply.raise_for_status()
        run_id = reply.json()["run_id"]
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            run = self.orchestrator.get(f"/runs/{run_id}").json()
            if run["status"] in TERMINAL:
                return dict(run)
            if run["status"] == "waitingForOperator":
                # Counted as not completed; abort so the next run gets the cell.
                self.orchestrator.post(f"/runs/{run_id}/abort", json={"note": "benchmark"})
                return dict(run)
            time.sleep(0.1)
        return {"run_id": run_id, "status": "timeout", "reason": f"not finished in {timeout_s} s"}


def load(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def append(path: Path, row: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        f.write(json.dumps(row) + "\n")


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def source_name(args: Any) -> str:
    """Where a benchmark's orchestrator came from: this checkout, or ``--source`` (``--source-commit``)."""
    if args.source is None:
        return "this checkout"
    return f"{args.source}" + (f" (commit {args.source_commit})" if args.source_commit else "")
