"""The UR backend when its RTDE or secondary-interface link to the controller fails: no old reading is reported
as the arm's state, a job running then fails and says why, and the backend reconnects by itself once the
controller answers again.

The controller is a twin process (its own UR sockets); the backend's RTDE and secondary connections each go
through a relay the tests hold back (a silent link: connections stay open, nothing arrives) or kill and bring
back on the same port.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import pytest
from fastapi.testclient import TestClient

from labpour.gateway.app import create_app
from tests.gateway.conftest import TERMINAL, eventually
from tests.gateway.live import LiveGateway, live_gateway, ur_backend_settings
from tests.gateway.relay import Relay

# The staleness limit for these tests: long enough that the twin process on a loaded machine keeps it, short
# enough that a test sees the link go within seconds.
STALE_S = 1.0


@dataclass
class Link:
    controller: LiveGateway
    rtde: Relay
    secondary: Relay
    gateway: TestClient


@pytest.fixture(scope="module")
def link(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Link]:
    with (
        live_gateway(tmp_path_factory.mktemp("link-controller"), "1") as controller,
        Relay(controller.ur_host, (controller.ur_host, controller.ports["rtde"])) as rtde,
        Relay(controller.ur_host, (controller.ur_host, controller.ports["secondary"])) as secondary,
    ):
        settings = ur_backend_settings(
            controller,
            tmp_path_factory.mktemp("link-ur"),
            ur_rtde_port=rtde.port,
            ur_rtde_stale_s=STALE_S,
            ur_rtde_reconnect_max_s=0.5,
            ur_secondary_port=secondary.port,
            ur_secondary_stale_s=STALE_S,
            ur_secondary_reconnect_max_s=0.5,
        )
        with TestClient(create_app(settings)) as gateway:
            yield Link(controller, rtde, secondary, gateway)


@pytest.fixture
def healthy(link: Link) -> Iterator[Link]:
    """The link as each test finds it: up, the arm read."""
    yield link
    for relay in (link.rtde, link.secondary):
        relay.release()
        if not relay.listening:
            relay.start()
    reachable(link)


def answering(link: Link, status: int, timeout_s: float) -> dict[str, Any]:
    """GET /state's body once it answers ``status`` (503: the problem saying the controller is unreachable)."""

    def body() -> dict[str, Any] | None:
        response = link.gateway.get("/state")
        return response.json() if response.status_code == status else None  # type: ignore[no-any-return]

    result: dict[str, Any] = eventually(body, timeout_s, what=f"GET /state answering {status}")
    return result


def unreachable(link: Link) -> dict[str, Any]:
    return answering(link, 503, 15)


def reachable(link: Link) -> dict[str, Any]:
    return answering(link, 200, 30)


def program_running(link: Link) -> bool | None:
    """Whether the controller runs a program; None while the gateway cannot read it."""
    response = link.gateway.get("/state")
    return bool(response.json()["robot"]["program_running"]) if response.status_code == 200 else None


def assert_down_naming(link: Link, words: str, port: int) -> None:
    """The backend reads a held link as down: /state's problem names the backend field, ``words`` and the
    link's port, and the gateway is not ready."""
    problem = unreachable(link)
    assert problem["errors"][0]["field"] == "backend"
    assert words in problem["detail"] and f"port {port}" in problem["detail"]
    assert link.gateway.get("/ready").status_code == 503


def submit(link: Link, job: dict[str, Any]) -> Any:
    return link.gateway.post("/execute", json={"job": job}, headers={"Idempotency-Key": os.urandom(8).hex()})


def test_a_silent_link_reads_unreachable_and_the_backend_reconnects_when_it_speaks_again(healthy: Link) -> None:
    before = reachable(healthy)["simulated_s"]
    healthy.rtde.hold()
    assert_down_naming(healthy, "unreachable", healthy.rtde.port)
    healthy.rtde.release()
    after = reachable(healthy)
    assert after["simulated_s"] > before  # a fresh reading of the controller, not the one before the silence
    eventually(lambda: healthy.gateway.get("/ready").status_code == 200, 15, what="ready again")


def test_a_controller_whose_rtde_server_goes_away_reads_unreachable_until_it_is_back(healthy: Link) -> None:
    before = reachable(healthy)["simulated_s"]
    healthy.rtde.kill()
    assert "unreachable" in unreachable(healthy)["detail"]
    refused = submit(healthy, {"kind": "urscript", "script": "set_digital_out(2, True)\n"})
    assert refused.status_code == 503 and refused.json()["errors"][0]["field"] == "backend"
    healthy.rtde.start()
    assert reachable(healthy)["simulated_s"] > before


def test_a_job_running_when_the_link_goes_fails_and_says_why(healthy: Link) -> None:
    response = submit(healthy, {"kind": "urscript", "script": "def wait_long():\n  sleep(600)\nend\n"})
    assert response.status_code == 202, response.text
    execution_id = response.json()["id"]
    eventually(lambda: program_running(healthy), 30, what="the program running on the arm")
    healthy.rtde.kill()

    def finished() -> dict[str, Any] | None:
        ex: dict[str, Any] = healthy.gateway.get(f"/executions/{execution_id}").json()
        return ex if ex["status"] in TERMINAL else None

    ex = eventually(finished, 30, what="the running execution finished")
    assert ex["status"] == "failed"
    assert "lost the controller while its program ran" in ex["error"]["message"]
    assert "unreachable" in ex["error"]["message"]
    assert ex["final_state"] is None  # no old reading stands in for the arm's end state
    assert "controller unreachable" in [event["event"] for event in ex["timeline"]]
    healthy.rtde.start()
    reachable(healthy)
    # The program went on on the controller (the backend cannot know): stopped here so the next test finds it idle.
    assert healthy.gateway.post("/stop").status_code == 200
    assert healthy.gateway.post("/unlock").status_code == 200
    eventually(lambda: program_running(healthy) is False, 30, what="the program stopped on the arm")


def test_a_secondary_link_that_goes_silent_or_away_reads_unreachable_and_programs_run_once_it_is_back(
    healthy: Link,
) -> None:
    """Programs go out and their key messages come back on the secondary interface: while it is down the
    gateway is not ready and takes no job, and the backend makes the connection again by itself."""
    healthy.secondary.hold()
    assert_down_naming(healthy, "secondary-interface", healthy.secondary.port)
    healthy.secondary.release()
    reachable(healthy)
    healthy.secondary.kill()
    assert "secondary-interface" in unreachable(healthy)["detail"]
    assert healthy.gateway.get("/ready").status_code == 503
    refused = submit(healthy, {"kind": "urscript", "script": "set_digital_out(3, True)\n"})
    assert refused.status_code == 503 and refused.json()["errors"][0]["field"] == "backend"
    healthy.secondary.start()
    reachable(healthy)
    eventually(lambda: healthy.gateway.get("/ready").status_code == 200, 15, what="ready again")
    # the new connection carries a program out and its key messages back
    response = submit(healthy, {"kind": "urscript", "script": "set_digital_out(3, True)\n"})
    assert response.status_code == 202, response.text
    execution_id = response.json()["id"]

    def finished() -> dict[str, Any] | None:
        ex: dict[str, Any] = healthy.gateway.get(f"/executions/{execution_id}").json()
        return ex if ex["status"] in TERMINAL else None

    ex = eventually(finished, 60, what="the program sent after the reconnection finished")
    assert ex["status"] == "succeeded", ex["error"]
    assert eventually(lambda: reachable(healthy)["robot"]["digital_out"][3], 15, what="digital out 3 set on the arm")
