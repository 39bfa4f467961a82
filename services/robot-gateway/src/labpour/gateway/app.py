"""The robot gateway's HTTP app: jobs on the twin (or a real UR), state, camera and devices."""

from __future__ import annotations

import io
import json
import logging
import math
import time
import zlib
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import APIRouter, FastAPI, Header, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, Response
from pydantic import Field

from labpour.core.app import create_app as create_service_app
from labpour.core.app import problem_responses
from labpour.core.conditional import IF_NONE_MATCH, NOT_MODIFIED_RESPONSE, conditional_json, etag_of
from labpour.core.containers import get_container
from labpour.core.contracts.common import WireRequest
from labpour.core.contracts.gateway import (
    DeviceJob,
    EmptyJob,
    ExecuteRequest,
    Execution,
    ExecutionError,
    PickPlaceJob,
    PourJob,
    ScriptJob,
)
from labpour.core.problems import ProblemError
from labpour.gateway import __version__
from labpour.gateway.cell import CellError
from labpour.gateway.executions import ExecutionStore, Executor, KeyConflict
from labpour.gateway.motion import MotionError, TwinError
from labpour.gateway.robot import ProgramAborted, ProtectiveStop
from labpour.gateway.settings import GatewaySettings
from labpour.gateway.twin import Twin
from labpour.gateway.ur_backend import URBackend
from labpour.gateway.ur_sockets import URSockets
from labpour.gateway.urscript import ScriptError

SERVICE_NAME = "robot-gateway"
log = logging.getLogger("labpour.gateway")
router = APIRouter()


def _gateway(request: Request) -> Gateway:
    return request.app.state.gateway  # type: ignore[no-any-return]


