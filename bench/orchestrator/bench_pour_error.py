"""Pour error of the autonomous pour in the twin, through the orchestrator's public API only.

Each run is workflow B (change media) with ``--wash-ml`` from the wash bottle and ``--media-ml`` from
the media bottle: camera → vision ``/estimate-volume`` fused with the inventory's belief → planner
``/plan-pour`` → gateway pour → the balance under the flask holder → top-ups, as the orchestrator does
them (``labpour.orchestrator.dosing``; the orchestrator's settings say how many top-ups, 0 for one
open-loop pour). ``--runs`` runs give ``--runs`` doses at each target (the paper: start volumes 100–500 mL,
RMSE 21.4 and 26.2 mL at 30 and 50 mL on the real UR5e, one open-loop pour each). The error is received −
target, where received is what the twin says arrived in the flask over all pours of the dose.

The bottles start full (``--full-ml``, 495 mL) and fall from run to run. Before a run that would start a
bottle below ``--min-start`` + its target, a person replaces both: the twin is reset with new bottles and a
new seed of its per-pour variations, and the orchestrator's inventory is synced to it
(``POST /inventory/sync``), as a person who puts new bottles in enters them. Between replacements the
orchestrator knows the bottles only from its own record (planned pours) and the camera.

``--start-volume camera``: the person who replaces the bottles does not read them; after the sync each new
bottle is entered again with no volume (``PUT /inventory/{name}`` without ``volume_ml``: believed uniform over
its capacity), so the start volume of its first pour comes from the camera alone. ``known`` (the default): the
record holds the twin's true volumes after each replacement. ``--start-volume known,camera`` runs both, one
after the other, with the same seeds and runs, and writes them side by side with the ratio of their RMSEs.
``--gateway-seed`` is the twin's seed (``LABPOUR_GATEWAY_SEED``): the scene its fixed camera sees each container
in (bench, lamp, glass, tint), so another seed measures the camera start in another cell.

Results: var/bench/orchestrator/<label>.jsonl (``<label>-camera.jsonl`` for the camera start; one row per
dose, resumable; ``--fresh`` starts over); the summary, with date, commit, machine, the arguments and the
orchestrator's top-ups setting, goes to bench/results/orchestrator-<label>.md (and .json). The open-loop
baseline beside it: ``LABPOUR_ORCHESTRATOR_POUR_TOP_UPS=0 python -m bench.orchestrator.bench_pour_error --label
pours-open-loop``. Usage: ``python -m bench.orchestrator.bench_pour_error [--runs 20] [--wash-ml 30]
[--media-ml 50] [--start-volume known|camera|known,camera] [--gateway-seed 0] [--label pours] [--fresh]``
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time
from typing import Any

from bench.orchestrator.common import OUT, Lims, append, load, start
from bench.results import arguments, write_json, write_markdown
from labpour.core.provenance import machine
from labpour.core.stack import REPO_ROOT
from labpour.orchestrator.report import doses
from labpour.orchestrator.settings import OrchestratorSettings

BOTTLES = {"add-liquid-wash": "wash_bottle", "add-liquid-media": "media_bottle"}
PAPER_RMSE = {30.0: 21.4, 50.0: 26.2}
START_VOLUMES = ("known", "camera")
START_TEXT = {
    "known": "Start volume known: after each replacement the record holds the new bottles' volumes (`POST /inventory/sync`).",
    "camera": "Start volume from the camera alone: after each replacement the new bottles are entered with no volume "
    "(`PUT /inventory/{name}` without `volume_ml`), so each bottle's first estimate is the camera's.",
}


def pours_of(run: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per add-liquid module of a finished (or stopped) change-media run: the dose over its pours."""
    steps = {s["id"]: s for s in run.get("steps", [])}
    dosed = {d["module"]: d for d in doses(run)}
    rows = []
    for module, bottle in BOTTLES.items():
        estimate = (steps.get(f"{module}.estimate") or {}).get("result") or {}
        plan = (steps.get(f"{module}.plan") or {}).get("result") or {}
        pour = steps.get(f"{module}.pour") or {}
        dose = dosed.get(module)
        row: dict[str, Any] = {
            "bottle": bottle,
            "run_id": run["run_id"],
            "true_start_ml": estimate.get("twin_true_volume_ml"),
            "camera_ml": estimate.get("camera_volume_ml"),
            "camera_sd_ml": estimate.get("camera_sd_ml"),
            "prior_ml": estimate.get("prior_volume_ml"),
            "prior_sd_ml": estimate.get("prior_sd_ml"),
            "fused_ml": estimate.get("volume_ml"),
            "fused_sd_ml": estimate.get("volume_sd_ml"),
            "planned_ml": plan.get("planned_received_ml"),
            "planned_spill_ml": plan.get("planned_spill_ml"),
        }
        if pour.get("status") == "succeeded" and dose is not None and dose["target_ml"] is not None:
            row.update(
                status="poured",
                target_ml=dose["target_ml"],
                received_ml=dose["received_ml"],
                poured_ml=dose["poured_ml"],
                spilled_ml=dose["spilled_ml"],
                pours=dose["pours"],
                weighed_ml=dose["weighed_ml"],
                error_ml=dose["received_ml"] - dose["target_ml"],
            )
        else:
            row.update(status="not poured", reason=run.get("reason") or run["status"])
        rows.append(row)
    return rows


