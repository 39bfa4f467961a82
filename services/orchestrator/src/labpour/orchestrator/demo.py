"""``python -m labpour.orchestrator.demo`` (``make demo``): the whole cell on the twin.

Starts the four services as processes (free loopback ports, run folder ``var/demo``), runs
workflow B (change media) and then A (analyse growth) through the orchestrator's public API,
prints live progress from the run's Server-Sent Events, writes ``reports/demo/index.html`` with
PNG figures, and stops the stack. With ``--orchestrator-url`` and ``--gateway-url`` it runs the
same workflows against a stack that is already up (the compose file's ``demo`` service).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import httpx

from labpour.core.stack import DEFAULT_CONFIG, REPO_ROOT, Stack, StackConfig, StackError
from labpour.core.testing import free_port
from labpour.orchestrator.report import RunRecord, write_report

UR_PORTS = ("DASHBOARD", "PRIMARY", "SECONDARY", "REALTIME", "RTDE")
TERMINAL = {"finishedSuccessfully", "finishedWithError", "cancelled"}


def demo_stack(run_dir: Path, speed: str) -> Stack:
    base = StackConfig.load(DEFAULT_CONFIG)
    services = {name: dataclasses.replace(spec, port=free_port()) for name, spec in base.services.items()}
    config = dataclasses.replace(base, run_dir=run_dir, services=services)
    gateway_env = {f"LABPOUR_GATEWAY_{p}_PORT": str(free_port()) for p in UR_PORTS}
    gateway_env["LABPOUR_GATEWAY_SPEED_FACTOR"] = speed
    return Stack(config, extra_env={"robot-gateway": gateway_env})


def follow(client: httpx.Client, run_id: str, workflow: str, out: Any = sys.stdout) -> None:
    """Print the run's events as they happen (SSE), until it finishes or waits for an operator."""
    last = 0
    while True:
        try:
            with client.stream(
                "GET", f"/runs/{run_id}/events", headers={"Last-Event-ID": str(last)}, timeout=httpx.Timeout(30.0, read=60.0)
            ) as reply:
                for line in reply.iter_lines():
                    if not line.startswith("data: "):
                        continue
                    event = json.loads(line[6:])
                    last = event["seq"]  # the event's id
                    _print_event(client, run_id, workflow, event, out)
                    if event["type"] == "run.waitingForOperator":
                        return
        except httpx.HTTPError as exc:
            print(f"  (event stream interrupted: {type(exc).__name__}; reconnecting)", file=out)
            time.sleep(0.5)
            continue
        status = client.get(f"/runs/{run_id}").json()["status"]
        if status in TERMINAL or status == "waitingForOperator":
            return


def _print_event(client: httpx.Client, run_id: str, workflow: str, event: dict[str, Any], out: Any) -> None:
    kind, data = event["type"], event["data"]
    if kind in (
        "step.succeeded",
        "step.skipped",
        "step.retry",
        "step.failed",
        "run.started",
        "run.finished",
        "run.waitingForOperator",
    ):
        run = client.get(f"/runs/{run_id}").json()
        head = f"[{workflow:<15} {run['progress_pct']:5.1f}%  robot {run['simulated_robot_s']:7.1f} s]"
        if kind == "step.succeeded":
            summary = data.get("summary", {})
            extra = "  ".join(
                f"{k}={v:.1f}" if isinstance(v, float) else f"{k}={v}"
                for k, v in summary.items()
                if k
                in (
                    "volume_ml",
                    "target_ml",
                    "received_ml",
                    "poured_ml",
                    "confluence_pct",
                    "planned_received_ml",
                    "cell_count",
                    "measured_ml",
                    "deficit_ml",
                )
            )
            eta = run.get("estimated_remaining_s")
            print(f"{head} {data['step']:<40} ok   {extra}" + (f"  (≈{eta:.0f} s left)" if eta else ""), file=out)
        elif kind == "step.skipped":
            print(f"{head} {data['step']:<40} skip {data.get('summary', {}).get('skipped', '')}", file=out)
        elif kind == "run.finished":
            print(f"{head} finished: {data['status']}" + (f" ({data['reason']})" if data.get("reason") else ""), file=out)
        elif kind == "run.started":
            print(f"{head} started on flask {run['flask']}", file=out)
        else:
            print(f"{head} {kind}: {data.get('step', '')} {data.get('reason', '')}", file=out)
        out.flush()


