"""The orchestrator's HTTP app: the LIMS API over the run store and the step engine."""

from __future__ import annotations

import asyncio
import json
from collections import OrderedDict
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Annotated, Any

from fastapi import APIRouter, FastAPI, Header, Query, Request
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError

from labpour.core.app import create_app as create_service_app
from labpour.core.clients import ServiceError
from labpour.core.contracts.orchestrator import (
    TERMINAL_STATUSES,
    Inventory,
    InventoryChange,
    InventoryCorrection,
    InventoryEntry,
    InventoryItem,
    OperatorAction,
    Run,
    RunAccepted,
    RunCreate,
    RunList,
    RunStatus,
    StepResult,
    WorkflowInfo,
    WorkflowList,
    WorkflowStep,
)
from labpour.core.contracts.planner import PlanPourResponse
from labpour.core.idempotency import IDEMPOTENCY_HEADER
from labpour.core.problems import ProblemError
from labpour.orchestrator import __version__
from labpour.orchestrator import inventory as inv
from labpour.orchestrator.belief import entered_sd_ml, unknown_fill
from labpour.orchestrator.engine import Engine
from labpour.orchestrator.settings import OrchestratorSettings
from labpour.orchestrator.steps import StepHandlers
from labpour.orchestrator.store import (
    InventoryChangeRow,
    InventoryRow,
    RunRow,
    StepRow,
    Store,
    default_database_url,
    new_id,
    utcnow,
)
from labpour.orchestrator.webhooks import WebhookSender
from labpour.orchestrator.workflows import OPERATORS, VOLUME_PARAMETERS, WORKFLOWS, Workflow

SERVICE_NAME = "orchestrator"
router = APIRouter()
# Journal internals, and the full pour plan (thousands of waypoints: GET /runs/{id}/steps/{index}/plan).
HIDDEN_RESULT_KEYS = frozenset({"job", "needs_new_key", "plan"})


# ---- views ----------------------------------------------------------------------------------------------

def run_view(session: Any, run: RunRow, engine: Engine | None = None) -> Run:
    # Plain rows, not ORM objects: this is the hot path of GET /runs/{id}.
    rows = session.execute(select(*StepRow.__table__.columns).where(StepRow.run_id == run.id)
                           .order_by(StepRow.idx)).all()
    done = sum(1 for r in rows if r.status in ("succeeded", "skipped"))
    current = next((r.step_id for r in rows if r.idx == run.current_index), None) \
        if run.status not in TERMINAL_STATUSES else None
    queue_position = None
    if run.status == "waiting":
        queue_position = int(session.scalar(select(func.count()).select_from(RunRow).where(
            RunRow.status == "waiting", RunRow.seq <= run.seq)) or 0)
    remaining = None
    if engine is not None and run.status not in TERMINAL_STATUSES:
        remaining = engine.remaining_estimate(session, run, [r.step_id for r in rows])
    return Run(
        run_id=run.id, workflow=run.workflow, flask=run.flask, parameters=run.parameters,
        callback_url=run.callback_url, status=run.status, reason=run.reason,
        progress_pct=round(100.0 * done / max(run.step_count, 1), 1), current_step=current,
        queue_position=queue_position, estimated_remaining_s=remaining,
        simulated_robot_s=round(sum(r.simulated_s or 0.0 for r in rows), 3),
        created_at=run.created_at, started_at=run.started_at, finished_at=run.finished_at,
        cancel_requested=run.cancel_requested,
        steps=[StepResult(index=r.idx, id=r.step_id, module=r.module, kind=r.kind, status=r.status,
                          attempts=r.attempts, started_at=r.started_at, finished_at=r.finished_at, wall_s=r.wall_s,
                          simulated_s=r.simulated_s, execution_id=r.execution_id,
                          idempotency_key=r.idempotency_key if r.execution_id else None,
                          result={k: v for k, v in r.result.items() if k not in HIDDEN_RESULT_KEYS},
                          error=r.error) for r in rows],
    )


