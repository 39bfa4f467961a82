"""Failures on the live stack: the orchestrator killed mid-run, a dependency down mid-run, cancel."""

from __future__ import annotations

import os
import signal

import pytest

from .conftest import TERMINAL, Cell, kill, start_stopped
from .test_workflow_change_media import PARAMETERS as CHANGE_MEDIA_PARAMETERS
from .test_workflows import assert_each_action_once, assert_pours_recorded, poured_from_bottles

# The failure tests: the orchestrator's short service timeout (a hanging dependency reaches the operator in seconds).
pytestmark = pytest.mark.usefixtures("failure_timeouts")


def killed_and_restarted_mid(cell: Cell, workflow: str, predicate, **body) -> dict:
    run_id = cell.start(workflow, **body)
    cell.wait_step(run_id, predicate)
    kill(cell, "orchestrator")
    start_stopped(cell.stack)  # the other services are still running; only the orchestrator starts again
    run = cell.wait(run_id, TERMINAL | {"waitingForOperator"})
    assert run["status"] == "finishedSuccessfully", run["reason"]
    events = cell.orchestrator.get(f"/runs/{run_id}/events").text
    assert "event: step.reconciling" in events and "event: step.reconciled" in events
    assert_each_action_once(cell, run)
    assert all(s["status"] in ("succeeded", "skipped") for s in run["steps"])
    return run


def test_orchestrator_killed_mid_move_resumes_without_repeating(cell: Cell) -> None:
    # Killed while the robot carries the flask: the gateway finishes the move, the restarted
    # orchestrator finds it by its key and goes on from the next step.
    run = killed_and_restarted_mid(
        cell, "analyze-growth", lambda s: s["id"] == "take-from-incubator.pick" and s["status"] == "running" and s["execution_id"]
    )
    assert run["steps"][1]["attempts"] == 2  # the attempt in flight, then the reconciling one


def test_orchestrator_killed_mid_pour_resumes_without_repeating(cell: Cell) -> None:
    # Killed while the bottle is tilted over the flask: the gateway finishes that pour, the restarted
    # orchestrator follows it by its key, records its volumes once and never pours again.
    before = cell.truth()["objects"]
    run = killed_and_restarted_mid(
        cell,
        "change-media",
        lambda s: s["kind"] == "pour" and s["status"] == "running" and s["execution_id"],
        parameters=CHANGE_MEDIA_PARAMETERS,
    )
    pours = [s for s in run["steps"] if s["kind"] == "pour" and s["status"] == "succeeded"]
    # The pour in flight, then its reconciling attempt; every other pour ran once.
    assert sorted(p["attempts"] for p in pours) == [1] * (len(pours) - 1) + [2]
    assert_pours_recorded(run)
    truth = cell.truth()["objects"]
    for bottle, poured in poured_from_bottles(run).items():
        # Each bottle lost exactly what its pours recorded: the reconciled pour was not poured again.
        assert truth[bottle]["liquid_ml"] == pytest.approx(before[bottle]["liquid_ml"] - poured, abs=0.5), bottle


def test_gateway_killed_mid_move_is_never_sent_again_without_a_person(cell: Cell) -> None:
    run_id = cell.start("analyze-growth")
    run = cell.wait_step(
        run_id, lambda s: s["id"] == "take-from-incubator.pick" and s["status"] == "running" and s["execution_id"]
    )
    key = next(s["idempotency_key"] for s in run["steps"] if s["id"] == "take-from-incubator.pick")
    kill(cell, "robot-gateway")
    start_stopped(cell.stack)  # the gateway marks the execution cut off by its death as aborted, and never re-runs it
    run = cell.wait(run_id, TERMINAL | {"waitingForOperator"})
    assert run["status"] == "waitingForOperator"
    if "aborted" not in run["reason"]:  # the gateway was still down when the step's tries ran out
        cell.orchestrator.post(f"/runs/{run_id}/resume")
        run = cell.wait(run_id, TERMINAL | {"waitingForOperator"})
    assert "aborted" in run["reason"] and run["current_step"] == "take-from-incubator.pick"
    execution = cell.gateway.get("/executions", params={"idempotency_key": key}).json()
    assert execution["status"] == "aborted"
    listed = cell.gateway.get("/executions", params={"limit": 1000}).json()
    assert [e["idempotency_key"] for e in listed if e["idempotency_key"].startswith(run_id + "/step-001/")] == [key]
    assert cell.orchestrator.post(f"/runs/{run_id}/abort").json()["status"] == "finishedWithError"


