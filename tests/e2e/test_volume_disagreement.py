"""A camera reading that contradicts the inventory stops the run for the operator before anything is poured.

The camera reads the media bottle with the vessel's geometry (a few mL of sd), so a record of 100 mL for a bottle
that holds 400 mL is far beyond the orchestrator's default threshold of 4 sd
(``LABPOUR_ORCHESTRATOR_MAX_VOLUME_DISAGREEMENT_SIGMA``): a swapped or refilled bottle is caught as it is."""

from __future__ import annotations

import pytest

from .conftest import TERMINAL, Cell
from .test_workflow_change_media import PARAMETERS
from .test_workflows import assert_each_action_once


def test_a_wrong_bottle_record_waits_for_the_operator_then_the_corrected_run_pours(cell: Cell) -> None:
    truth = cell.truth()["objects"]["media_bottle"]["liquid_ml"]
    wrong = cell.orchestrator.patch("/inventory/media_bottle", json={"volume_ml": 100.0, "note": "mis-typed record"})
    assert wrong.status_code == 200, wrong.text
    run_id = cell.start("change-media", parameters=PARAMETERS)
    run = cell.wait(run_id, TERMINAL | {"waitingForOperator"})
    assert run["status"] == "waitingForOperator", run["reason"]
    assert "media_bottle" in run["reason"] and "correct the inventory" in run["reason"], run["reason"]
    assert "100 ±" in run["reason"], run["reason"]  # both figures: the camera's and the record's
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
    assert media["disagreement_sigma"] <= 4.0 and media["method"] == "geometry"
    assert_each_action_once(cell, run)  # the stop and the resume repeated no physical step
