"""Hostile input to the orchestrator: a workflow's parameters are checked against its schema and the cell before a
run is accepted, integers are bounded before the database, a stopped run says what state the cell is in, every
status is documented, and a bounded schemathesis run finds nothing."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from labpour.core.testing import run_schemathesis, serve_app
from labpour.gateway.app import create_app as create_gateway_app
from labpour.gateway.settings import GatewaySettings
from labpour.orchestrator.app import create_app

from .conftest import settings_for, stock_cell
from .test_api import wait_status

TOKEN = "orchestrator-fuzz-token"
HUGE = "9223372036854775808"
# An event stream stays open while its run lives (keep-alives included): a fuzzer's read would never end. Its
# statuses are tested in test_api and above.
SKIP_EVENT_STREAM = ("--exclude-path", "/runs/{run_id}/events")  # 2**63: one past SQLite's INTEGER


def post_raw(client: TestClient, text: str):
    return client.post("/runs", content=text.encode(), headers={"Content-Type": "application/json"})


@pytest.mark.parametrize(
    ("parameters", "field"),
    [
        ('{"media_ml": NaN}', "body.parameters.media_ml"),
        ('{"media_celsius": 1e9}', "body.parameters.media_celsius"),
        ('{"wash_ml": 1e-300}', "body.parameters.wash_ml"),
        ('{"heat_wait_s": NaN}', "body.parameters.heat_wait_s"),
        ('{"heat_wait_s": 1e12}', "body.parameters.heat_wait_s"),
        ('{"heat_wait_s": Infinity}', "body.parameters.heat_wait_s"),
        ('{"media_ml": true}', "body.parameters.media_ml"),
        ('{"media_ml": "60"}', "body.parameters.media_ml"),
        ('{"trypsin_ml": 3}', "body.parameters.trypsin_ml"),  # change media has no trypsin
        ('{"media_ml": 300}', "body.parameters.media_ml"),  # more than the 160 mL flask holds (262 mL to the brim)
    ],
)
def test_parameters_the_run_cannot_use_are_refused_before_anything_moves(client: TestClient, parameters: str, field: str) -> None:
    stock_cell(client)
    response = post_raw(client, f'{{"workflow": "change-media", "parameters": {parameters}}}')
    assert response.status_code == 422, response.text
    assert response.headers["content-type"].startswith("application/problem+json")
    assert response.json()["errors"][0]["field"] == field
    assert client.get("/runs").json()["total"] == 0  # no run recorded, so none can start


def test_a_volume_beyond_the_bottle_it_comes_from_is_refused(client: TestClient) -> None:
    stock_cell(client)
    small = {
        "kind": "bottle",
        "container": "Duran_100mL",
        "location": "wash_bottle_station",
        "contents": "wash",
        "volume_ml": 100.0,
        "capped": True,
    }  # 122 mL to the brim
    assert client.put("/inventory/wash_bottle", json=small).status_code == 200
    response = client.post("/runs", json={"workflow": "change-media", "parameters": {"wash_ml": 150.0}})
    assert response.status_code == 422, response.text
    assert response.json()["errors"][0]["field"] == "body.parameters.wash_ml"
    assert "wash_bottle" in response.json()["detail"]


def test_each_workflow_publishes_its_parameter_schema_with_the_devices_ranges(client: TestClient) -> None:
    passage = client.get("/workflows/passage").json()
    props = passage["parameter_schema"]["properties"]
    assert (props["media_celsius"]["minimum"], props["media_celsius"]["maximum"]) == (4.0, 45.0)
    assert (props["trypsin_ml"]["minimum"], props["trypsin_ml"]["maximum"]) == (1.0, 10.0)
    assert props["heat_wait_s"]["maximum"] == 3600.0 and props["wash_ml"]["minimum"] == 1.0
    assert passage["parameter_schema"]["additionalProperties"] is False
    assert passage["parameters"]["trypsin_ml"] == 3.75


@pytest.mark.parametrize("path", [f"/runs/run_x/steps/{HUGE}/plan", f"/runs?limit=1&offset={HUGE}", "/runs/run_x/steps/-1/plan"])
def test_huge_integers_are_422_before_the_database(client: TestClient, path: str) -> None:
    response = client.get(path)
    assert response.status_code == 422, response.text
    assert response.json()["errors"][0]["field"].split(".")[0] in ("path", "query")


def test_a_huge_last_event_id_is_422(client: TestClient) -> None:
    stock_cell(client)
    run_id = client.post("/runs", json={"workflow": "analyze-growth"}).json()["run_id"]
    response = client.get(f"/runs/{run_id}/events", headers={"Last-Event-ID": HUGE})
    assert response.status_code == 422
    assert response.json()["errors"][0]["field"] == "header.Last-Event-ID"


def test_a_stopped_run_says_what_state_the_cell_is_in_and_what_to_do(client: TestClient) -> None:
    stock_cell(client)
    run_id = client.post("/runs", json={"workflow": "change-media"}).json()["run_id"]
    run = wait_status(client, run_id, {"waitingForOperator"})  # the gateway is down: the first step fails
    assert "every container of the run is capped and at rest" in run["reason"]
    assert f"POST /runs/{run_id}/resume" in run["reason"] and f"POST /runs/{run_id}/abort" in run["reason"]
    # As if it had stopped after the spent media was removed: the flask open and empty in the holder.
    fix = {"capped": False, "location": "flask_holder", "volume_ml": 0.0, "note": "stopped halfway"}
    assert client.patch("/inventory/flask_1", json=fix).status_code == 200
    client.post(f"/runs/{run_id}/resume", json={})
    run = wait_status(client, run_id, {"waitingForOperator"})
    assert "flask_1 (cells, 0 mL) is OPEN at flask_holder" in run["reason"]
    assert "cap the open containers, put the flask back in the incubator" in run["reason"]
    assert "PATCH /inventory/{name}" in run["reason"]


def test_every_status_a_route_answers_is_documented_with_the_problem_schema(client: TestClient) -> None:
    paths = client.get("/openapi.json").json()["paths"]
    for path, operations in paths.items():
        for method, operation in operations.items():
            for code, entry in operation["responses"].items():
                if code.startswith(("4", "5")) and not path.startswith(("/ready",)):
                    schema = entry["content"]["application/problem+json"]["schema"]
                    assert schema["$ref"].endswith("/Problem"), (method, path, code)
    for path, method in (
        ("/runs/{run_id}", "get"),
        ("/runs/{run_id}/cancel", "post"),
        ("/runs/{run_id}/resume", "post"),
        ("/runs/{run_id}/abort", "post"),
        ("/runs/{run_id}/events", "get"),
        ("/runs/{run_id}/steps/{index}/plan", "get"),
        ("/runs/{run_id}/images/{name}", "get"),
        ("/inventory/{name}", "patch"),
        ("/workflows/{workflow_id}", "get"),
    ):
        assert "404" in paths[path][method]["responses"], path
    assert "400" in paths["/runs"]["post"]["responses"] and "503" in paths["/runs"]["post"]["responses"]
    garbled = client.post("/runs", content=b'{"workflow": "\xff"}', headers={"Content-Type": "application/json"})
    assert garbled.status_code == 400


@pytest.mark.sim  # a live gateway: the twin
@pytest.mark.timeout(900)  # a shared, loaded machine runs the fuzzer several times slower
def test_schemathesis_finds_no_server_error_schema_violation_or_undocumented_status(tmp_path: Path) -> None:
    # A live gateway (the twin at max speed) answers the inventory routes; the step engine is off, so no run the
    # fuzzer starts moves the arm: the runs stay queued, and cancel, resume and abort act on their records.
    gateway = create_gateway_app(
        GatewaySettings(state_dir=tmp_path / "gateway", speed_factor="max", serve_ur_sockets=False, log_level="WARNING")
    )
    with serve_app(gateway, timeout_s=300) as gateway_url:
        app = create_app(settings_for(tmp_path / "state", auth_tokens=[TOKEN], gateway_url=gateway_url, engine=False))
        with serve_app(app, timeout_s=300) as url:
            report = run_schemathesis(
                url, token=TOKEN, max_examples=25, seed=19, report_path=tmp_path / "orch.json", extra_args=SKIP_EVENT_STREAM
            )
    assert report["test_cases"]["generated"] >= 300, report["output_tail"]
    assert report["failures"] == [] and report["errors"] == [], report["output_tail"]