def test_vision_down_mid_run_waits_for_operator_then_resumes(cell: Cell) -> None:
    kill(cell, "vision")
    try:
        run_id = cell.start("analyze-growth")
        second = cell.start("analyze-growth")  # the same flask, analysed again afterwards
        run = cell.wait(run_id, TERMINAL | {"waitingForOperator"})
        assert run["status"] == "waitingForOperator"
        assert "vision" in run["reason"] and run["current_step"] == "analyse-cells.analyze"
        failed = next(s for s in run["steps"] if s["status"] == "failed")
        assert failed["attempts"] >= 2
        done_before = [s["index"] for s in run["steps"] if s["status"] == "succeeded"]
        # One robot: the cell is held while the run waits; the second run stays queued behind it.
        queued = cell.run(second)
        assert queued["status"] == "waiting" and queued["queue_position"] == 1
        assert cell.orchestrator.post(f"/runs/{second}/cancel").json()["status"] == "cancelled"
    finally:
        start_stopped(cell.stack)
    resumed = cell.orchestrator.post(f"/runs/{run_id}/resume", json={"note": "vision restarted"})
    assert resumed.status_code == 200
    run = cell.wait(run_id, TERMINAL | {"waitingForOperator"})
    assert run["status"] == "finishedSuccessfully", run["reason"]
    assert done_before and all(run["steps"][i]["attempts"] == 1 for i in done_before)
    assert_each_action_once(cell, run)


def test_a_hanging_dependency_times_out_to_the_operator_then_resumes(cell: Cell) -> None:
    vision = cell.stack.running_pid("vision")
    assert vision is not None
    os.killpg(vision, signal.SIGSTOP)  # vision accepts connections but never answers
    try:
        run_id = cell.start("analyze-growth")
        run = cell.wait(run_id, TERMINAL | {"waitingForOperator"})
        assert run["status"] == "waitingForOperator" and "vision" in run["reason"]
        assert "Timeout" in run["reason"]
    finally:
        os.killpg(vision, signal.SIGCONT)
    assert cell.orchestrator.post(f"/runs/{run_id}/resume").status_code == 200
    run = cell.wait(run_id, TERMINAL | {"waitingForOperator"})
    assert run["status"] == "finishedSuccessfully", run["reason"]
    events = cell.orchestrator.get(f"/runs/{run_id}/events").text  # the stream ends with the run
    assert events.count("event: step.retry") == 2 and events.count("event: run.waitingForOperator") == 1
    assert_each_action_once(cell, run)


def test_cancel_stops_at_a_module_boundary(cell: Cell) -> None:
    run_id = cell.start("change-media")
    cell.wait_step(run_id, lambda s: s["id"] == "decap.open" and s["status"] in ("running", "succeeded"))
    reply = cell.orchestrator.post(f"/runs/{run_id}/cancel")
    assert reply.status_code == 200 and reply.json()["cancel_requested"]
    run = cell.wait(run_id, TERMINAL)
    assert run["status"] == "cancelled"
    done = [s for s in run["steps"] if s["status"] == "succeeded"]
    workflow = {s["id"]: s for s in cell.orchestrator.get("/workflows/change-media").json()["steps"]}
    following = run["steps"][len(done)]
    assert following["status"] == "pending" and len(done) >= 2
    # The run stopped before the first step of a module, never inside one (e.g. between decap and pour).
    assert workflow[following["id"]]["safe_point"]
    assert not any(s["status"] == "running" for s in run["steps"])
    assert cell.orchestrator.post(f"/runs/{run_id}/cancel").status_code == 409


def test_replayed_post_on_the_live_stack_is_one_run(cell: Cell) -> None:
    body = {"workflow": "analyze-growth"}
    first = cell.orchestrator.post("/runs", json=body, headers={"Idempotency-Key": "lims-42"})
    second = cell.orchestrator.post("/runs", json=body, headers={"Idempotency-Key": "lims-42"})
    assert first.status_code == second.status_code == 202
    assert first.json()["run_id"] == second.json()["run_id"]
    run = cell.wait(first.json()["run_id"], TERMINAL | {"waitingForOperator"})
    assert run["status"] == "finishedSuccessfully", run["reason"]
