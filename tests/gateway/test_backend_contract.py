"""The robot-backend contract: the gateway's HTTP API behaves the same whichever backend it drives.

Each test runs twice: on a gateway driving its own twin, and on a gateway driving a UR controller (the UR
backend, connected to a twin process's UR sockets as it would be to a real controller's). The cell is
observed where the arm is: the twin gateway's own ``/state``, or the controller's (the twin process's).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import pytest
from fastapi.testclient import TestClient

from labpour.core.contracts.gateway import CellState, Execution
from labpour.gateway.app import create_app
from tests.gateway.conftest import TERMINAL, eventually, make_settings
from tests.gateway.live import live_gateway, ur_backend_settings


@dataclass
class Backed:
    """A gateway on one backend, and where the arm it drives is seen."""

    name: str
    client: TestClient
    observe: Callable[[], dict[str, Any]]
    features: frozenset[str]
    job_kinds: frozenset[str]


@pytest.fixture(scope="module", params=["twin", "ur"])
def backed(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Backed]:
    everything = frozenset({"urscript", "pour", "pick_place", "empty", "device"})
    if request.param == "twin":
        settings = make_settings(tmp_path_factory.mktemp("contract-twin"), speed_factor="10")
        with TestClient(create_app(settings)) as client:
            yield Backed(
                "twin", client, lambda: client.get("/state").json(), frozenset({"reset", "devices", "camera"}), everything
            )
        return
    with live_gateway(tmp_path_factory.mktemp("contract-controller"), "10") as controller:
        settings = ur_backend_settings(controller, tmp_path_factory.mktemp("contract-ur"))
        with TestClient(create_app(settings)) as client:
            yield Backed("ur", client, controller.state, frozenset(), frozenset({"urscript", "pick_place", "pour"}))


def submit(gw: Backed, job: dict[str, Any]) -> dict[str, Any]:
    response = gw.client.post("/execute", json={"job": job}, headers={"Idempotency-Key": os.urandom(8).hex()})
    assert response.status_code == 202, response.text
    body: dict[str, Any] = response.json()
    return body


def finished(gw: Backed, execution_id: str) -> dict[str, Any]:
    def done() -> dict[str, Any] | None:
        ex: dict[str, Any] = gw.client.get(f"/executions/{execution_id}").json()
        return ex if ex["status"] in TERMINAL else None

    result: dict[str, Any] = eventually(done, what=f"execution {execution_id} finished")
    return result


def idle(gw: Backed) -> dict[str, Any]:
    def still() -> dict[str, Any] | None:
        state = gw.observe()
        return None if state["robot"]["program_running"] else state

    result: dict[str, Any] = eventually(still, what="arm idle")
    return result


def test_state_is_the_contracts_cell_state(backed: Backed) -> None:
    state = CellState.model_validate(backed.client.get("/state").json())
    assert len(state.robot.joints) == 6 and len(state.robot.tcp_pose) == 6
    assert state.robot.safety_mode == "NORMAL"
    assert state.backend.startswith(backed.name)


def test_a_urscript_job_moves_the_arm_and_ends_with_the_cells_state(backed: Backed) -> None:
    start = idle(backed)["robot"]["joints"]
    target = list(start)
    target[5] += 0.3
    ex = finished(backed, submit(backed, {"kind": "urscript", "script": f"movej({target}, a=1.4, v=1.05)\n"})["id"])
    assert ex["status"] == "succeeded", ex["error"]
    assert ex["simulated_s"] > 0 and ex["timeline"]
    record = Execution.model_validate(ex)
    assert record.final_state is not None and record.created_at.tzinfo is not None
    assert ex["created_at"].endswith("Z") and ex["finished_at"].endswith("Z")
    assert abs(idle(backed)["robot"]["joints"][5] - target[5]) < 1e-6


def test_a_runtime_error_fails_the_job_with_its_line_and_column(backed: Backed) -> None:
    ex = finished(backed, submit(backed, {"kind": "urscript", "script": "def f():\n  l = [1]\n  x = l[3]\nend\n"})["id"])
    assert ex["status"] == "failed"
    assert (ex["error"]["line"], ex["error"]["column"]) == (3, 9)


def test_a_pick_place_moves_the_object_in_the_cell_and_back(backed: Backed) -> None:
    for there, back in (("heater", "decapper"), ("decapper", "heater")):
        ex = finished(
            backed,
            submit(backed, {"kind": "pick_place", "object": "media_bottle", "from_location": there, "to_location": back})["id"],
        )
        assert ex["status"] == "succeeded", ex["error"]
        assert idle(backed)["objects"]["media_bottle"]["location"] == back
        assert backed.observe()["robot"]["held_object"] is None


def test_stop_aborts_the_running_execution_and_unlock_lets_the_arm_move_again(backed: Backed) -> None:
    idle(backed)
    long_job = submit(backed, {"kind": "urscript", "script": "def wait_long():\n  sleep(600)\nend\n"})
    eventually(lambda: backed.client.get(f"/executions/{long_job['id']}").json()["status"] == "running", what="long job running")
    eventually(lambda: backed.observe()["robot"]["program_running"], what="program running on the arm")
    assert backed.client.post("/stop").status_code == 200
    assert finished(backed, long_job["id"])["status"] == "aborted"
    assert backed.client.post("/unlock").status_code == 200
    eventually(lambda: backed.client.get("/state").json()["robot"]["safety_mode"] == "NORMAL", what="unlocked")
    again = finished(backed, submit(backed, {"kind": "urscript", "script": "set_digital_out(3, True)\n"})["id"])
    assert again["status"] == "succeeded", again["error"]
    assert idle(backed)["robot"]["digital_out"][3] is True


def test_what_a_backend_does_not_offer_is_409_naming_the_backend(backed: Backed) -> None:
    devices = backed.client.get("/devices")
    assert devices.status_code == (200 if "devices" in backed.features else 409)
    door = {"kind": "device", "device": "incubator", "operation": "close_door"}
    response = backed.client.post("/execute", json={"job": door}, headers={"Idempotency-Key": os.urandom(8).hex()})
    if "device" in backed.job_kinds:
        assert response.status_code == 202
        assert finished(backed, response.json()["id"])["status"] == "succeeded"
    else:
        assert response.status_code == 409
        assert response.json()["errors"][0]["field"] == "body.job.kind"


def test_the_cell_model_is_the_same_on_every_backend(backed: Backed) -> None:
    cell = backed.client.get("/cell").json()
    assert {"flask_holder", "decapper", "heater", "waste"} <= set(cell["locations"])
    assert cell["objects"]["media_bottle"]["container"] == "Gibco_500mL"
