"""Pour error of the full autonomous pour in the twin: camera → vision ``/estimate-volume`` →
planner ``/plan-pour`` → gateway ``pour``, from the media bottle into a T75 flask, ``--runs`` pours
each at 30 mL and 50 mL targets (the paper: start volumes 100–500 mL, RMSE 21.4 and 26.2 mL on the
real UR5e). The error is received − target: what the twin says arrived in the flask. The flask is
emptied into the waste after each pour; the bottle's start volume falls from pour to pour (the twin's
bottle holds 400 mL after a reset) and the cell is reset when it is below ``--min-start`` + target mL.
A target the planner refuses (422, e.g. beyond what its simulation pool delivers) is recorded as
refused with the planner's reason, and the next run starts from the same volume.

``--start-volume true`` plans from the twin's true bottle volume instead of the camera estimate (a LIMS that
knows the fill volume): the pour error of planner and twin alone, without the vision error.

Results: var/bench/orchestrator/pours[-true].jsonl (resumable, ``--fresh`` starts over) and pours[-true].md.
Usage: ``python -m bench.orchestrator.bench_pour_error [--runs 20] [--targets 30,50] [--start-volume vision|true]
[--fresh]``
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
import uuid
from typing import Any

from bench.orchestrator.common import OUT, append, load, start
from labpour.core.clients import ServiceError, SyncClient
from labpour.core.clients import gateway as gw
from labpour.core.clients import planner as pl
from labpour.core.clients import vision as vision_api
from labpour.core.contracts.gateway import ExecuteRequest, Execution
from labpour.core.contracts.planner import PlanPourRequest
from labpour.core.contracts.vision import CameraIntrinsics, EstimateVolumeRequest

FLASK, BOTTLE, WASTE = "flask_1", "media_bottle", "waste"
BOTTLE_CONTAINER, FLASK_CONTAINER = "Gibco_500mL", "Cell_Flask_160mL"
MIN_CONFIDENCE = 0.5  # the orchestrator's default min_volume_confidence
PAPER_RMSE = {30.0: 21.4, 50.0: 26.2}


class Cell:
    def __init__(self, stack: Any) -> None:
        self.gateway = SyncClient(stack.config.url("robot-gateway"), timeout_s=60.0)
        self.vision = SyncClient(stack.config.url("vision"), timeout_s=60.0)
        self.planner = SyncClient(stack.config.url("pour-planner"), timeout_s=60.0)

    def close(self) -> None:
        for client in (self.gateway, self.vision, self.planner):
            client.close()

    def job(self, job: dict[str, Any]) -> Execution:
        execution = self.gateway.send(gw.execute(ExecuteRequest.model_validate({"job": job}), uuid.uuid4().hex))
        while execution.status not in ("succeeded", "failed", "aborted"):
            time.sleep(0.05)
            execution = self.gateway.send(gw.execution(execution.id))
        if execution.status != "succeeded":
            raise RuntimeError(f"{job['kind']} {execution.status}: {execution.error}")
        return execution

    def move(self, obj: str, src: str, dst: str) -> None:
        self.job({"kind": "pick_place", "object": obj, "from_location": src, "to_location": dst})

    def device(self, device: str, operation: str) -> None:
        self.job({"kind": "device", "device": device, "operation": operation, "args": {}})

    def prepare(self, seed: int) -> None:
        """Reset with a new seed of the twin's per-pour variations (else every cycle from the full bottle would
        repeat the same pours); the flask open and empty in the holder, the media bottle open at the decapper."""
        self.gateway.send(gw.reset(seed))
        self.device("incubator", "open_door")
        self.move(FLASK, "incubator_shelf_1", "decapper")
        self.device("incubator", "close_door")
        self.device("decapper", "open")
        self.move(FLASK, "decapper", "flask_holder")
        self.job({"kind": "empty", "source": FLASK, "receiver": WASTE})
        self.move(BOTTLE, "heater", "decapper")
        self.device("decapper", "open")

    def estimate(self) -> tuple[float | None, float, int]:
        """As the orchestrator's estimate step: a second view when the first is not confident or finds no vessel
        (then the second is estimated alone). (None, 0, views) when neither view finds the bottle."""
        images: list[str] = []
        intrinsics = None
        estimate = None
        for number in (1, 2):
            view = self.gateway.send(gw.camera_view(BOTTLE, view=number))
            images.append(vision_api.encode_image(view.png))
            intrinsics = view.intrinsics or intrinsics
            try:
                estimate = self.vision.send(vision_api.estimate_volume(EstimateVolumeRequest(
                    images_base64=images, vessel=BOTTLE_CONTAINER,
                    intrinsics=CameraIntrinsics(**intrinsics) if intrinsics else None)))
            except ServiceError as exc:
                if exc.status != 422:
                    raise
                images.pop()  # no vessel found in this view
                continue
            if estimate.vessel_found and estimate.vessel_confidence >= MIN_CONFIDENCE:
                break
        if estimate is None:
            return None, 0.0, 2
        return estimate.volume_ml, estimate.vessel_confidence, len(images)

    def pour(self, target_ml: float, plan_from: str = "vision") -> dict[str, Any]:
        true_start = self.bottle_ml()
        estimated, confidence, views = self.estimate()
        row: dict[str, Any] = {"target_ml": target_ml, "true_start_ml": true_start, "estimated_start_ml": estimated,
                               "confidence": confidence, "views": views, "planned_from": plan_from}
        if estimated is None and plan_from != "true":
            # the orchestrator would hand this pour to the operator (waitingForOperator)
            return {**row, "status": "refused", "reason": "no vessel found in either camera view"}
        try:
            plan = self.planner.send(pl.plan_pour(PlanPourRequest(
                container=BOTTLE_CONTAINER, receiver=FLASK_CONTAINER,
                start_volume_ml=true_start if plan_from == "true" else estimated, target_volume_ml=target_ml)))
        except ServiceError as exc:
            if exc.status is None or exc.status >= 500:
                raise
            return {**row, "status": "refused", "reason": f"{exc.status} {exc.problem.get('detail', exc)}"}
        execution = self.job({"kind": "pour", "plan": plan.model_dump(mode="json"), "source": BOTTLE,
                              "receiver": FLASK})
        result = execution.result or {}
        received = result["receiver_after_ml"] - result["receiver_before_ml"]
        poured = result["source_before_ml"] - result["source_after_ml"]
        self.job({"kind": "empty", "source": FLASK, "receiver": WASTE})
        return {**row, "status": "poured", "planned_ml": plan.predicted_received_ml, "received_ml": received,
                "poured_ml": poured, "spilled_ml": poured - received, "error_ml": received - target_ml,
                "simulated_s": execution.simulated_s}

    def bottle_ml(self) -> float:
        return float(self.gateway.send(gw.state())["objects"][BOTTLE]["liquid_ml"])


def _f(value: float | None, spec: str = ".1f") -> str:
    return "–" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, spec)


def summary(rows: list[dict[str, Any]], targets: list[float]) -> str:
    lines = ["| target mL | runs | poured | refused | true start mL | RMSE (received − target) mL | mean error mL | "
             "MAPE % | max abs error mL | mean received mL | mean spilled mL | estimate RMSE mL | "
             "paper RMSE (real UR5e) mL |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    refusals: list[str] = []
    for target in targets:
        mine = [r for r in rows if r["target_ml"] == target]
        if not mine:
            continue
        poured = [r for r in mine if r.get("status", "poured") == "poured"]
        refused = [r for r in mine if r.get("status") == "refused"]
        starts = [r["true_start_ml"] for r in mine]
        seen = [r for r in mine if r["estimated_start_ml"] is not None]
        est = math.sqrt(statistics.mean((r["estimated_start_ml"] - r["true_start_ml"]) ** 2 for r in seen)) \
            if seen else math.nan
        errors = [r["error_ml"] for r in poured]
        rmse = math.sqrt(statistics.mean(e * e for e in errors)) if errors else None
        lines.append(
            f"| {target:g} | {len(mine)} | {len(poured)} | {len(refused)} | {min(starts):.0f}–{max(starts):.0f} | "
            f"{_f(rmse, '.2f')} | {_f(statistics.mean(errors) if errors else None, '+.2f')} | "
            f"{_f(100 * statistics.mean(abs(e) / target for e in errors) if errors else None)} | "
            f"{_f(max(abs(e) for e in errors) if errors else None, '.2f')} | "
            f"{_f(statistics.mean(r['received_ml'] for r in poured) if poured else None)} | "
            f"{_f(statistics.mean(r['spilled_ml'] for r in poured) if poured else None)} | {est:.1f} | "
            f"{_f(PAPER_RMSE.get(target))} |")
        for reason in sorted({r["reason"] for r in refused}):
            count = sum(r["reason"] == reason for r in refused)
            refusals.append(f"- {target:g} mL, {count}×: {reason}")
    if refusals:
        lines += ["", "Refused by the planner:", *refusals]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--targets", default="30,50")
    parser.add_argument("--min-start", type=float, default=100.0)
    parser.add_argument("--start-volume", choices=["vision", "true"], default="vision",
                        help="plan from the camera estimate (the workflow) or the twin's true volume")
    parser.add_argument("--fresh", action="store_true")
    args = parser.parse_args()
    suffix = "" if args.start_volume == "vision" else "-true"
    results = OUT / f"pours{suffix}.jsonl"
    if args.fresh:
        results.unlink(missing_ok=True)
    targets = [float(t) for t in args.targets.split(",")]
    done = load(results)
    todo = [(t, i) for t in targets for i in range(args.runs)
            if not any(r["target_ml"] == t and r["i"] == i for r in done)]
    if todo:
        stack = start("pours")
        cell = Cell(stack)
        try:
            prepared_for = None
            cycles = 0
            for n, (target, i) in enumerate(todo, 1):
                if prepared_for != target or cell.bottle_ml() < args.min_start + target:
                    cell.prepare(seed=1000 * int(target) + cycles)
                    cycles += 1
                    prepared_for = target
                started = time.monotonic()
                row = {"i": i, **cell.pour(target, args.start_volume)}
                row["wall_s"] = round(time.monotonic() - started, 3)
                append(results, row)
                head = (f"[{n}/{len(todo)}] target {target:g} mL from {row['true_start_ml']:.0f} mL "
                        f"(estimated {row['estimated_start_ml'] or math.nan:.0f}): ")
                if row["status"] == "refused":
                    print(head + f"refused: {row['reason']}", flush=True)
                else:
                    print(head + f"planned {row['planned_ml']:.1f}, received {row['received_ml']:.1f} mL, "
                          f"spilled {row['spilled_ml']:.1f} mL, error {row['error_ml']:+.1f} mL", flush=True)
        finally:
            cell.close()
            stack.down()
    table = summary(load(results), targets)
    title = ("camera → vision → planner → pour" if args.start_volume == "vision"
             else "true start volume → planner → pour; the camera estimate is recorded, not used")
    (OUT / f"pours{suffix}.md").write_text(f"# Pour error in the twin ({title})\n\n" + table + "\n")
    print(table)


if __name__ == "__main__":
    main()
