"""What every robot backend offers the gateway: the ``RobotBackend`` protocol.

A backend executes a ``Plan`` (motion primitives from the cell planner), reports the cell's state, stops and
unlocks the arm. What it can do beyond that it says in its ``capabilities``: the job kinds it runs and the
twin-only features (``reset``, ``devices``, ``camera``); the gateway answers 409 for the others, and a backend
asked for one raises ``Unsupported``.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, Protocol

from pydantic import Field

from labpour.core.contracts.common import WireModel
from labpour.core.contracts.gateway import CellState, ExecutionError, ExecutionStatus
from labpour.gateway.cell import Cell, CellError
from labpour.gateway.executions import JobOutcome
from labpour.gateway.primitives import Plan

Feature = Literal["reset", "devices", "camera"]
JOB_KINDS = frozenset({"urscript", "pour", "pick_place", "empty", "device"})


class Unsupported(CellError):
    """The backend does not offer this (a 409 naming the backend)."""

    def __init__(self, message: str) -> None:
        super().__init__(message, "backend", 409)


class RobotUnreachable(CellError):
    """The backend has no fresh reading of the arm (a 503 naming the backend): it reports no state rather than
    an old one, and a job that runs meanwhile fails."""

    def __init__(self, message: str) -> None:
        super().__init__(message, "backend", 503)


@dataclass(frozen=True)
class Capabilities:
    job_kinds: frozenset[str]
    features: frozenset[Feature]


class EventLog(Protocol):
    """A timeline event of the running execution, at the backend's present controller time."""

    def __call__(self, event: str, **detail: Any) -> None: ...


@dataclass
class RunContext:
    """One execution as a backend runs it: its id and kind, the seed of its simulated variations, the
    timeline recorder (``record(event, t_sim, **detail)``), and the event ``POST /stop`` sets while it runs."""

    execution_id: str
    kind: str
    seed: int
    record: Callable[..., None]
    stop_requested: threading.Event


class StopReply(WireModel):
    """``POST /stop``'s answer (fields a backend does not report are left out)."""

    safety_mode: str | None = Field(None, description="The twin's safety mode after the stop.")
    controller: str | None = Field(None, description="The UR controller's dashboard reply.")
    aborted_queued: list[str] = Field([], description="Queued executions the stop aborted.")


class UnlockReply(WireModel):
    """``POST /unlock``'s answer (fields a backend does not report are left out)."""

    released: bool | None = Field(None, description="Whether the twin was in a protective stop it released.")
    safety_mode: str | None = None
    controller: str | None = Field(None, description="The UR controller's dashboard reply.")


class RobotBackend(Protocol):
    name: str
    description: str  # how problems name what the gateway drives, e.g. "the twin", "a real UR (10.0.0.5)"
    capabilities: Capabilities
    cell: Cell  # the cell model the planner plans against

    def execute(self, plan: Plan, run: RunContext) -> JobOutcome: ...

    def state(self) -> CellState: ...

    def stop(self, reason: str) -> StopReply: ...

    def unlock(self) -> UnlockReply: ...

    def reset(self, seed: int | None, liquid_ml: dict[str, float]) -> int:
        """Back to the cell's start conditions; returns the seed now in use."""
        ...

    def devices_state(self) -> dict[str, dict[str, Any]]: ...

    def unreachable_reason(self) -> str | None:
        """Why the backend cannot read the arm now (``state()`` raises ``RobotUnreachable``), or None."""
        ...

    def close(self) -> None: ...


def failed(
    message: str,
    final_state: CellState | None,
    *,
    status: ExecutionStatus = "failed",
    line: int | None = None,
    column: int | None = None,
    simulated_s: float = 0.0,
) -> JobOutcome:
    return JobOutcome(
        status=status,
        error=ExecutionError(message=message, line=line, column=column),
        final_state=final_state,
        simulated_s=simulated_s,
    )