def collect(orchestrator: httpx.Client, gateway: httpx.Client, run: dict[str, Any], wall_s: float) -> RunRecord:
    record = RunRecord(run=run, wall_s=wall_s)
    state = gateway.get("/state")
    if state.status_code == 200:
        flask = state.json().get("objects", {}).get(run["flask"], {})
        record.true_confluence = flask.get("confluence")
    for step in run["steps"]:
        if step.get("execution_id"):
            reply = gateway.get(f"/executions/{step['execution_id']}")
            if reply.status_code == 200:
                record.executions[step["execution_id"]] = reply.json()
        if step["kind"] == "plan" and step["status"] == "succeeded":
            reply = orchestrator.get(f"/runs/{run['run_id']}/steps/{step['index']}/plan")
            if reply.status_code == 200:
                step["result"]["plan"] = reply.json()
        if step["kind"] == "analyze" and step["result"].get("image"):
            reply = orchestrator.get(step["result"]["image"])
            if reply.status_code == 200:
                record.images[step["result"]["image"]] = reply.content
        for view in step["result"].get("views", []) if isinstance(step["result"], dict) else []:
            for path in [view.get("image"), *(view.get("masks") or {}).values()]:
                if path:
                    reply = orchestrator.get(path)
                    if reply.status_code == 200:
                        record.images[path] = reply.content
    return record


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m labpour.orchestrator.demo", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    # Five times real time: change media (about 460 s of robot time, like the paper's) and analyse growth
    # end in about two minutes of wall time; the report gives the robot time at real speed.
    parser.add_argument(
        "--speed", default="5", help="twin speed: a factor of real time (default 5) or 'max' (as fast as the CPU allows)"
    )
    parser.add_argument("--workflows", default="change-media,analyze-growth")
    # The paper's change media pours 30 mL of washing solution and 60 mL of media (the workflow's defaults).
    parser.add_argument(
        "--media-ml", type=float, default=None, help="media to pour in change media (default: the workflow's own, 60 mL)"
    )
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "reports" / "demo")
    parser.add_argument("--run-dir", type=Path, default=REPO_ROOT / "var" / "demo")
    parser.add_argument("--orchestrator-url", help="use a running stack instead of starting one")
    parser.add_argument("--gateway-url", help="the running stack's robot gateway (with --orchestrator-url)")
    args = parser.parse_args(argv)
    if args.orchestrator_url:
        if not args.gateway_url:
            parser.error("--orchestrator-url needs --gateway-url")
        return run_workflows(
            args.orchestrator_url, args.gateway_url, args.workflows.split(","), args.out, args.speed, args.media_ml
        )
    shutil.rmtree(args.run_dir, ignore_errors=True)  # the demo starts from the cell's start conditions
    stack = demo_stack(args.run_dir, args.speed)
    print(f"starting the stack (logs in {args.run_dir}) …", flush=True)
    try:
        stack.up()
    except StackError as exc:
        print(f"the stack did not start: {exc}", file=sys.stderr)
        stack.down()
        return 1
    try:
        return run_workflows(
            stack.config.url("orchestrator"),
            stack.config.url("robot-gateway"),
            args.workflows.split(","),
            args.out,
            args.speed,
            args.media_ml,
        )
    finally:
        stack.down()


def run_workflows(
    orchestrator_url: str, gateway_url: str, workflows: list[str], out_dir: Path, speed: str, media_ml: float | None
) -> int:
    """Run each workflow through the public API, following its events; write the report; 1 if any failed."""
    records: list[RunRecord] = []
    failed = False
    with (
        httpx.Client(base_url=orchestrator_url, timeout=30.0) as orchestrator,
        httpx.Client(base_url=gateway_url, timeout=30.0) as gateway,
    ):
        for workflow in workflows:
            started = time.monotonic()
            parameters = {"media_ml": media_ml} if media_ml is not None and workflow in ("change-media", "passage") else {}
            if parameters:
                print(f"{workflow}: pouring {media_ml:g} mL of media (the workflow's default is 60 mL)", flush=True)
            reply = orchestrator.post(
                "/runs",
                json={"workflow": workflow, "parameters": parameters},
                headers={"Idempotency-Key": f"demo-{workflow}-{time.time_ns()}"},
            )
            if reply.status_code != 202:
                print(f"{workflow}: POST /runs → {reply.status_code} {reply.text}", file=sys.stderr)
                failed = True
                break
            run_id = reply.json()["run_id"]
            print(f"\n== {workflow}: run {run_id}", flush=True)
            follow(orchestrator, run_id, workflow)
            run = orchestrator.get(f"/runs/{run_id}").json()
            records.append(collect(orchestrator, gateway, run, time.monotonic() - started))
            if run["status"] != "finishedSuccessfully":
                print(f"{workflow} ended {run['status']}: {run.get('reason')}", file=sys.stderr)
                failed = True
                # As an operator would: abort the run, put the cell back to its start conditions, go on.
                if run["status"] == "waitingForOperator":
                    orchestrator.post(f"/runs/{run_id}/abort", json={"note": "demo: reset the cell and go on"})
                gateway.post("/reset")
                orchestrator.post("/inventory/sync")
                print("the cell was reset to its start conditions", file=sys.stderr)
        if records:
            index = write_report(records, out_dir, speed)
            print(f"\nreport: {index}")
            for record in records:
                print(
                    f"  {record.run['workflow']:<15} {record.run['status']:<22} wall {record.wall_s:6.1f} s   "
                    f"simulated robot time {record.run['simulated_robot_s']:7.1f} s"
                )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
