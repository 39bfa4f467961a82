"""The robot gateway's HTTP app: jobs on the twin (or a real UR), state, camera and devices."""

from __future__ import annotations

import io
import json
import logging
import math
import threading
import zlib
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from fastapi import APIRouter, FastAPI, Header, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, Response
from pydantic import Field

from labpour.core.app import create_app as create_service_app
from labpour.core.app import problem_responses
from labpour.core.conditional import IF_NONE_MATCH, NOT_MODIFIED_RESPONSE, conditional_json, etag_of
from labpour.core.containers import get_container
from labpour.core.contracts.common import WireModel, WireRequest
from labpour.core.contracts.gateway import CellState, ExecuteRequest, Execution, Job
from labpour.core.problems import ProblemError
from labpour.gateway import __version__
from labpour.gateway.backends import create_backend
from labpour.gateway.backends.base import (
    Feature,
    RobotBackend,
    RobotUnreachable,
    RunContext,
    StopReply,
    UnlockReply,
    failed,
)
from labpour.gateway.cell import CellError
from labpour.gateway.executions import ExecutionStore, Executor, JobOutcome, KeyConflict, Recorder
from labpour.gateway.motion import MotionError, TwinError
from labpour.gateway.planner import ArmAt, CellPlanner
from labpour.gateway.settings import GatewaySettings
from labpour.gateway.urscript import ScriptError

if TYPE_CHECKING:
    from labpour.render import RenderResult

SERVICE_NAME = "robot-gateway"
log = logging.getLogger("labpour.gateway")
router = APIRouter()


def _gateway(request: Request) -> Gateway:
    gateway: Gateway = request.app.state.gateway
    return gateway


CameraKey = tuple[str, float, int, float, int]


class Gateway:
    """Everything the routes use: the backend, the cell planner, the execution store and queue."""

    def __init__(self, settings: GatewaySettings) -> None:
        self.settings = settings
        self.backend: RobotBackend = create_backend(settings)
        self.planner = CellPlanner(self.backend.cell, seed=settings.seed)
        self.store = ExecutionStore(Path(settings.state_dir) / f"{SERVICE_NAME}.sqlite3")
        recovered = self.store.recover()
        if recovered:
            log.warning("executions left unfinished by the last process marked aborted: %s", recovered)
        self.executor = Executor(self.store, self.run_job)
        self.camera_cache: dict[CameraKey, RenderResult] = {}

    def close(self) -> None:
        # Stop the arm first: the running execution ends (aborted) before the queue's worker is joined.
        self.executor.abort_queued("gateway shutting down")
        try:
            self.backend.stop("gateway shutting down")
        except OSError as exc:  # a controller that went away needs no stopping
            log.warning("could not stop the arm on shutdown: %s", exc)
        self.executor.close()
        self.backend.close()
        self.store.close()

    def require(self, feature: Feature, what: str) -> None:
        if feature not in self.backend.capabilities.features:
            raise ProblemError(
                409, f"{what} is served by the twin only; this gateway drives {self.backend.description}", field="backend"
            )

    def validate(self, job: Job) -> None:
        if job.kind not in self.backend.capabilities.job_kinds:
            raise CellError(f"job kind {job.kind!r} is not available with {self.backend.description}", "body.job.kind", 409)
        self.planner.validate(job)

    # ---- running one execution (executor thread) -----------------------------------------------------
    def run_job(self, ex: Execution, job_body: dict[str, Any], record: Recorder, stop_requested: threading.Event) -> JobOutcome:
        job = ExecuteRequest.model_validate({"job": job_body}).job
        run = RunContext(
            execution_id=ex.id,
            kind=ex.kind,
            record=record,
            stop_requested=stop_requested,
            seed=self.settings.seed * 100_003 + zlib.crc32(ex.id.encode()) % 100_000,
        )
        try:
            robot = self.backend.state().robot
            plan = self.planner.plan(job, ArmAt(np.array(robot.joints), robot.gripper_position_mm))
        except (TwinError, ScriptError) as exc:  # the cell is not as the job needs it: nothing moved
            message = getattr(exc, "message", None) or str(exc)
            record("started", 0.0, kind=ex.kind)
            record("failed", 0.0, reason=message)
            return failed(message, self._final_state())
        except OSError as exc:
            return failed(f"controller connection: {exc}", None)
        return self.backend.execute(plan, run)

    def _final_state(self) -> CellState | None:
        try:
            return self.backend.state()
        except (TwinError, OSError):
            return None


