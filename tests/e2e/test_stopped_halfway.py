"""A run that cannot go on after the flask was opened stops where it is and says what state the cell is in and
what the operator must do; the statement matches the twin's truth (docs/orchestrator.md)."""

from __future__ import annotations

from .conftest import TERMINAL, Cell


def test_a_run_stopped_with_the_flask_open_and_emptied_says_so_and_what_to_do(cell: Cell) -> None:
    # The wash bottle holds less than the wash needs: the run stops after the spent media was removed.
    assert cell.gateway.post("/reset", json={"liquid_ml": {"wash_bottle": 10.0}}).status_code == 200
    assert cell.orchestrator.post("/inventory/sync").status_code == 200
    run_id = cell.start("change-media", parameters={"wash_ml": 30.0, "media_ml": 30.0})
    run = cell.wait(run_id, TERMINAL | {"waitingForOperator"})
    assert run["status"] == "waitingForOperator", run["reason"]
    assert run["current_step"] == "add-liquid-wash.to-decapper", run["reason"]
    flask = cell.truth()["objects"][run["flask"]]
    assert (flask["location"], flask["capped"], round(flask["liquid_ml"])) == ("flask_holder", False, 0)
    assert f"{run['flask']} (cells, 0 mL) is OPEN at flask_holder" in run["reason"], run["reason"]
    assert "cap the open containers, put the flask back in the incubator" in run["reason"]
    assert f"POST /runs/{run_id}/resume" in run["reason"] and f"POST /runs/{run_id}/abort" in run["reason"]
    # The operator follows the second way out: aborting records the end; the person caps and returns the flask.
    aborted = cell.orchestrator.post(f"/runs/{run_id}/abort", json={"note": "flask capped and returned by hand"})
    assert aborted.status_code == 200 and aborted.json()["status"] == "finishedWithError"