class Gateway:
    """Everything the routes use: the twin, the UR sockets, the execution store and queue."""

    def __init__(self, settings: GatewaySettings) -> None:
        self.settings = settings
        self.ur: URBackend | None = None
        self.sockets: URSockets | None = None
        if settings.backend == "ur":
            self.ur = URBackend(settings.ur_host, dashboard_port=settings.ur_dashboard_port,
                                secondary_port=settings.ur_secondary_port, rtde_port=settings.ur_rtde_port,
                                seed=settings.seed)
            self.twin = self.ur.planner  # the cell model: locations, grasps, validation
        elif settings.backend == "twin":
            self.twin = Twin(speed_factor=settings.speed(), seed=settings.seed)
        else:
            raise ValueError(f"backend must be 'twin' or 'ur', not {settings.backend!r}")
        if settings.serve_ur_sockets and self.ur is None:
            programs = settings.state_dir / "programs"
            programs.mkdir(parents=True, exist_ok=True)
            self.sockets = URSockets(self.twin.robot, self.twin.runner, settings.ur_bind_host, {
                "dashboard": settings.dashboard_port, "primary": settings.primary_port,
                "secondary": settings.secondary_port, "realtime": settings.realtime_port,
                "rtde": settings.rtde_port}, programs)
        self.store = ExecutionStore(Path(settings.state_dir) / f"{SERVICE_NAME}.sqlite3")
        recovered = self.store.recover()
        if recovered:
            log.warning("executions left unfinished by the last process marked aborted: %s", recovered)
        self.executor = Executor(self.store, self.run_job)
        self.camera_cache: dict[tuple[Any, ...], Any] = {}

    def close(self) -> None:
        # Stop the arm first: the running execution ends (aborted) before the queue's worker is joined.
        self.executor.abort_queued("gateway shutting down")
        if self.ur is None:
            self.twin.robot.protective_stop("gateway shutting down")
            self.twin.runner.abort_current("gateway shutting down")
        self.executor.close()
        if self.sockets is not None:
            self.sockets.close()
        if self.ur is not None:
            self.ur.close()
        else:
            self.twin.close()
        self.store.close()

    def validate(self, job: Any) -> None:
        (self.ur or self.twin).validate(job)

    def state(self) -> dict[str, Any]:
        return self.ur.state() if self.ur is not None else self.twin.state()

    def twin_only(self, what: str) -> None:
        if self.ur is not None:
            raise ProblemError(409, f"{what} is served by the twin only; this gateway drives a real UR "
                                    f"({self.settings.ur_host})", field="backend")

    def run_ur_job(self, ex: Execution, job: Any, record: Any) -> dict[str, Any]:
        assert self.ur is not None
        t0 = time.monotonic()

        def log_event(event: str, **detail: Any) -> None:
            record(event, time.monotonic() - t0, **detail)

        out: dict[str, Any] = {}
        try:
            result = self.ur.run(job, log_event)
            out.update(status="succeeded", result=result, simulated_s=result.get("controller_s", 0.0))
        except TwinError as exc:
            out.update(status="failed", error=ExecutionError(message=getattr(exc, "message", None) or str(exc),
                                                             line=getattr(exc, "line", None),
                                                             column=getattr(exc, "column", None)))
        except OSError as exc:
            out.update(status="failed", error=ExecutionError(message=f"controller connection: {exc}"))
        out["final_state"] = self.ur.state()
        return out

    # ---- running one execution (executor thread) -----------------------------------------------------
    def run_job(self, ex: Execution, job_body: dict[str, Any], record: Any) -> dict[str, Any]:
        twin = self.twin
        job = ExecuteRequest.model_validate({"job": job_body}).job
        if self.ur is not None:
            return self.run_ur_job(ex, job, record)
        clock = {"t0": twin.robot.sim_time, "t1": twin.robot.sim_time}

        def log_event(event: str, **detail: Any) -> None:
            record(event, twin.robot.sim_time - clock["t0"], **detail)

        def body() -> dict[str, Any]:
            # Controller time of this execution starts when its program does (idle time before is not its own).
            clock["t0"] = twin.robot.sim_time
            log_event("started", kind=ex.kind)
            try:
                return run_kind()
            finally:
                clock["t1"] = twin.robot.sim_time

        def run_kind() -> dict[str, Any]:
            if not isinstance(job, DeviceJob):  # devices work during a protective stop; the arm does not
                twin.robot.ensure_can_move()
            if isinstance(job, ScriptJob):
                return twin.run_script(job, log_event)
            if isinstance(job, PickPlaceJob):
                return twin.run_pick_place(job, log_event)
            if isinstance(job, PourJob):
                return twin.run_pour(job, log_event)
            if isinstance(job, EmptyJob):
                return twin.run_empty(job, log_event)
            if isinstance(job, DeviceJob):
                return twin.run_device(job, log_event,
                                       seed=self.settings.seed * 100_003 + zlib.crc32(ex.id.encode()) % 100_000)
            raise CellError(f"unknown job kind {job_body.get('kind')}", "body.job.kind", 422)

        ambient_before = (twin.cell.ambient_received_ml, twin.cell.ambient_spilled_ml)
        handle = twin.runner.start(body, f"execution {ex.id}")
        handle.wait()
        ambient = (twin.cell.ambient_received_ml - ambient_before[0], twin.cell.ambient_spilled_ml - ambient_before[1])
        out: dict[str, Any] = {"simulated_s": round(clock["t1"] - clock["t0"], 4)}
        err = handle.error
        if err is None:
            result = handle.result or {}
            out["status"] = "succeeded"
            out["result"] = {k: v for k, v in result.items() if k not in ("poured_ml", "spilled_ml")}
            if "poured_ml" in result:
                out["poured_ml"] = round(float(result["poured_ml"]), 4)
                out["spilled_ml"] = round(float(result["spilled_ml"]), 4)
            elif ambient[0] > 0 or ambient[1] > 0:  # e.g. a URScript pour with an open container in the gripper
                out["poured_ml"] = round(ambient[0], 4)
                out["spilled_ml"] = round(ambient[1], 4)
            log_event("succeeded")
        else:
            aborted = isinstance(err, ProgramAborted | ProtectiveStop)
            out["status"] = "aborted" if aborted else "failed"
            line = getattr(err, "line", None)
            column = getattr(err, "column", None)
            message = getattr(err, "message", None) or str(err) or type(err).__name__
            if not isinstance(err, ScriptError | CellError | MotionError | ProgramAborted | ProtectiveStop):
                message = f"internal error in the twin: {type(err).__name__}: {err}"
            out["error"] = ExecutionError(message=message, line=line, column=column)
            log_event(out["status"], reason=message)
            pour = twin.cell.end_pour()
            if pour is not None:
                out["poured_ml"] = round(pour.received_ml, 4)
                out["spilled_ml"] = round(pour.spilled_ml, 4)
        out["final_state"] = twin.state()
        return out


# ---- routes ---------------------------------------------------------------------------------------

def _cell_problem(exc: CellError) -> ProblemError:
    return ProblemError(exc.status, str(exc), field=exc.field)