def workflow_info(wf: Workflow) -> WorkflowInfo:
    return WorkflowInfo(
        id=wf.id, name=wf.name, description=wf.description, parameters=wf.parameters,
        flask_requirements=[c.describe() for c in wf.flask_requirements], modules=list(wf.modules),
        steps=[WorkflowStep(id=s.id, module=s.module, kind=s.kind, description=s.description,
                            preconditions=[c.describe() for c in s.preconditions],
                            effects=[e.describe() for e in s.effects], safe_point=s.safe_point)
               for s in wf.steps({})],
    )


def _state(request: Request) -> tuple[Store, Engine, StepHandlers]:
    return request.app.state.store, request.app.state.engine, request.app.state.handlers


def _entered_sd_ml(volume_ml: float, request: Request) -> float:
    return float(entered_sd_ml(volume_ml, request.app.state.handlers.settings.entered_volume_sd_fraction))


def _get_run(session: Any, run_id: str) -> RunRow:
    run = session.get(RunRow, run_id)
    if run is None:
        raise ProblemError(404, f"No run {run_id}", field="path.run_id")
    return run


# ---- runs ------------------------------------------------------------------------------------------------

def _flask_fits(wf: Workflow, row: InventoryRow, parameters: dict[str, Any]) -> str | None:
    for cond in wf.flask_requirements:
        actual = getattr(row, cond.attr)
        if not OPERATORS[cond.op](actual, cond.value):
            return f"{row.name}: {cond.attr} is {actual!r}, {wf.id} needs {cond.op} {cond.value!r}"
    return None


def _check_parameters(wf: Workflow, parameters: dict[str, Any], flask: InventoryRow | None) -> dict[str, Any]:
    merged = dict(parameters)
    for key, value in parameters.items():
        if key not in wf.parameters:
            known = ", ".join(wf.parameters) or "none"
            raise ProblemError(422, f"{wf.id} has no parameter {key!r} (known: {known})", field=f"body.parameters.{key}")
        if isinstance(wf.parameters[key], float | int) and (not isinstance(value, int | float) or isinstance(value, bool)):
            raise ProblemError(422, f"{key} must be a number", field=f"body.parameters.{key}")
        if isinstance(value, float | int) and value < 0:
            raise ProblemError(422, f"{key} must not be negative", field=f"body.parameters.{key}")
    full = {**wf.parameters, **merged}
    if flask is not None:
        for key in VOLUME_PARAMETERS:
            if key in full and full[key] <= 0:
                raise ProblemError(422, f"{key} must be greater than 0 mL", field=f"body.parameters.{key}")
            if key in full and flask.capacity_ml is not None and full[key] > flask.capacity_ml:
                raise ProblemError(422, f"{key} = {full[key]} mL exceeds the capacity of {flask.name} "
                                        f"({flask.container}, {flask.capacity_ml:g} mL)", field=f"body.parameters.{key}")
        added = sum(full.get(k, 0.0) for k in ("media_ml", "trypsin_ml"))
        if flask.capacity_ml is not None and added > flask.capacity_ml:
            raise ProblemError(422, f"media_ml + trypsin_ml = {added} mL exceeds the capacity of {flask.name} "
                                    f"({flask.capacity_ml:g} mL)", field="body.parameters")
    if "trypsin_ml" in full and not 1.0 <= full["trypsin_ml"] <= 10.0:
        raise ProblemError(422, "trypsin_ml must be 1–10 mL (the bottle dispenser's range)",
                           field="body.parameters.trypsin_ml")
    return merged


@router.post("/runs", status_code=202, response_model=RunAccepted, tags=["runs"],
             summary="Start a workflow run (queued until the robot is free)")
