"""The demo report: a pour's received-volume curve (from the planner's plan) becomes its own figure."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from labpour.orchestrator.report import RunRecord, write_report

PNG = b"\x89PNG\r\n\x1a\n"


def plan(curve: list[dict[str, float]]) -> dict[str, Any]:
    waypoints = [{"t_s": 0.1 * i, "angle_deg": 2.0 * i, "tcp_pose": [0.4 + 0.001 * i, 0.0, 0.3 - 0.001 * i, 0, 0, 0]}
                 for i in range(20)]
    return {"container": "Gibco_500mL", "receiver": "Cell_Flask_160mL", "start_volume_ml": 380.0,
            "target_volume_ml": 30.0, "stop_angle_deg": 38.0, "predicted_received_ml": 28.5,
            "trajectory": {"waypoints": waypoints, "exit_point": [0.45, 0.0, 0.28]},
            "received_curve": curve, "curve_pour": {"start_volume_ml": 375.0, "stop_angle_deg": 37.5, "hold_s": 0.6}}


def run_with(plan_body: dict[str, Any]) -> dict[str, Any]:
    def step(index: int, step_id: str, kind: str, result: dict[str, Any], simulated_s: float | None) -> dict[str, Any]:
        return {"index": index, "id": step_id, "module": step_id.split(".")[0], "kind": kind, "status": "succeeded",
                "result": result, "simulated_s": simulated_s, "wall_s": 0.05, "execution_id": None}

    return {"run_id": "run_1", "workflow": "change-media", "flask": "flask_1", "status": "finishedSuccessfully",
            "reason": None, "simulated_robot_s": 12.0, "steps": [
                step(0, "add-liquid-media.plan", "plan", {"plan": plan_body}, None),
                step(1, "add-liquid-media.pour", "pour", {"target_ml": 30.0, "predicted_received_ml": 28.5,
                                                          "poured_ml": 29.8, "received_ml": 29.1}, 12.0)]}


def test_the_report_shows_the_received_curve_of_a_plan_that_has_one(tmp_path: Path) -> None:
    curve = [{"t_s": 0.5 * i, "received_ml": min(3.1 * i, 29.0)} for i in range(12)]
    index = write_report([RunRecord(run=run_with(plan(curve)), wall_s=3.0)], tmp_path / "with", "max")
    page = index.read_text()
    assert "change-media-001-received-curve.png" in page
    assert "received volume over time of the simulated pour nearest to the plan of add-liquid-media.pour" in page
    assert (tmp_path / "with" / "change-media-001-received-curve.png").read_bytes().startswith(PNG)
    assert (tmp_path / "with" / "change-media-001-pour.png").read_bytes().startswith(PNG)


def test_a_plan_without_a_curve_gets_no_curve_figure(tmp_path: Path) -> None:
    index = write_report([RunRecord(run=run_with(plan([])), wall_s=3.0)], tmp_path / "without", "max")
    page = index.read_text()
    assert "change-media-001-pour.png" in page and "received-curve" not in page
    assert not (tmp_path / "without" / "change-media-001-received-curve.png").exists()
