"""Helpers of the end-to-end tests: the orchestrator on the live stack, the twin at max speed."""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from labpour.core.stack import Stack, StackError
from labpour.core.testing import eventually

TERMINAL = {"finishedSuccessfully", "finishedWithError", "cancelled"}
# How often a test asks for a run it waits for. The statuses waited for last until someone acts, so a slow poll
# loses nothing but its interval; each poll is a GET /runs/{id} the orchestrator answers with every step, and at
# ten a second those took the cores the services under test needed.
RUN_POLL_S = 0.5


class Cell:
    """The public APIs a LIMS and a lab person use: the orchestrator's, and the gateway's for the truth."""

    def __init__(self, stack: Stack) -> None:
        self.stack = stack
        self.orchestrator = httpx.Client(base_url=stack.config.url("orchestrator"), timeout=30.0)
        self.gateway = httpx.Client(base_url=stack.config.url("robot-gateway"), timeout=30.0)

    def reset(self, seed: int | None = None) -> None:
        """The cell back at the paper's start conditions, and the orchestrator's record with it; ``seed`` (if
        given) fixes the twin's per-pour variations, so a run's pours are the same every time."""
        for run in self.orchestrator.get("/runs", params={"limit": 500}).json()["runs"]:
            if run["status"] == "waitingForOperator":
                self.orchestrator.post(f"/runs/{run['run_id']}/abort", json={"note": "test reset"})
            elif run["status"] not in TERMINAL:
                self.orchestrator.post(f"/runs/{run['run_id']}/cancel")
                self.wait(run["run_id"], TERMINAL, timeout_s=300)
        reply = self.gateway.post("/reset", json={"seed": seed} if seed is not None else None)
        assert reply.status_code == 200, reply.text
        reply = self.orchestrator.post("/inventory/sync")
        assert reply.status_code == 200, reply.text

    def start(self, workflow: str, **body: Any) -> str:
        reply = self.orchestrator.post("/runs", json={"workflow": workflow, **body})
        assert reply.status_code == 202, reply.text
        return str(reply.json()["run_id"])

    def run(self, run_id: str) -> dict[str, Any]:
        return dict(self.orchestrator.get(f"/runs/{run_id}").json())

    def wait(self, run_id: str, statuses: set[str], timeout_s: float = 600.0) -> dict[str, Any]:
        """The run once its status is one of ``statuses`` (an orchestrator restarting counts as not yet)."""

        def reached() -> dict[str, Any] | None:
            run = self.run(run_id)
            return run if run["status"] in statuses else None

        return eventually(
            reached, timeout_s, what=f"run {run_id} in {sorted(statuses)}", interval_s=RUN_POLL_S, ignoring=(httpx.HTTPError,)
        )

    def wait_step(self, run_id: str, predicate: Any, timeout_s: float = 600.0) -> dict[str, Any]:
        """The run once one of its steps matches ``predicate``; fails at once if the run ends first."""

        def matched() -> dict[str, Any] | None:
            run = self.run(run_id)
            if any(predicate(s) for s in run["steps"]):
                return run
            assert run["status"] not in TERMINAL, f"run {run_id} ended ({run['status']}) before a step matched"
            return None

        return eventually(matched, timeout_s, what=f"a step of {run_id} matching")

    def truth(self) -> dict[str, Any]:
        return dict(self.gateway.get("/state").json())

    def executions_of(self, run: dict[str, Any]) -> dict[str, dict[str, Any]]:
        """Gateway execution per physical step key, looked up by the key the orchestrator used."""
        found = {}
        for step in run["steps"]:
            if step["execution_id"] is None:
                continue
            key = step["idempotency_key"]
            reply = self.gateway.get("/executions", params={"idempotency_key": key})
            assert reply.status_code == 200, (key, reply.text)
            found[key] = reply.json()
        return found

    def close(self) -> None:
        self.orchestrator.close()
        self.gateway.close()