@router.post("/execute", status_code=202, response_model=Execution, summary="Queue a job (idempotent by key)")
async def execute(body: ExecuteRequest, request: Request,
                  idempotency_key: str | None = Header(None, alias="Idempotency-Key")) -> JSONResponse:
    gw = _gateway(request)
    if not idempotency_key:
        raise ProblemError(400, "Idempotency-Key header is required for POST /execute", field="header.Idempotency-Key")
    if len(idempotency_key) > 255:
        raise ProblemError(400, "Idempotency-Key is longer than 255 characters", field="header.Idempotency-Key")
    existing = gw.store.by_key(idempotency_key)
    job_dict = body.model_dump(mode="json")["job"]
    if existing is None:
        robot = gw.twin.robot
        if gw.ur is None and robot.safety_mode != "NORMAL":
            raise ProblemError(409, f"{robot.stop_reason or 'protective stop'}: POST /unlock first", field="body.job",
                               safety_mode=robot.safety_mode)
        try:
            await run_in_threadpool(gw.validate, body.job)
        except ScriptError as exc:
            raise ProblemError(422, f"URScript error: {exc.message}", field="body.job.script",
                               line=exc.line, column=exc.column) from None
        except CellError as exc:
            raise _cell_problem(exc) from None
        except MotionError as exc:
            raise ProblemError(422, str(exc), field="body.job") from None
    try:
        ex, created = gw.store.create(idempotency_key, job_dict, body.job.kind)
    except KeyConflict as exc:
        raise ProblemError(409, "Idempotency-Key was already used with a different job",
                           field="header.Idempotency-Key", execution_id=exc.execution.id) from None
    if created:
        gw.executor.submit(ex)
        request.app.state.executions_counter.labels(body.job.kind).inc()
    else:
        ex = gw.executor.position(ex)
    return JSONResponse(ex.model_dump(mode="json"), status_code=202,
                        headers={"Location": f"/executions/{ex.id}"})


# The two reads below are plain functions: FastAPI runs them in its threadpool, so the event loop
# never waits on the execution store's SQLite.
@router.get("/executions/{execution_id}", response_model=Execution, summary="One execution",
            responses={**NOT_MODIFIED_RESPONSE, **problem_responses(404)})
def get_execution(execution_id: str, request: Request,
                  if_none_match: str | None = Header(None, alias=IF_NONE_MATCH)) -> Response:
    """Carries an ``ETag``; sent back as ``If-None-Match`` it gets 304 while the execution is unchanged."""
    gw = _gateway(request)
    ex = gw.store.get(execution_id)
    if ex is None:
        raise ProblemError(404, f"no execution {execution_id!r}", field="path.execution_id")
    body = gw.executor.position(ex).model_dump_json().encode()
    return conditional_json(body, etag_of(body), if_none_match)


@router.get("/executions", summary="Execution by Idempotency-Key, or the latest executions",
            response_model=Execution | list[Execution], responses=problem_responses(404))
def list_executions(request: Request, idempotency_key: str | None = Query(None),
                    limit: int = Query(50, ge=1, le=1000)) -> Any:
    gw = _gateway(request)
    if idempotency_key is not None:
        ex = gw.store.by_key(idempotency_key)
        if ex is None:
            raise ProblemError(404, "no execution with this Idempotency-Key", field="query.idempotency_key")
        return gw.executor.position(ex)
    return [gw.executor.position(e) for e in gw.store.list(limit)]


@router.post("/stop", summary="Protective stop: abort the running and queued executions")
async def stop(request: Request) -> dict[str, Any]:
    gw = _gateway(request)
    aborted = gw.executor.abort_queued("aborted by POST /stop (protective stop)")
    if gw.ur is not None:
        reply = await run_in_threadpool(gw.ur.stop)
        return {"controller": reply, "aborted_queued": aborted}
    gw.twin.robot.protective_stop("requested by POST /stop")
    await run_in_threadpool(gw.twin.runner.abort_current, "protective stop")
    return {"safety_mode": gw.twin.robot.safety_mode, "aborted_queued": aborted}


@router.post("/unlock", summary="Release a protective stop")
async def unlock(request: Request) -> dict[str, Any]:
    gw = _gateway(request)
    if gw.ur is not None:
        return {"controller": await run_in_threadpool(gw.ur.unlock)}
    released = gw.twin.robot.unlock()
    return {"released": released, "safety_mode": gw.twin.robot.safety_mode}


class ResetRequest(WireRequest):
    seed: int | None = Field(None, ge=0, le=2**31 - 1, description="New seed of the twin's per-pour variations "
                             "(default: keep the current one, so the same pours repeat after a reset).")
    liquid_ml: dict[str, float] = Field({}, description="Start volumes by object name instead of the cell file's "
                                        "(a scenario, e.g. a full media bottle); each within its container's "
                                        "capacity.", examples=[{"media_bottle": 500.0}])


@router.post("/reset", summary="Back to the cell's start conditions")
async def reset(request: Request, body: ResetRequest | None = None) -> dict[str, Any]:
    gw = _gateway(request)
    gw.twin_only("POST /reset")
    if gw.executor.busy:
        raise ProblemError(409, "an execution is running or queued; POST /stop first", field="body")
    liquid = body.liquid_ml if body else {}
    start_objects = {spec["name"]: spec for spec in gw.twin.cell.data["objects"]}
    for name, volume in liquid.items():
        if name not in start_objects:
            raise ProblemError(422, f"no container named {name!r} in the cell; known: {sorted(start_objects)}",
                               field=f"body.liquid_ml.{name}")
        capacity = get_container(start_objects[name]["container"]).capacity_ml
        if not 0.0 <= volume <= capacity:
            raise ProblemError(422, f"{volume} mL is outside 0–{capacity:.0f} mL, the capacity of {name} "
                                    f"({start_objects[name]['container']})", field=f"body.liquid_ml.{name}")
    await run_in_threadpool(gw.twin.reset, body.seed if body else None, liquid)
    return {"reset": True, "seed": gw.twin.seed, "state": gw.twin.state()}