# ---- routes ---------------------------------------------------------------------------------------


def _cell_problem(exc: CellError) -> ProblemError:
    return ProblemError(exc.status, str(exc), field=exc.field)


async def _cell_state(gw: Gateway) -> CellState:
    """The backend's state; a 503 naming ``backend`` while it has no fresh reading of the arm."""
    try:
        return await run_in_threadpool(gw.backend.state)
    except RobotUnreachable as exc:
        raise _cell_problem(exc) from None


@router.post(
    "/execute",
    status_code=202,
    response_model=Execution,
    summary="Queue a job (idempotent by key)",
    responses=problem_responses(503),
)
async def execute(
    body: ExecuteRequest, request: Request, idempotency_key: str | None = Header(None, alias="Idempotency-Key")
) -> JSONResponse:
    gw = _gateway(request)
    if not idempotency_key:
        raise ProblemError(400, "Idempotency-Key header is required for POST /execute", field="header.Idempotency-Key")
    if len(idempotency_key) > 255:
        raise ProblemError(400, "Idempotency-Key is longer than 255 characters", field="header.Idempotency-Key")
    existing = gw.store.by_key(idempotency_key)
    job_dict = body.model_dump(mode="json")["job"]
    if existing is None:
        robot = (await _cell_state(gw)).robot
        if robot.safety_mode != "NORMAL":
            raise ProblemError(
                409,
                f"{robot.stop_reason or 'protective stop'}: POST /unlock first",
                field="body.job",
                safety_mode=robot.safety_mode,
            )
        try:
            await run_in_threadpool(gw.validate, body.job)
        except ScriptError as exc:
            raise ProblemError(
                422, f"URScript error: {exc.message}", field="body.job.script", line=exc.line, column=exc.column
            ) from None
        except CellError as exc:
            raise _cell_problem(exc) from None
        except MotionError as exc:
            raise ProblemError(422, str(exc), field="body.job") from None
    try:
        ex, created = gw.store.create(idempotency_key, job_dict, body.job.kind)
    except KeyConflict as exc:
        raise ProblemError(
            409,
            "Idempotency-Key was already used with a different job",
            field="header.Idempotency-Key",
            execution_id=exc.execution.id,
        ) from None
    if created:
        gw.executor.submit(ex)
        request.app.state.executions_counter.labels(body.job.kind).inc()
    else:
        ex = gw.executor.position(ex)
    return JSONResponse(ex.model_dump(mode="json"), status_code=202, headers={"Location": f"/executions/{ex.id}"})


# The two reads below are plain functions: FastAPI runs them in its threadpool, so the event loop
# never waits on the execution store's SQLite.
@router.get(
    "/executions/{execution_id}",
    response_model=Execution,
    summary="One execution",
    responses={**NOT_MODIFIED_RESPONSE, **problem_responses(404)},
)
def get_execution(execution_id: str, request: Request, if_none_match: str | None = Header(None, alias=IF_NONE_MATCH)) -> Response:
    """Carries an ``ETag``; sent back as ``If-None-Match`` it gets 304 while the execution is unchanged."""
    gw = _gateway(request)
    ex = gw.store.get(execution_id)
    if ex is None:
        raise ProblemError(404, f"no execution {execution_id!r}", field="path.execution_id")
    body = gw.executor.position(ex).model_dump_json().encode()
    return conditional_json(body, etag_of(body), if_none_match)


@router.get(
    "/executions",
    summary="Execution by Idempotency-Key, or the latest executions",
    response_model=Execution | list[Execution],
    responses=problem_responses(404),
)
def list_executions(
    request: Request, idempotency_key: str | None = Query(None), limit: int = Query(50, ge=1, le=1000)
) -> Execution | list[Execution]:
    gw = _gateway(request)
    if idempotency_key is not None:
        ex = gw.store.by_key(idempotency_key)
        if ex is None:
            raise ProblemError(404, "no execution with this Idempotency-Key", field="query.idempotency_key")
        return gw.executor.position(ex)
    return [gw.executor.position(e) for e in gw.store.list(limit)]