class PlannerOptionalStack(Stack):
    """The stack, usable while the planner answers 503 (it does until its simulation pool is there):
    workflow A and the failure tests plan no pours; the tests of B and C then fail on the planner's reply."""

    planner_unready: str | None = None

    def wait_ready(self, name: str, deadline: float) -> None:
        if name == "pour-planner" and self.planner_unready is not None:
            return
        try:
            super().wait_ready(name, deadline)
        except StackError as exc:
            if name != "pour-planner" or "exited" in str(exc):
                raise
            self.planner_unready = str(exc).splitlines()[0]


def start_stopped(stack: Stack) -> None:
    """Start the services that are not running and wait for them to be ready."""
    stack.up()


def kill(cell: Cell, service: str) -> None:
    """The service's process group killed (SIGKILL), and gone."""
    pid = cell.stack.running_pid(service)
    assert pid is not None
    os.killpg(pid, signal.SIGKILL)
    eventually(lambda: cell.stack.running_pid(service) is None, 10, what=f"{service} gone")


SERVICE_TIMEOUT_SETTING = "LABPOUR_ORCHESTRATOR_SERVICE_TIMEOUT_S"
# The orchestrator's timeout of one call to another service. The workflow tests run with a generous one: on a
# busy machine a camera call or a plan can take seconds, and a timeout would stop a run that should succeed. The
# failure tests (those using ``failure_timeouts``) run with a short one, so that a dependency that hangs reaches
# the operator in seconds.
WORKFLOW_SERVICE_TIMEOUT_S = 30.0
FAILURE_SERVICE_TIMEOUT_S = 3.0
# Short backoffs and few retries: a dependency that is down reaches the operator in seconds.
ORCHESTRATOR_ENV = {
    SERVICE_TIMEOUT_SETTING: str(WORKFLOW_SERVICE_TIMEOUT_S),
    "LABPOUR_ORCHESTRATOR_STEP_BACKOFF_S": "0.2",
    "LABPOUR_ORCHESTRATOR_SERVICE_RETRIES": "2",
}


def orchestrator_restarted_with(stack: Stack, setting: str, value: str) -> None:
    """The live orchestrator restarted with ``setting`` at ``value`` (kept for later restarts)."""
    env = stack.extra_env.setdefault("orchestrator", {})
    if env.get(setting) == value:
        return
    env[setting] = value
    pid = stack.running_pid("orchestrator")
    if pid is not None:
        os.killpg(pid, signal.SIGKILL)
        eventually(lambda: stack.running_pid("orchestrator") is None, 10, what="orchestrator gone")
    start_stopped(stack)


@pytest.fixture(scope="session")
def orchestrated_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """The four services as processes on free ports, the twin at max speed, for the workflow tests."""
    from tests.conftest import stack_on_free_ports

    base = stack_on_free_ports(
        tmp_path_factory.mktemp("orchestrated"),
        {
            "robot-gateway": {"LABPOUR_GATEWAY_SPEED_FACTOR": os.environ.get("LABPOUR_TEST_SPEED", "max")},
            "orchestrator": ORCHESTRATOR_ENV,
        },
    )
    stack = PlannerOptionalStack(base.config, extra_env=base.extra_env)
    try:
        start_stopped(stack)
        yield stack
    finally:
        stack.down()


@pytest.fixture(scope="module")
def failure_timeouts(orchestrated_stack: Stack) -> Iterator[None]:
    """The orchestrator with the failure tests' short service timeout for one module's tests, then the
    workflow tests' generous one again."""
    orchestrator_restarted_with(orchestrated_stack, SERVICE_TIMEOUT_SETTING, str(FAILURE_SERVICE_TIMEOUT_S))
    yield
    orchestrator_restarted_with(orchestrated_stack, SERVICE_TIMEOUT_SETTING, str(WORKFLOW_SERVICE_TIMEOUT_S))


@pytest.fixture
def cell(orchestrated_stack: Stack) -> Iterator[Cell]:
    c = Cell(orchestrated_stack)
    c.reset()
    yield c
    c.close()