async def create_run(body: RunCreate, request: Request,
                     idempotency_key: Annotated[str | None, Header(alias=IDEMPOTENCY_HEADER)] = None) -> JSONResponse:
    store, engine, handlers = _state(request)
    wf = WORKFLOWS.get(body.workflow)
    if wf is None:
        raise ProblemError(422, f"Unknown workflow {body.workflow!r} (known: {', '.join(WORKFLOWS)})",
                           field="body.workflow")
    if idempotency_key:
        with store.read() as session:
            existing = session.scalar(select(RunRow).where(RunRow.idempotency_key == idempotency_key))
            if existing is not None:
                return _accepted(existing)
    try:
        await handlers.ensure_inventory()
    except ServiceError as exc:
        raise ProblemError(503, f"The cell's inventory is not known yet (robot gateway: {exc})") from exc
    with store.write() as session:
        if body.flask is not None:
            flask = session.get(InventoryRow, body.flask)
            if flask is None or flask.kind != "flask":
                raise ProblemError(422, f"Unknown flask {body.flask!r}", field="body.flask")
            unfit = _flask_fits(wf, flask, body.parameters)
            if unfit:
                raise ProblemError(422, f"Flask not in the state {wf.id} needs: {unfit}", field="body.flask")
        else:
            candidates = session.scalars(select(InventoryRow).where(InventoryRow.kind == "flask")
                                         .order_by(InventoryRow.location, InventoryRow.name)).all()
            flask = next((c for c in candidates if _flask_fits(wf, c, body.parameters) is None), None)
            if flask is None:
                raise ProblemError(422, f"No flask in the incubator that {wf.id} can take", field="body.flask")
        parameters = _check_parameters(wf, body.parameters, flask)
        steps = wf.steps(parameters)
        run = RunRow(id=new_id("run"), seq=store.next_run_seq(session), idempotency_key=idempotency_key,
                     workflow=wf.id, flask=flask.name, parameters=parameters, roles={},
                     callback_url=str(body.callback_url) if body.callback_url else None, status="waiting",
                     current_index=0, step_count=len(steps), cancel_requested=False, created_at=utcnow())
        session.add(run)
        session.flush()
        for idx, step in enumerate(steps):
            session.add(StepRow(run_id=run.id, idx=idx, step_id=step.id, module=step.module, kind=step.kind,
                                status="pending", attempts=0, generation=0, result={}))
        store.add_event(session, run.id, "run.queued", {"workflow": wf.id, "flask": flask.name})
    engine.wake()
    return _accepted(run)


def _accepted(run: RunRow) -> JSONResponse:
    body = RunAccepted(run_id=run.id, status=run.status, location=f"/runs/{run.id}")
    return JSONResponse(body.model_dump(), status_code=202, headers={"Location": f"/runs/{run.id}"})


@router.get("/runs/{run_id}", response_model=Run, tags=["runs"], summary="A run: state, progress, step results")
async def get_run(run_id: str, request: Request) -> Response:
    store, engine, _ = _state(request)
    cache: RunViewCache = request.app.state.run_views
    version = store.version  # read before the view is built: a change meanwhile makes the next GET rebuild
    body = cache.get(run_id, version)
    if body is None:
        with store.read() as session:
            body = run_view(session, _get_run(session, run_id), engine).model_dump_json().encode()
        cache.put(run_id, version, body)
    return Response(body, media_type="application/json")


class RunViewCache:
    """Serialized run views, valid while no event has been written since (bounded, LRU)."""

    def __init__(self, size: int = 512) -> None:
        self.size = size
        self._views: OrderedDict[str, tuple[int, bytes]] = OrderedDict()

    def get(self, run_id: str, version: int) -> bytes | None:
        hit = self._views.get(run_id)
        if hit is None or hit[0] != version:
            return None
        self._views.move_to_end(run_id)
        return hit[1]

    def put(self, run_id: str, version: int, body: bytes) -> None:
        self._views[run_id] = (version, body)
        self._views.move_to_end(run_id)
        while len(self._views) > self.size:
            self._views.popitem(last=False)


@router.get("/runs", response_model=RunList, tags=["runs"], summary="Runs, newest first, with filters")
def list_runs(request: Request, status: RunStatus | None = None, workflow: str | None = None,
              flask: str | None = None, created_after: str | None = None,
              limit: Annotated[int, Query(ge=1, le=500)] = 50, offset: Annotated[int, Query(ge=0)] = 0) -> RunList:
    store, engine, _ = _state(request)
    if workflow is not None and workflow not in WORKFLOWS:
        raise ProblemError(422, f"Unknown workflow {workflow!r}", field="query.workflow")
    query = select(RunRow)
    if status:
        query = query.where(RunRow.status == status)
    if workflow:
        query = query.where(RunRow.workflow == workflow)
    if flask:
        query = query.where(RunRow.flask == flask)
    if created_after:
        query = query.where(RunRow.created_at > created_after)
    with store.read() as session:
        total = int(session.scalar(select(func.count()).select_from(query.subquery())) or 0)
        rows = session.scalars(query.order_by(RunRow.seq.desc()).limit(limit).offset(offset)).all()
        return RunList(runs=[run_view(session, r, engine) for r in rows], total=total)