@router.get("/state", summary="Robot, gripper, held object and every container's liquid")
async def state(request: Request) -> dict[str, Any]:
    # No ETag: the state is a live reading (the twin's clock, a bottle warming on the heater), so no
    # two readings are equal; it is read in the threadpool.
    return await run_in_threadpool(_gateway(request).state)


@router.get("/cell", summary="Named locations, objects, TCP offset and pour start poses")
async def cell(request: Request) -> dict[str, Any]:
    twin = _gateway(request).twin
    with twin.cell.lock:
        return twin.cell.describe()


@router.get("/devices", summary="Devices, their state and operations")
async def devices(request: Request) -> dict[str, Any]:
    _gateway(request).twin_only("GET /devices")
    twin = _gateway(request).twin
    twin.update_devices()
    return twin.devices_state()


@router.get("/camera", summary="PNG of a container from the cell camera (shared renderer)",
            responses={200: {"content": {"image/png": {}}}})
async def camera(request: Request, target: str | None = Query(None), depth: bool = Query(False),
                 view: int = Query(1, ge=1, le=8, description="Which view: 1 as mounted; each further view sees the "
                                                              "container turned another 90° about its axis.")
                 ) -> Response:
    gw = _gateway(request)
    gw.twin_only("GET /camera")
    twin = gw.twin
    with twin.cell.lock:
        name = target or twin.cell.location_occupant("flask_holder") or "media_bottle"
        obj = twin.cell.objects.get(name)
        if obj is None or obj.container is None:
            raise ProblemError(422, f"no container named {name!r} in the cell", field="query.target")
        volume = obj.liquid_ml
        container = obj.container_name
        location = obj.location
        # The camera looks down on the opening from its mount; the distance is the real one.
        opening = twin.cell.object_pose(obj).act(np.array(obj.container.opening.centre))
    mount = twin.cell.data["camera"]
    distance = min(max(float(mount["distance_m"]), 0.05), 0.6)
    elevation = float(mount["elevation_deg"])
    seed = (gw.settings.seed * 7919 + sum(map(ord, name)) * 131 + int(round(volume * 10))) % (2**31)
    from labpour.render import render_container_view

    # The camera is fixed on its post, aimed at the middle of the container in front of it; the container stands
    # at whatever turn it was put down with.
    # A second view (the paper averaged two) sees it from another side, as if the robot had turned it.
    azimuth = float(mount["azimuth_deg"]) + 90.0 * (view - 1)
    cache_key = (container, round(volume, 3), seed, distance, view)
    result = gw.camera_cache.get(cache_key)
    if result is None:  # the same scene renders the same image: keep the last few (renders take seconds)
        result = await run_in_threadpool(render_container_view, container, volume, seed=seed, distance_m=distance,
                                          method=gw.settings.camera_method, spp=gw.settings.camera_spp,
                                          elevation_deg=elevation, azimuth_deg=azimuth,
                                          look_at=(0.0, 0.0, 0.5 * obj.container.rim_height_m))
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
    headers = {"X-Target": name, "X-Container": container, "X-Location": location, "X-View": str(view),
               "X-True-Volume-ml": f"{volume:.3f}", "X-Camera-Distance-m": f"{distance:.3f}",
               "X-Camera-Pose": json.dumps([[round(v, 7) for v in row] for row in result.camera_pose.to_list()]),
               "X-Opening-Position": ",".join(f"{v:.4f}" for v in opening),
               "X-Intrinsics": ",".join(f"{getattr(intr, k):.4f}" for k in ("fx", "fy", "cx", "cy"))
               if not math.isnan(getattr(intr, "fx", float("nan"))) else ""}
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

    def twin_ready(app: FastAPI) -> str | None:
        gw = getattr(app.state, "gateway", None)
        if gw is None:
            return "twin not started"
        return None

    app = create_service_app(name=SERVICE_NAME, version=__version__, settings=settings, routers=[router],
                             lifespan=lifespan, readiness=[twin_ready],
                             description="Robot gateway: a UR5e twin behind UR's own protocols, with an HTTP job API")
    app.state.executions_counter = app.state.metrics.counter("gateway_executions", "Executions accepted", ("kind",))
    return app
