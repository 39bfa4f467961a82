"""Workflow B end to end on the live stack (twin at max speed), through public APIs only.

The media pour asks for 30 mL: a volume the planner's shipped simulation pool covers from the media
bottle (Gibco_500mL); the workflow's default (60 mL, the paper's) is beyond it today."""

from __future__ import annotations

import httpx
import pytest

from .conftest import Cell
from .test_workflows import assert_each_action_once, assert_pours_recorded, assert_record_matches_truth

PARAMETERS = {"wash_ml": 30.0, "media_ml": 30.0}


def test_change_media(cell: Cell) -> None:
    before = cell.truth()["objects"]
    run_id = cell.start("change-media", parameters=PARAMETERS)
    run = cell.wait(run_id, {"finishedSuccessfully", "finishedWithError", "waitingForOperator"})
    assert run["status"] == "finishedSuccessfully", run["reason"]
    assert run["progress_pct"] == 100.0
    pours = [s for s in run["steps"] if s["kind"] == "pour"]
    assert [p["id"] for p in pours] == ["add-liquid-wash.pour", "add-liquid-media.pour"]
    assert [p["result"]["target_ml"] for p in pours] == [PARAMETERS["wash_ml"], PARAMETERS["media_ml"]]
    truth = cell.truth()["objects"]
    assert_pours_recorded(run)
    assert_record_matches_truth(cell, truth, [run["flask"], "media_bottle", "wash_bottle", "waste"])
    for pour, bottle in zip(pours, ("wash_bottle", "media_bottle"), strict=True):
        # What left each bottle is what the run recorded as poured from it.
        assert truth[bottle]["liquid_ml"] == pytest.approx(before[bottle]["liquid_ml"] - pour["result"]["poured_ml"],
                                                           abs=0.5), bottle
    flask = truth[run["flask"]]
    # Spent media and wash went to the waste; the flask holds what the last pour delivered.
    assert flask["liquid_ml"] == pytest.approx(pours[1]["result"]["received_ml"], abs=0.5)
    assert flask["capped"] and flask["location"].startswith("incubator_shelf_")
    empties = [s for s in run["steps"] if s["kind"] == "empty"]
    assert len(empties) == 2
    assert truth["waste"]["liquid_ml"] == pytest.approx(
        before["waste"]["liquid_ml"] + sum(e["result"]["received_ml"] for e in empties), abs=0.5)
    estimates = [s for s in run["steps"] if s["kind"] == "estimate"]
    assert len(estimates) == 2 and all(e["result"]["volume_ml"] > 0 for e in estimates)
    for estimate in estimates:
        # The camera sharpened the inventory's belief: the fused volume lies between the two, and is surer than either.
        r = estimate["result"]
        low, high = sorted((r["camera_volume_ml"], r["prior_volume_ml"]))
        assert low - 1e-6 <= r["volume_ml"] <= high + 1e-6, r
        assert r["volume_sd_ml"] <= min(r["prior_sd_ml"], r["camera_sd_ml"]) + 1e-6, r
    plans = [s for s in run["steps"] if s["kind"] == "plan"]
    assert [p["result"]["start_volume_ml"] for p in plans] == [e["result"]["volume_ml"] for e in estimates]
    record = {i["name"]: i for i in cell.orchestrator.get("/inventory").json()["items"]}
    # The media bottle's belief after the pour: the fused start less the plan's predicted pour, less sure by its sd.
    media_estimate, media_pour = estimates[1]["result"], pours[1]["result"]
    assert record["media_bottle"]["volume_ml"] == pytest.approx(
        media_estimate["volume_ml"] - media_pour["expected_poured_ml"], abs=1e-2)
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