@router.post("/runs/{run_id}/cancel", response_model=Run, tags=["runs"],
             summary="Cancel: at once while queued, else at the next safe point (never mid-pour)",
             responses={409: {"description": "The run has finished"}})
def cancel_run(run_id: str, request: Request) -> Run:
    store, engine, _ = _state(request)
    with store.write() as session:
        run = _get_run(session, run_id)
        if run.status in TERMINAL_STATUSES:
            raise ProblemError(409, f"Run {run_id} has finished ({run.status}); it cannot be cancelled",
                               field="path.run_id", status_of_run=run.status)
        if not run.cancel_requested:
            run.cancel_requested = True
            store.add_event(session, run.id, "run.cancelRequested", {})
        if run.status in ("waiting", "waitingForOperator"):
            engine._finish(session, run, "cancelled", "cancelled by request")
        view = run_view(session, run, engine)
    engine.wake()
    return view


def _operator(run_id: str, request: Request, action: str, body: OperatorAction | None) -> Run:
    store, engine, _ = _state(request)
    with store.write() as session:
        run = _get_run(session, run_id)
        if run.status != "waitingForOperator":
            raise ProblemError(409, f"Run {run_id} is {run.status}; only a run waiting for an operator can be "
                                    f"{action}d", field="path.run_id", status_of_run=run.status)
        note = body.note if body else None
        (engine.resume if action == "resume" else engine.abort)(session, run, note)
        return run_view(session, run, engine)


@router.post("/runs/{run_id}/resume", response_model=Run, tags=["operator"],
             summary="Resume a run waiting for an operator (retries the step that stopped it)")
def resume_run(run_id: str, request: Request, body: OperatorAction | None = None) -> Run:
    return _operator(run_id, request, "resume", body)


@router.post("/runs/{run_id}/abort", response_model=Run, tags=["operator"],
             summary="Abort a run waiting for an operator (finishedWithError)")
def abort_run(run_id: str, request: Request, body: OperatorAction | None = None) -> Run:
    return _operator(run_id, request, "abort", body)


@router.get("/runs/{run_id}/events", tags=["runs"], summary="Server-Sent Events of a run (resumes at Last-Event-ID)",
            response_class=StreamingResponse)
async def run_events(run_id: str, request: Request,
                     last_event_id: Annotated[str | None, Header(alias="Last-Event-ID")] = None) -> StreamingResponse:
    store, _, _ = _state(request)
    with store.read() as session:
        _get_run(session, run_id)
    try:
        after = int(last_event_id) if last_event_id else 0
    except ValueError as exc:
        raise ProblemError(422, "Last-Event-ID must be an event id", field="header.Last-Event-ID") from exc

    async def stream() -> AsyncIterator[bytes]:
        nonlocal after
        idle = 0.0
        while True:
            events = store.events_after(run_id, after)
            for ev in events:
                after = ev.seq
                payload = {"seq": ev.seq, "run_id": ev.run_id, "type": ev.type, "at": ev.at, "data": ev.data}
                yield f"id: {ev.seq}\nevent: {ev.type}\ndata: {json.dumps(payload)}\n\n".encode()
            with store.read() as session:
                run = session.get(RunRow, run_id)
                finished = run is None or run.status in TERMINAL_STATUSES
            if finished and not events:
                return
            if await request.is_disconnected():
                return
            await asyncio.sleep(0.1)
            idle = 0.0 if events else idle + 0.1
            if idle >= 10.0:
                idle = 0.0
                yield b": keep-alive\n\n"

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})


@router.get("/runs/{run_id}/steps/{index}/plan", response_model=PlanPourResponse, tags=["runs"],
            summary="The full pour plan a plan step received from the planner (trajectory included)")