@router.post(
    "/stop",
    summary="Protective stop: abort the running and queued executions",
    response_model=StopReply,
    response_model_exclude_none=True,
)
async def stop(request: Request) -> StopReply:
    gw = _gateway(request)
    aborted = gw.executor.stop("aborted by POST /stop (protective stop)")
    reply = await run_in_threadpool(gw.backend.stop, "requested by POST /stop")
    reply.aborted_queued = aborted
    return reply


@router.post("/unlock", summary="Release a protective stop", response_model=UnlockReply, response_model_exclude_none=True)
async def unlock(request: Request) -> UnlockReply:
    return await run_in_threadpool(_gateway(request).backend.unlock)


class ResetRequest(WireRequest):
    seed: int | None = Field(
        None,
        ge=0,
        le=2**31 - 1,
        description="New seed of the twin's per-pour variations "
        "(default: keep the current one, so the same pours repeat after a reset).",
    )
    liquid_ml: dict[str, float] = Field(
        {},
        description="Start volumes by object name instead of the cell file's "
        "(a scenario, e.g. a full media bottle); each within its container's "
        "capacity.",
        examples=[{"media_bottle": 500.0}],
    )


class ResetResponse(WireModel):
    reset: bool
    seed: int
    state: CellState


@router.post(
    "/reset", summary="Back to the cell's start conditions", response_model=ResetResponse, responses=problem_responses(409, 422)
)
async def reset(request: Request, body: ResetRequest | None = None) -> ResetResponse:
    gw = _gateway(request)
    gw.require("reset", "POST /reset")
    if gw.executor.busy:
        raise ProblemError(409, "an execution is running or queued; POST /stop first", field="body")
    liquid = body.liquid_ml if body else {}
    start_objects = {spec["name"]: spec for spec in gw.backend.cell.data["objects"]}
    for name, volume in liquid.items():
        if name not in start_objects:
            raise ProblemError(
                422, f"no container named {name!r} in the cell; known: {sorted(start_objects)}", field=f"body.liquid_ml.{name}"
            )
        capacity = get_container(start_objects[name]["container"]).capacity_ml
        if not 0.0 <= volume <= capacity:
            raise ProblemError(
                422,
                f"{volume} mL is outside 0–{capacity:.0f} mL, the capacity of {name} ({start_objects[name]['container']})",
                field=f"body.liquid_ml.{name}",
            )
    seed = await run_in_threadpool(gw.backend.reset, body.seed if body else None, liquid)
    return ResetResponse(reset=True, seed=seed, state=await _cell_state(gw))


@router.get(
    "/state",
    summary="Robot, gripper, held object and every container's liquid",
    response_model=CellState,
    responses=problem_responses(503),
)
async def state(request: Request) -> CellState:
    # No ETag: the state is a live reading (the twin's clock, a bottle warming on the heater), so no
    # two readings are equal; it is read in the threadpool. A 503 while the arm cannot be read: never an old reading.
    return await _cell_state(_gateway(request))


@router.get("/cell", summary="Named locations, objects, TCP offset and pour start poses")
async def cell(request: Request) -> dict[str, Any]:
    model = _gateway(request).backend.cell
    with model.lock:
        return model.describe()


@router.get("/devices", summary="Devices, their state and operations")
async def devices(request: Request) -> dict[str, dict[str, Any]]:
    gw = _gateway(request)
    gw.require("devices", "GET /devices")
    return gw.backend.devices_state()