def _rmse(values: list[float]) -> float:
    return math.sqrt(statistics.mean(v * v for v in values)) if values else math.nan


def _f(value: float | None, spec: str = ".1f") -> str:
    return "–" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, spec)


def targets(rows: list[dict[str, Any]]) -> list[float]:
    return sorted({r["target_ml"] for r in rows})


def figures_at(rows: list[dict[str, Any]], target: float) -> dict[str, Any]:
    """The doses at one target: how many, their error, and the start volume's error from the camera and fused."""
    mine = [r for r in rows if r["target_ml"] == target]
    poured = [r for r in mine if r["status"] == "poured"]
    seen = [r for r in mine if r.get("fused_ml") is not None and r.get("true_start_ml") is not None]
    errors = [r["error_ml"] for r in poured]
    starts = [r["true_start_ml"] for r in seen]

    def mean(values: list[float]) -> float | None:
        return statistics.mean(values) if values else None

    def rmse(values: list[float]) -> float | None:
        return _rmse(values) if values else None

    return {
        "doses": len(poured),
        "not_poured": len(mine) - len(poured),
        "pours_per_dose": mean([r.get("pours", 1) for r in poured]),
        "true_start_ml": [min(starts), max(starts)] if starts else None,
        "rmse_ml": rmse(errors),
        "mean_error_ml": mean(errors),
        "max_abs_error_ml": max(map(abs, errors)) if errors else None,
        "mean_spilled_ml": mean([r["spilled_ml"] for r in poured]),
        "camera_start_rmse_ml": rmse([r["camera_ml"] - r["true_start_ml"] for r in seen]),
        "fused_start_rmse_ml": rmse([r["fused_ml"] - r["true_start_ml"] for r in seen]),
        "fused_start_within_2sd": sum(abs(r["fused_ml"] - r["true_start_ml"]) <= 2 * r["fused_sd_ml"] for r in seen),
        "fused_start_seen": len(seen),
        "paper_rmse_ml": PAPER_RMSE.get(target),
        "stopped": {
            reason: sum(r.get("reason") == reason for r in mine)
            for reason in sorted({r["reason"] for r in mine if r["status"] != "poured"})
        },
    }