def step_plan(run_id: str, index: int, request: Request) -> Response:
    store, _, _ = _state(request)
    with store.read() as session:
        _get_run(session, run_id)
        row = session.get(StepRow, (run_id, index))
        if row is None or "plan" not in row.result:
            raise ProblemError(404, f"Step {index} of run {run_id} has no plan", field="path.index")
        return Response(json.dumps(row.result["plan"]).encode(), media_type="application/json")


@router.get("/runs/{run_id}/images/{name}", tags=["runs"], summary="An image a step recorded (PNG)",
            response_class=FileResponse)
def run_image(run_id: str, name: str, request: Request) -> FileResponse:
    _, _, handlers = _state(request)
    path = handlers.image_path(run_id, name)
    if path is None:
        raise ProblemError(404, f"No image {name} for run {run_id}", field="path.name")
    return FileResponse(path, media_type="image/png")


# ---- inventory -------------------------------------------------------------------------------------------

@router.get("/inventory", response_model=Inventory, tags=["inventory"],
            summary="Flasks, bottles, waste: location, contents, volume, cap")
async def get_inventory(request: Request) -> Inventory:
    store, _, handlers = _state(request)
    try:
        await handlers.ensure_inventory()
    except ServiceError as exc:
        raise ProblemError(503, f"The cell's inventory is not known yet (robot gateway: {exc})") from exc
    with store.read() as session:
        rows = session.scalars(select(InventoryRow).order_by(InventoryRow.name)).all()
        return Inventory(items=[inv.item_of(r) for r in rows])


@router.patch("/inventory/{name}", response_model=InventoryItem, tags=["inventory"],
              summary="Correct what the record says about an object (journalled)")
def correct_inventory(name: str, body: InventoryCorrection, request: Request) -> InventoryItem:
    store, _, _ = _state(request)
    changes = body.model_dump(exclude_none=True, exclude={"note"})
    if not changes:
        raise ProblemError(422, "Give at least one of volume_ml, volume_sd_ml, location, contents, capped",
                           field="body")
    if "volume_ml" in changes:
        changes.setdefault("volume_sd_ml", _entered_sd_ml(changes["volume_ml"], request))
    with store.write() as session:
        row = session.get(InventoryRow, name)
        if row is None:
            raise ProblemError(404, f"No object {name} in the inventory", field="path.name")
        if "volume_ml" in changes and row.capacity_ml is not None and changes["volume_ml"] > row.capacity_ml:
            raise ProblemError(422, f"{changes['volume_ml']} mL exceeds the capacity of {name} "
                                    f"({row.container}, {row.capacity_ml:g} mL)", field="body.volume_ml")
        if row.reserved_by:
            active = session.get(RunRow, row.reserved_by)
            if active is not None and active.status == "running":
                raise ProblemError(409, f"{name} is in use by run {row.reserved_by}; correct it when the run "
                                        "waits for an operator or has finished", field="path.name")
        inv.apply_changes(session, name, changes, "correction", body.note)
        return inv.item_of(row)


@router.put("/inventory/{name}", response_model=InventoryItem, tags=["inventory"],
            summary="Record an object a person put into the cell (or replace its record)")
def put_inventory(name: str, body: InventoryEntry, request: Request) -> InventoryItem:
    store, _, _ = _state(request)
    if not 1 <= len(name) <= 100:
        raise ProblemError(422, "name must be 1 to 100 characters", field="path.name")
    try:
        capacity = inv.capacity_ml(body.container)
    except LookupError as exc:
        raise ProblemError(422, f"Unknown container {body.container!r}", field="body.container") from exc
    if body.volume_ml is not None and body.volume_ml > capacity:
        raise ProblemError(422, f"{body.volume_ml} mL exceeds the capacity of {body.container} ({capacity:g} mL)",
                           field="body.volume_ml")
    with store.write() as session:
        row = session.get(InventoryRow, name)
        if row is not None and row.reserved_by:
            active = session.get(RunRow, row.reserved_by)
            if active is not None and active.status not in TERMINAL_STATUSES:
                raise ProblemError(409, f"{name} is in use by run {row.reserved_by}", field="path.name")
        fields = body.model_dump(exclude={"note"})
        if body.volume_ml is None:  # the camera's first estimate will set it (see belief.unknown_fill)
            unknown = unknown_fill(capacity)
            fields["volume_ml"], fields["volume_sd_ml"] = unknown.volume_ml, unknown.sd_ml
        elif fields["volume_sd_ml"] is None:
            fields["volume_sd_ml"] = _entered_sd_ml(body.volume_ml, request)
        if row is None:
            row = InventoryRow(name=name, capacity_ml=capacity, updated_at=utcnow(), **fields)
            session.add(row)
            session.add(InventoryChangeRow(at=row.updated_at, name=name, source="correction",
                                           changes={"created": fields}, note=body.note))
        else:
            row.kind, row.container, row.capacity_ml = body.kind, body.container, capacity
            inv.apply_changes(session, name, {k: fields[k] for k in inv.EDITABLE}, "correction", body.note)
        session.flush()
        return inv.item_of(row)