@router.get(
    "/camera",
    summary="PNG of a container from the cell camera (shared renderer)",
    responses={200: {"content": {"image/png": {}}}},
)
async def camera(
    request: Request,
    target: str | None = Query(None),
    depth: bool = Query(False),
    view: int = Query(
        1,
        ge=1,
        le=8,
        description="Which view: 1 as mounted; each further view sees the container turned another 90° about its axis.",
    ),
) -> Response:
    gw = _gateway(request)
    gw.require("camera", "GET /camera")
    model = gw.backend.cell
    with model.lock:
        name = target or model.location_occupant("flask_holder") or "media_bottle"
        obj = model.objects.get(name)
        if obj is None or obj.container is None:
            raise ProblemError(422, f"no container named {name!r} in the cell", field="query.target")
        volume = obj.liquid_ml
        container = obj.container_name
        location = obj.location
        # The camera looks down on the opening from its mount; the distance is the real one.
        opening = model.object_pose(obj).act(np.array(obj.container.opening.centre))
    mount = model.data["camera"]
    distance = min(max(float(mount["distance_m"]), 0.05), 0.6)
    elevation = float(mount["elevation_deg"])
    # A fixed camera sees the same bench, lamp and vessel every time: the scene is the object's, drawn once from
    # the twin's seed; between photos only the fill changes.
    seed = (gw.settings.seed * 7919 + sum(map(ord, name)) * 131) % (2**31)
    from labpour.render import render_container_view

    # The camera is fixed on its post, aimed at the middle of the container in front of it; the container stands
    # at whatever turn it was put down with.
    # A second view (the paper averaged two) sees it from another side, as if the robot had turned it.
    azimuth = float(mount["azimuth_deg"]) + 90.0 * (view - 1)
    cache_key = (container, round(volume, 3), seed, distance, view)
    result = gw.camera_cache.get(cache_key)
    if result is None:  # the same scene renders the same image: keep the last few (renders take seconds)
        result = await run_in_threadpool(
            render_container_view,
            container,
            volume,
            seed=seed,
            distance_m=distance,
            method=gw.settings.camera_method,
            spp=gw.settings.camera_spp,
            elevation_deg=elevation,
            azimuth_deg=azimuth,
            look_at=(0.0, 0.0, 0.5 * obj.container.rim_height_m),
            backdrop=mount.get("backdrop"),
        )
        gw.camera_cache[cache_key] = result
        while len(gw.camera_cache) > 16:
            gw.camera_cache.pop(next(iter(gw.camera_cache)))
    from PIL import Image

    buf = io.BytesIO()
    if depth:
        mm = np.clip(np.nan_to_num(result.depth) * 1000.0, 0, 65535).astype(np.uint16)
        Image.fromarray(mm).save(buf, format="PNG")
    else:
        Image.fromarray(result.rgb).save(buf, format="PNG")
    intr = result.intrinsics
    headers = {
        "X-Target": name,
        "X-Container": container,
        "X-Location": location,
        "X-View": str(view),
        "X-True-Volume-ml": f"{volume:.3f}",
        "X-Camera-Distance-m": f"{distance:.3f}",
        "X-Camera-Pose": json.dumps([[round(v, 7) for v in row] for row in result.camera_pose.to_list()]),
        "X-Opening-Position": ",".join(f"{v:.4f}" for v in opening),
        "X-Intrinsics": ",".join(f"{getattr(intr, k):.4f}" for k in ("fx", "fy", "cx", "cy"))
        if not math.isnan(getattr(intr, "fx", float("nan")))
        else "",
    }
    if depth:
        headers["X-Depth-Units"] = "mm"
    return Response(buf.getvalue(), media_type="image/png", headers=headers)


def create_app(settings: GatewaySettings | None = None) -> FastAPI:
    settings = settings or GatewaySettings()
    settings.speed()  # fail at start-up on a bad speed factor

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.gateway = await run_in_threadpool(Gateway, settings)
        try:
            yield
        finally:
            await run_in_threadpool(app.state.gateway.close)

    def backend_ready(app: FastAPI) -> str | None:
        gw: Gateway | None = getattr(app.state, "gateway", None)
        if gw is None:
            return "backend not started"
        return gw.backend.unreachable_reason()

    app = create_service_app(
        name=SERVICE_NAME,
        version=__version__,
        settings=settings,
        routers=[router],
        lifespan=lifespan,
        readiness=[backend_ready],
        description="Robot gateway: a UR5e twin behind UR's own protocols, with an HTTP job API",
    )
    app.state.executions_counter = app.state.metrics.counter("gateway_executions", "Executions accepted", ("kind",))
    return app
