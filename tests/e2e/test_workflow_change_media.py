"""Workflow B end to end on the live stack (twin at max speed), through public APIs only.

Both liquids are dosed to 30 mL: a first pour aimed below the target, then top-ups weighed on the balance
under the flask holder."""

from __future__ import annotations

from typing import Any

import httpx
import pytest

from labpour.orchestrator.dosing import DosingRule
from labpour.orchestrator.report import doses
from labpour.orchestrator.settings import OrchestratorSettings

from .conftest import Cell
from .test_workflows import assert_each_action_once, assert_pours_recorded, assert_record_matches_truth, poured_from_bottles

PARAMETERS = {"wash_ml": 30.0, "media_ml": 30.0}
# The twin's per-pour variations from a fixed seed (its default, so the session's other tests see the same twin):
# after the reset the same pours, so the same doses, on every run.
SEED = 0
# The rule the stack's orchestrator doses by: its settings, read from the environment the stack inherits.
RULE = DosingRule.from_settings(OrchestratorSettings())
BALANCE_ML = 0.1  # the balance weighs what the twin says arrived to this (asserted for each dose)
POUR_SDS = 3.0  # a pour delivers within this many of its stated sd (the pour step's expected_sd_ml) of its prediction


def test_change_media(cell: Cell) -> None:
    cell.reset(seed=SEED)
    before = cell.truth()["objects"]
    run_id = cell.start("change-media", parameters=PARAMETERS)
    run = cell.wait(run_id, {"finishedSuccessfully", "finishedWithError", "waitingForOperator"})
    assert run["status"] == "finishedSuccessfully", run["reason"]
    assert run["progress_pct"] == 100.0
    pours = [s for s in run["steps"] if s["kind"] == "pour" and s["status"] == "succeeded"]
    assert [p["id"] for p in pours if "top-up" not in p["id"]] == ["add-liquid-wash.pour", "add-liquid-media.pour"]
    truth = cell.truth()["objects"]
    assert_pours_recorded(run)
    assert_record_matches_truth(cell, truth, [run["flask"], "media_bottle", "wash_bottle", "waste"])
    for bottle, poured in poured_from_bottles(run).items():
        # What left each bottle is what the run recorded as poured from it.
        assert truth[bottle]["liquid_ml"] == pytest.approx(before[bottle]["liquid_ml"] - poured, abs=0.5), bottle
    dosed = {d["module"]: d for d in doses(run)}
    for module, param in (("add-liquid-wash", "wash_ml"), ("add-liquid-media", "media_ml")):
        dose = dosed[module]
        target = PARAMETERS[param]
        assert dose["target_ml"] == target
        # The balance weighed what the twin says arrived, to a few hundredths of a mL.
        assert dose["weighed_ml"] == pytest.approx(dose["received_ml"], abs=BALANCE_ML), dose
        assert_dosed_by_the_rule(run, module, target, dose)
    flask = truth[run["flask"]]
    # Spent media and wash went to the waste; the flask holds what the media pours delivered, and the record
    # says so to the balance's precision.
    assert flask["liquid_ml"] == pytest.approx(dosed["add-liquid-media"]["received_ml"], abs=0.5)
    record = {i["name"]: i for i in cell.orchestrator.get("/inventory").json()["items"]}
    assert record[run["flask"]]["volume_ml"] == pytest.approx(flask["liquid_ml"], abs=0.1)
    assert record[run["flask"]]["volume_sd_ml"] < 0.1
    assert flask["capped"] and flask["location"].startswith("incubator_shelf_")
    empties = [s for s in run["steps"] if s["kind"] == "empty"]
    assert len(empties) == 2
    assert truth["waste"]["liquid_ml"] == pytest.approx(
        before["waste"]["liquid_ml"] + sum(e["result"]["received_ml"] for e in empties), abs=0.5
    )
    estimates = [s for s in run["steps"] if s["kind"] == "estimate"]
    assert len(estimates) == 2 and all(e["result"]["volume_ml"] > 0 for e in estimates)
    for estimate in estimates:
        # The camera sharpened the inventory's belief: the fused volume lies between the two, and is surer than either.
        r = estimate["result"]
        low, high = sorted((r["camera_volume_ml"], r["prior_volume_ml"]))
        assert low - 1e-6 <= r["volume_ml"] <= high + 1e-6, r
        assert r["volume_sd_ml"] <= min(r["prior_sd_ml"], r["camera_sd_ml"]) + 1e-6, r
    first_plans = [s for s in run["steps"] if s["kind"] == "plan" and "top-up" not in s["id"]]
    assert [p["result"]["start_volume_ml"] for p in first_plans] == [e["result"]["volume_ml"] for e in estimates]
    # The media bottle's belief after the dose: the fused start less what the plans predicted left it, corrected
    # by what the balance weighed; less sure than the estimate by the plans' sd.
    media_steps = [s for s in run["steps"] if s["id"].startswith("add-liquid-media") and s["status"] == "succeeded"]
    planned_out = sum(s["result"]["expected_poured_ml"] for s in media_steps if s["kind"] == "pour")
    corrections = sum(s["result"].get("correction_ml", 0.0) for s in media_steps if s["kind"] == "weigh")
    media_estimate = estimates[1]["result"]
    assert record["media_bottle"]["volume_ml"] == pytest.approx(media_estimate["volume_ml"] - planned_out - corrections, abs=1e-2)
    assert record["media_bottle"]["volume_sd_ml"] > media_estimate["volume_sd_ml"]
    assert_each_action_once(cell, run)
    # The record of the run's effects: the journal names the run for each inventory change it made.
    changes = cell.orchestrator.get("/inventory/changes", params={"limit": 1000}).json()
    changed = {c["name"] for c in changes if c["source"] == f"run:{run_id}"}
    assert {run["flask"], "media_bottle", "wash_bottle", "waste"} <= changed
    # The plan step keeps the planner's whole answer, its received-volume curve included.
    plan_step = next(s for s in run["steps"] if s["id"] == "add-liquid-media.plan")
    kept = cell.orchestrator.get(f"/runs/{run_id}/steps/{plan_step['index']}/plan").json()
    asked = {k: kept[k] for k in ("container", "receiver", "start_volume_ml", "target_volume_ml")}
    direct = httpx.post(cell.stack.config.url("pour-planner") + "/plan-pour", json=asked, timeout=30.0).json()
    assert kept["stop_angle_deg"] == direct["stop_angle_deg"]
    assert kept.get("received_curve") == direct.get("received_curve")