@router.post("/inventory/sync", response_model=Inventory, tags=["inventory"],
             summary="Replace the record with the cell's state as the robot gateway reports it",
             responses={409: {"description": "A run holds the cell"}})
async def sync_inventory(request: Request) -> Inventory:
    store, _, handlers = _state(request)
    with store.read() as session:
        active = session.scalar(select(RunRow.id).where(RunRow.status.in_(("running", "waitingForOperator"))))
    if active:
        raise ProblemError(409, f"Run {active} holds the cell; sync when no run is running or waiting for an operator")
    try:
        await handlers.resync_inventory()
    except ServiceError as exc:
        raise ProblemError(503, f"Robot gateway unavailable: {exc}") from exc
    with store.read() as session:
        return Inventory(items=[inv.item_of(r) for r in session.scalars(select(InventoryRow).order_by(InventoryRow.name))])


@router.get("/inventory/changes", response_model=list[InventoryChange], tags=["inventory"],
            summary="The inventory journal: workflow effects and corrections")
def inventory_changes(request: Request, name: str | None = None,
                      limit: Annotated[int, Query(ge=1, le=1000)] = 200) -> list[InventoryChange]:
    store, _, _ = _state(request)
    query = select(InventoryChangeRow)
    if name:
        query = query.where(InventoryChangeRow.name == name)
    with store.read() as session:
        return [inv.change_of(r) for r in session.scalars(query.order_by(InventoryChangeRow.seq.desc()).limit(limit))]


# ---- workflows -------------------------------------------------------------------------------------------

@router.get("/workflows", response_model=WorkflowList, tags=["workflows"], summary="The workflows a run can start")
def list_workflows() -> WorkflowList:
    return WorkflowList(workflows=[workflow_info(w) for w in WORKFLOWS.values()])


@router.get("/workflows/{workflow_id}", response_model=WorkflowInfo, tags=["workflows"])
def get_workflow(workflow_id: str) -> WorkflowInfo:
    wf = WORKFLOWS.get(workflow_id)
    if wf is None:
        raise ProblemError(404, f"No workflow {workflow_id!r}", field="path.workflow_id")
    return workflow_info(wf)


# ---- app -------------------------------------------------------------------------------------------------

def create_app(settings: OrchestratorSettings | None = None) -> FastAPI:
    settings = settings or OrchestratorSettings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        store = Store(settings.database_url or default_database_url(settings.state_dir))
        handlers = StepHandlers(store, settings)
        engine = Engine(store, settings, handlers)
        handlers.run_view = lambda session, run: run_view(session, run)
        webhooks = WebhookSender(store, settings)
        app.state.store, app.state.handlers, app.state.engine = store, handlers, engine
        app.state.run_views = RunViewCache()
        if settings.engine:
            engine.start()
        webhooks.start()
        try:
            yield
        finally:
            await engine.stop()
            await webhooks.stop()
            await handlers.aclose()
            store.close()

    def store_ready(app: FastAPI) -> str | None:
        store: Store | None = getattr(app.state, "store", None)
        if store is None:
            return "run store not open"
        with store.read() as session:
            session.execute(select(1))
        return None

    return create_service_app(name=SERVICE_NAME, version=__version__, settings=settings, routers=[router],
                              lifespan=lifespan, readiness=[store_ready],
                              description="Cell-culture workflows for the LIMS: durable runs on one robot.")


__all__ = ["create_app", "IntegrityError"]
