"""Contract of the pour planner over HTTP: plans, the listing endpoints, and every bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from labpour.core.containers import CONTAINERS, get_container
from labpour.core.contracts.planner import PlanPourResponse, PourTrajectory

PROBLEM = "application/problem+json"


def mid(r: dict) -> float:
    return 0.5 * (r["low"] + r["high"])


def plan_body(cov: dict, **over) -> dict:
    start = round(mid(cov["start_volume_ml"]), 1)
    body = {
        "container": cov["container"],
        "receiver": cov["receiver"],
        "start_volume_ml": start,
        "target_volume_ml": round(0.15 * start, 1),
    }
    body.update(over)
    return body


def assert_problem(resp, field: str) -> dict:
    assert resp.status_code == 422, resp.text
    assert resp.headers["content-type"].startswith(PROBLEM)
    body = resp.json()
    assert body["status"] == 422
    assert any(e["field"] == field for e in body["errors"]), body
    return body


def test_containers_lists_the_catalogue_and_the_covered_ranges(client):
    body = client.get("/containers").json()
    names = [c["name"] for c in body["containers"]]
    assert names == list(CONTAINERS)
    assert body["default_receiver"] == "Cell_Flask_160mL"
    plannable = [c for c in body["containers"] if c["plannable"]]
    assert plannable
    for c in plannable:
        assert c["capacity_ml"] == pytest.approx(get_container(c["name"]).capacity_ml, abs=0.01)
        for pair in c["receivers"]:
            assert pair["pours"] >= 6
            for key in ("start_volume_ml", "stop_angle_deg", "hold_s"):
                assert pair[key]["low"] <= pair[key]["high"]
            assert pair["start_volume_ml"]["high"] <= c["capacity_ml"]
            assert 0 <= pair["received_ml"]["low"] <= pair["received_ml"]["high"] < pair["start_volume_ml"]["high"]


def test_pool_summary_matches_containers(client):
    pool = client.get("/pool").json()
    assert pool["pours"] == sum(p["pours"] for p in pool["pairs"]) and pool["pours"] > 0
    assert pool["engine"].startswith("pysplishsplash")
    listed = {
        (c["name"], r["receiver"]): r["pours"] for c in client.get("/containers").json()["containers"] for r in c["receivers"]
    }
    assert listed == {(p["container"], p["receiver"]): p["pours"] for p in pool["pairs"] if p["pours"] >= 6}


@pytest.mark.parametrize("method", ["surface", "lookup"])
def test_plan_inside_the_pool(client, coverage, method):
    body = plan_body(coverage, method=method)
    resp = client.post("/plan-pour", json=body)
    assert resp.status_code == 200, resp.text
    plan = resp.json()
    assert plan["method"] == method and plan["container"] == body["container"]
    assert coverage["stop_angle_deg"]["low"] - 1e-6 <= plan["stop_angle_deg"] <= coverage["stop_angle_deg"]["high"] + 1e-6
    assert coverage["hold_s"]["low"] - 1e-6 <= plan["stop_time_s"] <= coverage["hold_s"]["high"] + 1e-6
    assert plan["angular_speed_deg_s"] == pytest.approx(coverage["angular_speed_deg_s"])
    assert plan["predicted_spill_ml"] >= 0 and plan["cost_ml"] >= 0
    u = plan["uncertainty"]
    assert u["received_low_ml"] <= plan["predicted_received_ml"] <= u["received_high_ml"] and u["neighbours"] >= 1
    assert plan["pool_hash"] == client.get("/pool").json()["pool_hash"]
    traj = plan["trajectory"]
    wps = traj["waypoints"]
    assert wps[0]["t_s"] == 0 and wps[-1]["t_s"] == pytest.approx(traj["duration_s"])
    assert max(w["angle_deg"] for w in wps) == pytest.approx(plan["stop_angle_deg"])
    assert wps[-1]["angle_deg"] == pytest.approx(0.0, abs=1e-9)
    # every waypoint keeps the tool at the same distance from the (fixed) exit point
    e = np.array(traj["exit_point"])
    dist = [np.linalg.norm(np.array(w["tcp_pose"][:3]) - e) for w in wps]
    assert max(dist) - min(dist) < 1e-9
    script = plan["urscript"]
    assert script.startswith("def labpour_pour():") and script.count("movel(") >= len(wps) - 1


def test_lookup_returns_a_pool_row(client, coverage):
    plan = client.post("/plan-pour", json=plan_body(coverage, method="lookup")).json()
    assert plan["simulated_start_volume_ml"] is not None
    # the surface plan of the same request starts exactly where asked
    surf = client.post("/plan-pour", json=plan_body(coverage)).json()
    assert surf["simulated_start_volume_ml"] == pytest.approx(surf["start_volume_ml"])


def test_start_pose_in_request_moves_the_trajectory(client, coverage):
    pose = [0.3, 0.1, 0.25, 0.0, math.pi, 0.0]
    plan = client.post("/plan-pour", json=plan_body(coverage, start_tcp_pose=pose)).json()
    assert plan["trajectory"]["start_tcp_pose"] == pytest.approx(pose)
    assert plan["trajectory"]["waypoints"][0]["tcp_pose"] == pytest.approx(pose)


@pytest.mark.parametrize(
    "over",
    [{}, {"method": "lookup"}, {"max_spill_ml": 3.0}, {"start_tcp_pose": [0.3, 0.1, 0.25, 0.1, 3.0, 0.05]}],
    ids=["surface", "lookup", "spill limit", "start pose"],
)
def test_answer_is_the_documented_response_model(client, coverage, over):
    # the service writes its answers as plain values (the nested models cost more than a lookup): each must still be
    # the response model it documents, field for field and in order
    resp = client.post("/plan-pour", json=plan_body(coverage, **over))
    assert resp.status_code == 200, resp.text
    assert resp.headers["content-type"] == "application/json"
    body = resp.json()
    model = PlanPourResponse.model_validate(body)
    assert json.loads(model.model_dump_json()) == body
    assert list(body) == list(PlanPourResponse.model_fields)
    assert list(body["trajectory"]) == list(PourTrajectory.model_fields)


def test_plan_near_the_pool_edge_says_so(client, coverage):
    low = coverage["start_volume_ml"]["low"]
    plan = client.post("/plan-pour", json=plan_body(coverage, start_volume_ml=low, target_volume_ml=0.1 * low)).json()
    assert plan["near_pool_edge"] is True and plan["warnings"]


def test_target_not_below_start(client, coverage):
    body = plan_body(coverage)
    body["target_volume_ml"] = body["start_volume_ml"]
    p = assert_problem(client.post("/plan-pour", json=body), "body.target_volume_ml")
    assert p["valid"] == [0.0, body["start_volume_ml"]]


@pytest.mark.parametrize("field", ["start_volume_ml", "target_volume_ml"])
@pytest.mark.parametrize("value", [0, -5])
def test_zero_or_negative_volumes(client, coverage, field, value):
    assert_problem(client.post("/plan-pour", json=plan_body(coverage, **{field: value})), f"body.{field}")


def test_negative_spill_limit(client, coverage):
    assert_problem(client.post("/plan-pour", json=plan_body(coverage, max_spill_ml=-1)), "body.max_spill_ml")


def test_start_above_capacity(client, coverage):
    cap = coverage["capacity_ml"]
    p = assert_problem(client.post("/plan-pour", json=plan_body(coverage, start_volume_ml=cap + 50)), "body.start_volume_ml")
    assert p["valid"][1] == pytest.approx(cap)


@pytest.mark.parametrize("side", ["below", "above"])
def test_start_outside_the_covered_range(client, coverage, side):
    r = coverage["start_volume_ml"]
    start = r["low"] * 0.5 if side == "below" else min(r["high"] + 10, coverage["capacity_ml"] - 0.5)
    if side == "above" and start <= r["high"]:
        pytest.skip("the pool covers up to the container's capacity")
    p = assert_problem(
        client.post("/plan-pour", json=plan_body(coverage, start_volume_ml=start, target_volume_ml=round(0.1 * start, 2))),
        "body.start_volume_ml",
    )
    assert p["valid"] == pytest.approx([r["low"], r["high"]], abs=1e-3)


@pytest.mark.parametrize("method", ["surface", "lookup"])
def test_target_beyond_what_the_pool_delivers(client, method):
    # a pair whose simulations never delivered nearly all of a mid-range start volume
    pairs = [
        p
        for p in client.get("/pool").json()["pairs"]
        if p["pours"] >= 6 and p["received_ml"][1] + 5 < 0.5 * sum(p["ranges"]["start_volume_ml"])
    ]
    if not pairs:
        pytest.skip("for every pair some simulation delivered nearly all of a mid-range start volume")
    pair = pairs[0]
    start = round(0.5 * sum(pair["ranges"]["start_volume_ml"]), 1)
    resp = client.post(
        "/plan-pour",
        json={
            "container": pair["container"],
            "receiver": pair["receiver"],
            "start_volume_ml": start,
            "target_volume_ml": start - 0.5,
            "method": method,
        },
    )
    if method == "surface":
        assert_problem(resp, "body.target_volume_ml")
    else:  # the paper's lookup always answers, but must say it misses
        assert resp.status_code == 200 and any("delivers" in w for w in resp.json()["warnings"])


def test_infeasible_spill_limit(client):
    # the pair that spills most; every one of its pours that delivered something spilled some of it
    pairs = [p for p in client.get("/pool").json()["pairs"] if p["pours"] >= 6]
    pair = max(pairs, key=lambda p: p["spilled_ml"][1])
    if pair["spilled_ml"][1] <= 0:
        pytest.skip("no simulation of the pool spilled")
    lo, hi = pair["ranges"]["start_volume_ml"]
    body = {
        "container": pair["container"],
        "receiver": pair["receiver"],
        "start_volume_ml": round((lo + hi) / 2, 1),
        "target_volume_ml": round(0.1 * (lo + hi), 1),
        "max_spill_ml": 0.0,
    }
    resp = client.post("/plan-pour", json={**body, "method": "surface"})
    if resp.status_code == 200:
        pytest.skip("this pool holds spill-free pours near the request")
    assert_problem(resp, "body.max_spill_ml")
    # the lookup may answer with a simulation that spilled nothing (one that poured nothing), but says it misses
    resp = client.post("/plan-pour", json={**body, "method": "lookup"})
    if resp.status_code == 200:
        plan = resp.json()
        assert plan["predicted_spill_ml"] <= 0.0 and any("delivers" in w for w in plan["warnings"])
    else:
        assert_problem(resp, "body.max_spill_ml")


@pytest.mark.parametrize("field", ["container", "receiver"])
def test_unknown_container_or_receiver(client, coverage, field):
    p = assert_problem(client.post("/plan-pour", json=plan_body(coverage, **{field: "Teapot_1L"})), f"body.{field}")
    assert "Gibco_500mL" in p["valid"]


def test_pair_without_simulations(client, coverage):
    body = client.get("/containers").json()
    unplanned = next(c["name"] for c in body["containers"] if not c["plannable"])
    cap = get_container(unplanned).capacity_ml
    assert_problem(
        client.post("/plan-pour", json={"container": unplanned, "start_volume_ml": 0.5 * cap, "target_volume_ml": 0.1 * cap}),
        "body.container",
    )


def test_bad_method_missing_field_and_broken_json(client, coverage):
    assert_problem(client.post("/plan-pour", json=plan_body(coverage, method="guess")), "body.method")
    body = plan_body(coverage)
    del body["start_volume_ml"]
    assert_problem(client.post("/plan-pour", json=body), "body.start_volume_ml")
    resp = client.post("/plan-pour", content=b"{not json", headers={"content-type": "application/json"})
    assert resp.status_code == 422 and resp.headers["content-type"].startswith(PROBLEM)


def test_planning_needs_the_token(planner_url, coverage):
    import httpx

    resp = httpx.post(f"{planner_url}/plan-pour", json=plan_body(coverage))
    assert resp.status_code == 401 and resp.headers["content-type"].startswith(PROBLEM)


def test_retried_plan_replays_the_same_answer(client, coverage):
    headers = {"Idempotency-Key": "plan-retry-1"}
    a = client.post("/plan-pour", json=plan_body(coverage), headers=headers)
    b = client.post("/plan-pour", json=plan_body(coverage), headers=headers)
    assert a.status_code == b.status_code == 200 and a.json() == b.json()


@pytest.mark.parametrize("method", ["surface", "lookup"])
def test_plan_carries_the_received_curve_of_a_simulated_pour(client, coverage, method):
    plan = client.post("/plan-pour", json=plan_body(coverage, method=method)).json()
    curve = plan["received_curve"]
    assert len(curve) >= 2
    t = [p["t_s"] for p in curve]
    v = [p["received_ml"] for p in curve]
    assert t == sorted(t)
    # the curve is a simulated pour's own record: it starts empty and never exceeds that pour's start volume
    assert v[0] == pytest.approx(0.0, abs=1.0)
    source = plan["curve_pour"]
    assert max(v) <= source["start_volume_ml"] + 1e-6
    lo, hi = coverage["stop_angle_deg"]["low"], coverage["stop_angle_deg"]["high"]
    assert lo <= source["stop_angle_deg"] <= hi
    if method == "lookup":  # the lookup's curve is the chosen row's: it ends at the predicted volume
        assert source["stop_angle_deg"] == pytest.approx(plan["stop_angle_deg"])
        assert v[-1] == pytest.approx(plan["predicted_received_ml"], abs=0.01)