def summary(rows: list[dict[str, Any]]) -> list[str]:
    lines = [
        "| target mL | doses | not poured | pours per dose | true start mL | RMSE (received − target) mL | "
        "mean error mL | max abs error mL | mean spilled mL | camera start RMSE mL | fused start RMSE mL | "
        "fused start within 2 sd | paper RMSE (real UR5e) mL |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    stopped: list[str] = []
    for target in targets(rows):
        f = figures_at(rows, target)
        start_range = "{:.0f}–{:.0f}".format(*f["true_start_ml"]) if f["true_start_ml"] else "–"
        lines.append(
            f"| {target:g} | {f['doses']} | {f['not_poured']} | {_f(f['pours_per_dose'], '.2f')} | {start_range} | "
            f"{_f(f['rmse_ml'], '.2f')} | {_f(f['mean_error_ml'], '+.2f')} | {_f(f['max_abs_error_ml'], '.2f')} | "
            f"{_f(f['mean_spilled_ml'])} | {_f(f['camera_start_rmse_ml'])} | {_f(f['fused_start_rmse_ml'])} | "
            f"{f['fused_start_within_2sd']} of {f['fused_start_seen']} | {_f(f['paper_rmse_ml'])} |"
        )
        stopped += [f"- {target:g} mL, {count}×: {reason}" for reason, count in f["stopped"].items()]
    if stopped:
        lines += ["", "Runs that stopped before this pour (the run's reason):", *stopped]
    return lines


def measure(args: argparse.Namespace, start_volume: str) -> list[dict[str, Any]]:
    """Run (or resume) the doses of one start-volume mode; return all its rows."""
    label = args.label if start_volume == "known" else f"{args.label}-{start_volume}"
    results = OUT / f"{label}.jsonl"
    if args.fresh:
        results.unlink(missing_ok=True)
    parameters = {"wash_ml": args.wash_ml, "media_ml": args.media_ml}
    done = {r["i"] for r in load(results)}
    todo = [i for i in range(args.runs) if i not in done]
    if todo:
        stack = start(label, gateway_env={"LABPOUR_GATEWAY_SEED": str(args.gateway_seed)})
        lims = Lims(stack)
        need = {"wash_bottle": args.min_start + args.wash_ml, "media_bottle": args.min_start + args.media_ml}

        def new_bottles(replaced: int) -> None:
            lims.reset({"seed": 1000 + replaced, "liquid_ml": dict.fromkeys(need, args.full_ml)})
            if start_volume == "camera":
                unread(lims, list(need))

        try:
            replaced = 0
            new_bottles(replaced)  # a resumed benchmark starts with new bottles too
            for n, i in enumerate(todo, 1):
                objects = lims.gateway.get("/state").json()["objects"]
                if any(objects[b]["liquid_ml"] < low for b, low in need.items()):
                    replaced += 1
                    new_bottles(replaced)
                started = time.monotonic()
                run = lims.run("change-media", parameters)
                if run["status"] != "finishedSuccessfully":  # aborted mid-run: a person clears the cell
                    replaced += 1
                    new_bottles(replaced)
                for row in pours_of(run):
                    row["target_ml"] = row.get(
                        "target_ml", parameters["wash_ml" if row["bottle"] == "wash_bottle" else "media_ml"]
                    )
                    append(results, {"i": i, "wall_s": round(time.monotonic() - started, 3), **row})
                    head = (
                        f"[{start_volume} {n}/{len(todo)}] {row['bottle']} {row['target_ml']:g} mL "
                        f"from {_f(row['true_start_ml'])} mL"
                    )
                    if row["status"] == "poured":
                        print(
                            f"{head} (camera {_f(row['camera_ml'])}, believed {_f(row['prior_ml'])}, fused "
                            f"{_f(row['fused_ml'])} ± {_f(row['fused_sd_ml'])}): first pour planned "
                            f"{row['planned_ml']:.1f}, {row['pours']} pours, weighed {_f(row['weighed_ml'], '.2f')}, "
                            f"received {row['received_ml']:.2f}, error {row['error_ml']:+.2f} mL",
                            flush=True,
                        )
                    else:
                        print(f"{head}: not poured: {row['reason']}", flush=True)
        finally:
            stack.down()
    return load(results)


def unread(lims: Lims, names: list[str]) -> None:
    """Enter the bottles again with no volume, as a person who put them in without reading them."""
    reply = lims.orchestrator.get("/inventory")
    reply.raise_for_status()
    items = {item["name"]: item for item in reply.json()["items"]}
    for name in names:
        entry = {k: items[name][k] for k in ("kind", "container", "location", "contents", "capped")}
        lims.orchestrator.put(f"/inventory/{name}", json={**entry, "note": "new bottle, fill not read"}).raise_for_status()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--wash-ml", type=float, default=30.0)
    parser.add_argument("--media-ml", type=float, default=50.0)
    parser.add_argument("--min-start", type=float, default=100.0)
    parser.add_argument("--full-ml", type=float, default=495.0, help="volume of a new bottle (the planner's pool reaches 499 mL)")
    parser.add_argument(
        "--start-volume",
        default="known",
        help="known (the record holds the new bottles' volumes), camera (entered unread), or both: known,camera",
    )
    parser.add_argument("--gateway-seed", type=int, default=0, help="the twin's seed: the scenes its camera sees the bottles in")
    parser.add_argument("--label", default="pours", help="name of the results files (and of the stack's folder)")
    parser.add_argument("--fresh", action="store_true")
    args = parser.parse_args()
    modes = args.start_volume.split(",")
    if not modes or any(m not in START_VOLUMES for m in modes) or len(set(modes)) != len(modes):
        raise SystemExit(f"--start-volume: one or both of {', '.join(START_VOLUMES)}")
    started_on = machine()
    top_ups = OrchestratorSettings().pour_top_ups  # what the benchmark's orchestrator reads from the same environment
    rows = {mode: measure(args, mode) for mode in modes}
    env = os.environ.get("LABPOUR_ORCHESTRATOR_POUR_TOP_UPS")
    lines = [
        arguments(args),
        f"The orchestrator's top-ups per dose: {top_ups} (`LABPOUR_ORCHESTRATOR_POUR_TOP_UPS`"
        f"{' unset' if env is None else '=' + env}; 0: one open-loop pour to the whole target, still weighed).",
        "",
    ]
    figures: dict[str, Any] = {"arguments": vars(args), "pour_top_ups": top_ups, "start_volume": {}}
    for mode, mine in rows.items():
        if len(modes) > 1:
            lines += [f"## Start volume {mode}", ""]
        lines += [START_TEXT[mode], "", *summary(mine), ""]
        figures["start_volume"][mode] = {f"{t:g}": figures_at(mine, t) for t in targets(mine)}
    if len(modes) > 1:
        first, other = ({t: figures_at(rows[m], t)["rmse_ml"] for t in targets(rows[m])} for m in modes)
        ratios = {t: other[t] / first[t] for t in first if first[t] and other.get(t) is not None}
        lines += [
            f"## RMSE, {modes[1]} start / {modes[0]} start",
            "",
            "| target mL | RMSE " + modes[0] + " mL | RMSE " + modes[1] + " mL | ratio |",
            "|---|---|---|---|",
            *(f"| {t:g} | {first[t]:.2f} | {other[t]:.2f} | {r:.2f} |" for t, r in ratios.items()),
            "",
        ]
        figures["ratio"] = {f"{t:g}": r for t, r in ratios.items()}
    print("\n".join(lines))
    title = "Pour error in the twin (workflow B through the orchestrator: camera and inventory → planner → pour)"
    path = write_markdown(f"orchestrator-{args.label}", title, lines, started_on=started_on)
    write_json(f"orchestrator-{args.label}", figures, started_on=started_on)
    print(f"written to {path.relative_to(REPO_ROOT)} and .json")


if __name__ == "__main__":
    main()
