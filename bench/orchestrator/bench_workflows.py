"""Workflows A, B, C on the twin in ``max`` mode: wall time, simulated robot time at real speeds,
completion rate. Resumable: results go line by line to var/bench/orchestrator/workflows.jsonl
(``--fresh`` starts over); the summary, with date, commit, machine and arguments, is written to
bench/results/orchestrator-workflows.md (and .json).

B and C pour ``--media-ml`` of media (default 30 mL, to keep runs short; the workflows' own default is 60 mL,
which the demo pours) and ``--wash-ml``.

Usage: ``python -m bench.orchestrator.bench_workflows [--runs 20] [--workflows a,b,c] [--media-ml 30] [--fresh]``
The paper on the real UR5e: A 78.3 s (100 %), B 461.4 s (100 %), C 841.2 s (90 %).
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

from bench.orchestrator.common import OUT, Lims, append, load, start
from bench.results import arguments, write_json, write_markdown
from labpour.core.provenance import machine
from labpour.core.stack import REPO_ROOT
from labpour.orchestrator.report import PAPER_WORKFLOW_S

ALIASES = {"a": "analyze-growth", "b": "change-media", "c": "passage"}
PAPER_COMPLETION = {"analyze-growth": 100, "change-media": 100, "passage": 90}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--workflows", default="a,b,c")
    parser.add_argument("--media-ml", type=float, default=30.0, help="media poured in B and C (workflow default 60)")
    parser.add_argument("--wash-ml", type=float, default=30.0, help="washing solution poured in B and C")
    parser.add_argument("--fresh", action="store_true")
    args = parser.parse_args()
    started_on = machine()
    pours = {"media_ml": args.media_ml, "wash_ml": args.wash_ml}
    results = OUT / "workflows.jsonl"
    if args.fresh:
        results.unlink(missing_ok=True)
    workflows = [ALIASES.get(w, w) for w in args.workflows.split(",")]
    done = load(results)
    todo = [(w, i) for w in workflows for i in range(args.runs) if not any(r["workflow"] == w and r["i"] == i for r in done)]
    if todo:
        stack = start("workflows")
        try:
            lims = Lims(stack)
            for n, (workflow, i) in enumerate(todo, 1):
                lims.reset()
                started = time.monotonic()
                parameters = pours if workflow in ("change-media", "passage") else {}
                run = lims.run(workflow, parameters)
                row = {
                    "workflow": workflow,
                    "i": i,
                    "status": run["status"],
                    "wall_s": time.monotonic() - started,
                    "simulated_s": run.get("simulated_robot_s"),
                    "reason": run.get("reason"),
                    "run_id": run["run_id"],
                    "parameters": parameters,
                    "stopped_at": run.get("current_step") if run["status"] != "finishedSuccessfully" else None,
                }
                append(results, row)
                print(
                    f"[{n}/{len(todo)}] {workflow} #{i}: {row['status']}  wall {row['wall_s']:.1f} s  "
                    f"robot {row['simulated_s'] or 0:.1f} s  {row['reason'] or ''}",
                    flush=True,
                )
        finally:
            stack.down()
    rows = load(results)
    figures: dict[str, Any] = {"arguments": vars(args), "workflows": {}}
    lines = [
        arguments(args),
        f"{len(rows)} runs in var/bench/orchestrator/workflows.jsonl; wall time in `max` mode on this machine, "
        "simulated robot time at real speeds.",
        "",
        "| workflow | parameters | runs | completed | wall s (max mode), mean / min / max | "
        "simulated robot s, mean ± sd | paper s | paper completion |",
        "|---|---|---|---|---|---|---|---|",
    ]
    failures: list[str] = []
    for workflow in workflows:
        mine = [r for r in rows if r["workflow"] == workflow]
        ok = [r for r in mine if r["status"] == "finishedSuccessfully"]
        if not mine:
            continue
        sims = [r["simulated_s"] for r in ok]
        walls = [r["wall_s"] for r in ok]
        sd = statistics.stdev(sims) if len(sims) > 1 else 0.0
        used = sorted(
            {", ".join(f"{k}={v:g}" for k, v in sorted((r.get("parameters") or {}).items())) or "defaults" for r in mine}
        )
        wall = f"{statistics.mean(walls):.1f} / {min(walls):.1f} / {max(walls):.1f}" if walls else "–"
        sim = f"{statistics.mean(sims):.1f} ± {sd:.1f}" if sims else "–"
        lines.append(
            f"| {workflow} | {'; '.join(used)} | {len(mine)} | {len(ok)} ({100 * len(ok) / len(mine):.0f} %) | "
            f"{wall} | {sim} | {PAPER_WORKFLOW_S[workflow]} | {PAPER_COMPLETION[workflow]} % |"
        )
        figures["workflows"][workflow] = {
            "parameters": used,
            "runs": len(mine),
            "completed": len(ok),
            "wall_s": {"mean": statistics.mean(walls), "min": min(walls), "max": max(walls)} if walls else None,
            "simulated_s": {"mean": statistics.mean(sims), "sd": sd} if sims else None,
            "paper_s": PAPER_WORKFLOW_S[workflow],
            "paper_completion_percent": PAPER_COMPLETION[workflow],
        }
        for r in mine:
            if r["status"] != "finishedSuccessfully":
                where = f" at {r['stopped_at']}" if r.get("stopped_at") else ""
                failures.append(f"- {workflow} #{r['i']}: {r['status']}{where} after {r['wall_s']:.1f} s: {r['reason']}")
    if failures:
        lines += ["", "Not completed:", *failures]
    print("\n".join(lines))
    path = write_markdown("orchestrator-workflows", "Workflows on the twin (max mode)", lines, started_on=started_on)
    write_json("orchestrator-workflows", figures, started_on=started_on)
    print(f"written to {path.relative_to(REPO_ROOT)} and .json")


if __name__ == "__main__":
    main()
