"""The operator console: a page at ``/console`` that a person at the cell uses beside the LIMS.

Static HTML, CSS and plain JavaScript shipped in ``static/`` (no build step, no template engine): the page
draws everything from the orchestrator's public API, the same routes a LIMS uses, so it shows nothing the
API does not. The router adds only what the page cannot get there:

- ``GET /console`` and ``GET /console/static/{name}``: the page and its files;
- ``GET /console/answers``: what an operator can answer to each ``waitingForOperator`` reason (``answers.py``);
- ``GET /console/cell``: the arm's state and safety status, read from the robot gateway (read-only);
- ``GET /console/runs/{run_id}/images``: the images a run recorded, by step, including those of a step that
  failed (a camera view that disagreed with the record has no step result to name it);
- ``POST /console/session``: 204 when the bearer token is accepted (the kit's auth guards it as any write),
  so the page can ask for a token before it shows anything.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Response
from fastapi.responses import FileResponse

from labpour.core.app import problem_responses
from labpour.core.clients import ServiceError
from labpour.core.clients import gateway as gw
from labpour.core.problems import ProblemError
from labpour.orchestrator.api.deps import HandlersDep, StoreDep
from labpour.orchestrator.api.routes import found_or_404
from labpour.orchestrator.console.answers import OPERATOR_ANSWERS, answer_for
from labpour.orchestrator.store import RunRow

STATIC_DIR = Path(__file__).parent / "static"
STATIC_FILES = {"console.js": "text/javascript", "console.css": "text/css"}
# What the console shows of the gateway's state: the arm, not the twin's true volumes (the inventory's are the
# orchestrator's beliefs, and the page shows those).
ROBOT_FIELDS = (
    "robot_mode",
    "safety_mode",
    "stop_reason",
    "program_running",
    "held_object",
    "gripper_position_mm",
    "speed_factor",
    "joints",
    "tcp_pose",
)

router = APIRouter(tags=["console"])


@router.get("/console", response_class=FileResponse, summary="The operator console (HTML page)")
def console_page() -> FileResponse:
    return FileResponse(STATIC_DIR / "index.html", media_type="text/html", headers={"Cache-Control": "no-cache"})


@router.get(
    "/console/static/{name}",
    response_class=FileResponse,
    summary="The console's script and style",
    responses=problem_responses(404),
)
def console_static(name: str) -> FileResponse:
    if name not in STATIC_FILES:
        raise ProblemError(404, f"No console file {name!r}", field="path.name")
    return FileResponse(STATIC_DIR / name, media_type=STATIC_FILES[name], headers={"Cache-Control": "no-cache"})


@router.get("/console/answers", summary="What an operator can answer to each waitingForOperator reason")
def console_answers() -> dict[str, Any]:
    return {"answers": [a.as_json() for a in OPERATOR_ANSWERS]}


@router.get(
    "/console/cell",
    summary="The arm's state and safety status, from the robot gateway (read-only)",
    responses=problem_responses(503),
)
async def console_cell(handlers: HandlersDep) -> dict[str, Any]:
    try:
        state = await handlers.gateway.send(gw.state())
    except ServiceError as exc:
        raise ProblemError(503, f"Robot gateway unavailable: {exc}") from exc
    robot = state.get("robot", {}) if isinstance(state, dict) else {}
    return {
        "robot": {k: robot.get(k) for k in ROBOT_FIELDS},
        "simulated_s": state.get("simulated_s"),
        "backend": state.get("backend", "twin"),
    }


# The step handlers name a run's images after the step that took them: "<index, 3 digits>-<what>.png".
IMAGE_NAME = re.compile(r"^(\d{3})-([\w.-]+)\.png$")


@router.get(
    "/console/runs/{run_id}/images",
    summary="The images a run recorded, by step (failed steps' included)",
    responses=problem_responses(404),
)
def console_run_images(run_id: str, store: StoreDep, handlers: HandlersDep) -> dict[str, Any]:
    with store.read() as session:
        found_or_404(session.get(RunRow, run_id), f"No run {run_id}", field="path.run_id")
    folder = handlers.images_dir / run_id
    names = sorted(p.name for p in folder.glob("*.png")) if folder.is_dir() else []
    images = []
    for name in names:
        match = IMAGE_NAME.match(name)
        if match:
            images.append({"step_index": int(match.group(1)), "what": match.group(2), "url": f"/runs/{run_id}/images/{name}"})
    return {"images": images}


@router.post(
    "/console/session",
    status_code=204,
    response_class=Response,
    summary="204 when the presented bearer token is accepted (or none is configured); else 401",
)
def console_session() -> Response:
    return Response(status_code=204)


__all__ = ["OPERATOR_ANSWERS", "answer_for", "router"]