def assert_dosed_by_the_rule(run: dict[str, Any], module: str, target: float, dose: dict[str, Any]) -> None:
    """Each pour of the dose aimed where the dosing rule says, the dose stopped where the rule stops it, and it
    landed as close to the target as the rule and the last pour's stated uncertainty allow."""

    def succeeded(suffix: str) -> list[dict[str, Any]]:
        """The results of the dose's steps named ``<module>[.top-up-N]<suffix>`` that ran, in order."""
        return [
            s["result"]
            for s in run["steps"]
            if s["id"].startswith(f"{module}.") and s["id"].endswith(suffix) and s["status"] == "succeeded"
        ]

    plans, pours, weighs = succeeded(".plan"), succeeded(".pour"), succeeded(".weigh")
    assert len(plans) == len(pours) == len(weighs) == dose["pours"], dose
    # The first pour aims below the target; each top-up at what the balance says is missing, scaled by the share of
    # its plan the top-up before delivered (the seed makes the pours, so the weighings and aims, the same every run).
    assert plans[0]["target_ml"] == pytest.approx(RULE.first_aim(target)[0], abs=1e-3)
    assert dose["first_planned_ml"] < target
    for top_up, (plan, before) in enumerate(zip(plans[1:], weighs, strict=False), start=1):
        aim, why = RULE.top_up_aim(target, top_up, before["measured_ml"], before["pour_measured_ml"], before["planned_ml"])
        assert aim is not None, (top_up, why)  # a top-up only where the rule asks for one
        assert plan["target_ml"] == pytest.approx(max(aim, 0.1), abs=1e-3), (top_up, why)
    # It stops at the first weighing within the tolerance below the target, or when the top-ups run out.
    last = weighs[-1]
    within = last["deficit_ml"] <= RULE.tolerance_ml
    assert within or dose["pours"] == 1 + RULE.top_ups, last
    # So the dose is off the target by what the last pour delivered beyond (or short of) what was missing before it:
    # within POUR_SDS of its stated sd of its prediction, and, where the rule stopped it, short by at most the tolerance.
    missing = target - (weighs[-2]["measured_ml"] if len(weighs) > 1 else 0.0)
    predicted, sd = pours[-1]["expected_received_ml"], pours[-1]["expected_sd_ml"]
    lowest, highest = predicted - POUR_SDS * sd - missing, predicted + POUR_SDS * sd - missing
    if within:
        lowest = max(lowest, -RULE.tolerance_ml)
    error = dose["received_ml"] - target
    assert lowest - BALANCE_ML <= error <= highest + BALANCE_ML, (dose, pours[-1], missing)
