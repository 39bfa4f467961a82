"""A camera reading that contradicts the inventory stops the run for the operator before anything is poured.

The orchestrator's threshold (``LABPOUR_ORCHESTRATOR_MAX_VOLUME_DISAGREEMENT_SIGMA``, default 4 sd) is a setting
of the whole orchestrator. With today's camera (an sd of about 200 mL for the media bottle) no record of a 500 mL
bottle can be 4 sd wrong, so this test restarts the live orchestrator at 1 sd, as a lab that trusts its camera
more would, and puts it back afterwards."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from .conftest import TERMINAL, Cell, start_stopped
from .test_resilience import kill
from .test_workflow_change_media import PARAMETERS
from .test_workflows import assert_each_action_once

SETTING = "LABPOUR_ORCHESTRATOR_MAX_VOLUME_DISAGREEMENT_SIGMA"


@pytest.fixture
def strict_cell(cell: Cell) -> Iterator[Cell]:
    env = cell.stack.extra_env.setdefault("orchestrator", {})
    kill(cell, "orchestrator")
    env[SETTING] = "1.0"
    start_stopped(cell.stack)
    try:
        yield cell
    finally:
        cell.reset()
        kill(cell, "orchestrator")
        env.pop(SETTING)
        start_stopped(cell.stack)


def test_a_wrong_bottle_record_waits_for_the_operator_then_the_corrected_run_pours(strict_cell: Cell) -> None:
    cell = strict_cell
    truth = cell.truth()["objects"]["media_bottle"]["liquid_ml"]
    wrong = cell.orchestrator.patch("/inventory/media_bottle", json={"volume_ml": 100.0, "note": "mis-typed record"})
    assert wrong.status_code == 200, wrong.text
    run_id = cell.start("change-media", parameters=PARAMETERS)
    run = cell.wait(run_id, TERMINAL | {"waitingForOperator"})
    assert run["status"] == "waitingForOperator", run["reason"]
    assert "media_bottle" in run["reason"] and "correct the inventory" in run["reason"], run["reason"]
    # Stopped at the media bottle's camera step: nothing was poured from it.
    assert cell.truth()["objects"]["media_bottle"]["liquid_ml"] == pytest.approx(truth, abs=1e-6)
    assert not any(s["id"] == "add-liquid-media.pour" and s["status"] != "pending" for s in run["steps"])

    fixed = cell.orchestrator.patch("/inventory/media_bottle", json={"volume_ml": truth, "note": "weighed"})
    assert fixed.status_code == 200, fixed.text
    assert cell.orchestrator.post(f"/runs/{run_id}/resume", json={"note": "record corrected"}).status_code == 200
    run = cell.wait(run_id, TERMINAL | {"waitingForOperator"})
    assert run["status"] == "finishedSuccessfully", run["reason"]
    media = [s for s in run["steps"] if s["kind"] == "estimate"][-1]["result"]
    assert media["object"] == "media_bottle" and media["prior_volume_ml"] == pytest.approx(truth)
    assert media["disagreement_sigma"] <= 1.0
    assert_each_action_once(cell, run)  # the stop and the resume repeated no physical step
