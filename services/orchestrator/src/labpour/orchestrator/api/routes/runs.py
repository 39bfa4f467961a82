"""The run routes: start, view, list, cancel, operator actions, the event stream, plans and images."""

from __future__ import annotations

import base64
import json
import re
import threading
from collections import OrderedDict
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI, Header, Query, Request
from fastapi import Path as FastAPIPath
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.sse import EventSourceResponse, ServerSentEvent
from pydantic import ValidationError
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from labpour.core.app import problem_responses
from labpour.core.clients import ServiceError
from labpour.core.conditional import IF_NONE_MATCH, NOT_MODIFIED_RESPONSE, CurrentETag, conditional_json, etag_of
from labpour.core.contracts.orchestrator import (
    TERMINAL_STATUSES,
    EventType,
    OperatorAction,
    Run,
    RunAccepted,
    RunCreate,
    RunList,
    RunStatus,
    StepResult,
)
from labpour.core.contracts.planner import PlanPourResponse
from labpour.core.idempotency import IDEMPOTENCY_HEADER
from labpour.core.problems import ProblemError
from labpour.orchestrator import layout
from labpour.orchestrator.api.deps import EngineDep, HandlersDep, StoreDep, app_state
from labpour.orchestrator.api.routes import found_or_404
from labpour.orchestrator.engine import Engine
from labpour.orchestrator.feed import FINISHED_EVENT, Frame, sse_frame
from labpour.orchestrator.store import (
    InventoryRow,
    RunRow,
    StepRow,
    Store,
    new_id,
    utcnow,
)
from labpour.orchestrator.workflows import OPERATORS, VOLUME_PARAMETERS, WORKFLOWS, Workflow

router = APIRouter()
# Journal internals, and the full pour plan (thousands of waypoints: GET /runs/{id}/steps/{index}/plan).
HIDDEN_RESULT_KEYS = frozenset({"job", "needs_new_key", "plan"})
# Integers from the path and query are bounded before they reach the database (SQLite holds 64-bit integers).
MAX_STEP_INDEX = 9_999  # a run has a few hundred steps at most
MAX_OFFSET = 1_000_000_000
MAX_EVENT_ID = 2**63 - 1

# ---- views ----------------------------------------------------------------------------------------------


def run_view(session: Session, run: RunRow, engine: Engine | None = None) -> Run:
    # Plain rows, not ORM objects: this is the hot path of GET /runs/{id}.
    rows = session.execute(select(*StepRow.__table__.columns).where(StepRow.run_id == run.id).order_by(StepRow.idx)).all()
    done = sum(1 for r in rows if r.status in ("succeeded", "skipped"))
    current = next((r.step_id for r in rows if r.idx == run.current_index), None) if run.status not in TERMINAL_STATUSES else None
    queue_position = None
    if run.status == "waiting":
        queue_position = int(
            session.scalar(select(func.count()).select_from(RunRow).where(RunRow.status == "waiting", RunRow.seq <= run.seq)) or 0
        )
    remaining = None
    if engine is not None and run.status not in TERMINAL_STATUSES:
        remaining = engine.remaining_estimate(session, run, [r.step_id for r in rows])
    return Run(
        run_id=run.id,
        workflow=run.workflow,
        flask=run.flask,
        parameters=run.parameters,
        callback_url=run.callback_url,
        status=run.status,
        reason=run.reason,
        progress_pct=round(100.0 * done / max(run.step_count, 1), 1),
        current_step=current,
        queue_position=queue_position,
        estimated_remaining_s=remaining,
        simulated_robot_s=round(sum(r.simulated_s or 0.0 for r in rows), 3),
        created_at=run.created_at,
        started_at=run.started_at,
        finished_at=run.finished_at,
        cancel_requested=run.cancel_requested,
        steps=[
            StepResult(
                index=r.idx,
                id=r.step_id,
                module=r.module,
                kind=r.kind,
                status=r.status,
                attempts=r.attempts,
                started_at=r.started_at,
                finished_at=r.finished_at,
                wall_s=r.wall_s,
                simulated_s=r.simulated_s,
                execution_id=r.execution_id,
                idempotency_key=r.idempotency_key if r.execution_id else None,
                result={k: v for k, v in r.result.items() if k not in HIDDEN_RESULT_KEYS},
                error=r.error,
            )
            for r in rows
        ],
    )


def _get_run(session: Session, run_id: str) -> RunRow:
    return found_or_404(session.get(RunRow, run_id), f"No run {run_id}", field="path.run_id")


# ---- runs ------------------------------------------------------------------------------------------------


def _flask_fits(wf: Workflow, row: InventoryRow, parameters: dict[str, Any]) -> str | None:
    for cond in wf.flask_requirements:
        actual = getattr(row, cond.attr)
        if not OPERATORS[cond.op](actual, cond.value):
            return f"{row.name}: {cond.attr} is {actual!r}, {wf.id} needs {cond.op} {cond.value!r}"
    return None


def _parse_parameters(wf: Workflow, parameters: dict[str, Any]) -> dict[str, Any]:
    """The run's parameters (defaults and overrides), checked against the workflow's parameter schema; 422 naming
    the first offending field."""
    try:
        checked = wf.parameter_model.model_validate(parameters)
    except ValidationError as exc:
        errors = [(".".join(["body.parameters", *(str(part) for part in e["loc"])]), e["msg"]) for e in exc.errors()]
        detail = "; ".join(f"{field}: {reason}" for field, reason in errors)
        raise ProblemError(
            422,
            f"Invalid parameters for {wf.id}: {detail}",
            field=errors[0][0],
            title="Unprocessable Content",
            type="urn:labpour:problem:validation",
            parameter_schema=wf.parameter_model.model_json_schema(),
        ) from None
    return checked.model_dump()


def _check_capacities(session: Session, full: dict[str, Any], flask: InventoryRow) -> None:
    """The volumes a run pours fit its flask and the bottles they come from; 422 naming the parameter."""
    for key, role in VOLUME_PARAMETERS.items():
        if key not in full:
            continue
        if flask.capacity_ml is not None and full[key] > flask.capacity_ml:
            raise ProblemError(
                422,
                f"{key} = {full[key]:g} mL exceeds the capacity of {flask.name} ({flask.container}, {flask.capacity_ml:g} mL)",
                field=f"body.parameters.{key}",
            )
        bottle = session.get(InventoryRow, layout.FIXED_ROLES[role]) if role is not None else None
        if bottle is not None and bottle.capacity_ml is not None and full[key] > bottle.capacity_ml:
            raise ProblemError(
                422,
                f"{key} = {full[key]:g} mL exceeds the capacity of {bottle.name}, the bottle it is "
                f"poured from ({bottle.container}, {bottle.capacity_ml:g} mL)",
                field=f"body.parameters.{key}",
            )
    added = sum(full.get(k, 0.0) for k in ("media_ml", "trypsin_ml"))
    if flask.capacity_ml is not None and added > flask.capacity_ml:
        raise ProblemError(
            422,
            f"media_ml + trypsin_ml = {added:g} mL exceeds the capacity of {flask.name} ({flask.capacity_ml:g} mL)",
            field="body.parameters",
        )


@router.post(
    "/runs",
    status_code=202,
    response_model=RunAccepted,
    tags=["runs"],
    summary="Start a workflow run (queued until the robot is free)",
    responses=problem_responses(503),
)
async def create_run(
    body: RunCreate,
    store: StoreDep,
    engine: EngineDep,
    handlers: HandlersDep,
    idempotency_key: Annotated[str | None, Header(alias=IDEMPOTENCY_HEADER)] = None,
) -> JSONResponse:
    wf = WORKFLOWS.get(body.workflow)
    if wf is None:
        raise ProblemError(422, f"Unknown workflow {body.workflow!r} (known: {', '.join(WORKFLOWS)})", field="body.workflow")
    full_parameters = _parse_parameters(wf, body.parameters)
    if idempotency_key:
        existing = await run_in_threadpool(_run_with_key, store, idempotency_key)
        if existing is not None:
            return _accepted(existing)
    try:
        await handlers.ensure_inventory()
    except ServiceError as exc:
        raise ProblemError(503, f"The cell's inventory is not known yet (robot gateway: {exc})") from exc
    run = await run_in_threadpool(_record_run, store, wf, body, full_parameters, idempotency_key)
    engine.wake()
    return _accepted(run)


def _run_with_key(store: Store, idempotency_key: str) -> RunRow | None:
    with store.read() as session:
        return session.scalar(select(RunRow).where(RunRow.idempotency_key == idempotency_key))


def _record_run(
    store: Store, wf: Workflow, body: RunCreate, full_parameters: dict[str, Any], idempotency_key: str | None
) -> RunRow:
    """Choose and check the flask, then record the run and its pending steps (blocking: threadpool)."""
    with store.write() as session:
        if body.flask is not None:
            flask = session.get(InventoryRow, body.flask)
            if flask is None or flask.kind != "flask":
                raise ProblemError(422, f"Unknown flask {body.flask!r}", field="body.flask")
            unfit = _flask_fits(wf, flask, body.parameters)
            if unfit:
                raise ProblemError(422, f"Flask not in the state {wf.id} needs: {unfit}", field="body.flask")
        else:
            candidates = session.scalars(
                select(InventoryRow).where(InventoryRow.kind == "flask").order_by(InventoryRow.location, InventoryRow.name)
            ).all()
            flask = next((c for c in candidates if _flask_fits(wf, c, body.parameters) is None), None)
            if flask is None:
                raise ProblemError(422, f"No flask in the incubator that {wf.id} can take", field="body.flask")
        _check_capacities(session, full_parameters, flask)
        parameters = {key: full_parameters[key] for key in body.parameters}
        steps = wf.steps(parameters)
        run = RunRow(
            id=new_id("run"),
            seq=store.next_run_seq(session),
            idempotency_key=idempotency_key,
            workflow=wf.id,
            flask=flask.name,
            parameters=parameters,
            roles={},
            callback_url=str(body.callback_url) if body.callback_url else None,
            status="waiting",
            current_index=0,
            step_count=len(steps),
            cancel_requested=False,
            created_at=utcnow(),
        )
        session.add(run)
        session.flush()
        for idx, step in enumerate(steps):
            session.add(
                StepRow(
                    run_id=run.id,
                    idx=idx,
                    step_id=step.id,
                    module=step.module,
                    kind=step.kind,
                    status="pending",
                    attempts=0,
                    generation=0,
                    result={},
                )
            )
        store.add_event(session, run.id, EventType.RUN_QUEUED, {"workflow": wf.id, "flask": flask.name})
    return run


def _accepted(run: RunRow) -> JSONResponse:
    body = RunAccepted(run_id=run.id, status=run.status, location=f"/runs/{run.id}")
    return JSONResponse(body.model_dump(), status_code=202, headers={"Location": f"/runs/{run.id}"})


@router.get(
    "/runs/{run_id}",
    response_model=Run,
    tags=["runs"],
    summary="A run: state, progress, step results",
    responses={**NOT_MODIFIED_RESPONSE, **problem_responses(404)},
)
async def get_run(
    run_id: str, request: Request, if_none_match: Annotated[str | None, Header(alias=IF_NONE_MATCH)] = None
) -> Response:
    """Carries an ``ETag``; sent back as ``If-None-Match`` it gets 304 while the run is unchanged."""
    view = await cached_view(request, run_id)
    return conditional_json(view.body, view.etag, if_none_match)


@dataclass(frozen=True)
class CachedView:
    run_version: int
    # The store's version when the view was built, for a run still queued or moving: its queue
    # position and remaining time depend on the other runs. None for a finished run.
    store_version: int | None
    body: bytes
    etag: str


class RunViewCache:
    """Encoded run views, valid while their run (and, for an unfinished run, the store) is at the
    version the view was built at. Bounded, least recently used out; shared by the event loop and
    the threadpool."""

    def __init__(self, store: Store, engine: Engine, size: int = 1024) -> None:
        self.store, self.engine, self.size = store, engine, size
        self._views: OrderedDict[str, CachedView] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, run_id: str) -> CachedView | None:
        with self._lock:
            view = self._views.get(run_id)
            if (
                view is None
                or view.run_version != self.store.run_version(run_id)
                or view.store_version not in (None, self.store.version)
            ):
                return None
            self._views.move_to_end(run_id)
            return view

    def build(self, session: Session, run: RunRow, run_version: int, store_version: int) -> CachedView:
        """Encode ``run``'s view; the versions are the ones read before ``session`` began."""
        body = run_view(session, run, self.engine).model_dump_json().encode()
        view = CachedView(run_version, None if run.status in TERMINAL_STATUSES else store_version, body, etag_of(body))
        with self._lock:
            self._views[run.id] = view
            self._views.move_to_end(run.id)
            while len(self._views) > self.size:
                self._views.popitem(last=False)
        return view

    def current_etag(self, run_id: str) -> str | None:
        """The tag of ``run_id``'s view while the cached view is current, else None (the kit's
        conditional-GET fast path then leaves the request to the route, which builds the view)."""
        view = self.get(run_id)
        return view.etag if view is not None else None

    def load(self, run_id: str) -> CachedView:
        """The current view of ``run_id``, built from the database if need be (blocking: threadpool)."""
        view = self.get(run_id)
        if view is not None:
            return view
        run_version, store_version = self.store.run_version(run_id), self.store.version
        with self.store.read() as session:
            return self.build(session, _get_run(session, run_id), run_version, store_version)


async def cached_view(request: Request, run_id: str) -> CachedView:
    """The cached view, or one built in the threadpool: the event loop never waits on the database."""
    cache: RunViewCache = request.app.state.run_views
    view = cache.get(run_id)
    if view is not None:
        return view
    return await run_in_threadpool(cache.load, run_id)


def current_run_etag(app: FastAPI) -> CurrentETag:
    """The lookup the app registers for ``GET /runs/{run_id}`` with the kit's conditional-GET fast
    path (``labpour.core.conditional``): a cached view's tag, checked against the run's and the
    store's versions on every call as :meth:`RunViewCache.get` checks them, so a tag is never
    answered after the run, or the queue ahead of it, changed. None before the lifespan opened the store."""

    def lookup(run_id: str) -> str | None:
        cache: RunViewCache | None = getattr(app.state, "run_views", None)
        return cache.current_etag(run_id) if cache is not None else None

    return lookup


class RunViewFastPath:
    """Answers ``GET /runs/{id}`` from the view cache before FastAPI routes the request: matching the
    route and solving its parameters took most of a cached view's time. A miss, and every other
    request, goes on to the app (whose route builds the view). It sits inside the kit's middleware,
    so the request id, the metrics (under the route's template) and the log line are the same. A
    conditional GET whose tag is current is answered before it, outside the kit's middleware, by the
    kit's fast path (``current_run_etag``); the 304s that one leaves are answered here or by the route."""

    PATH = re.compile(r"/runs/([^/]+)")

    def __init__(self, app: Any, fastapi_app: FastAPI) -> None:
        self.app = app
        self.fastapi_app = fastapi_app
        self.route = next(
            r for r in router.routes if getattr(r, "path", None) == "/runs/{run_id}" and "GET" in getattr(r, "methods", ())
        )

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] == "http" and scope["method"] == "GET":
            match = self.PATH.fullmatch(scope["path"])
            cache: RunViewCache | None = getattr(self.fastapi_app.state, "run_views", None)
            view = cache.get(match.group(1)) if match and cache else None
            if view is not None:
                scope["route"] = self.route
                if_none_match = next((v.decode("latin-1") for k, v in scope["headers"] if k == b"if-none-match"), None)
                await conditional_json(view.body, view.etag, if_none_match)(scope, receive, send)
                return
        await self.app(scope, receive, send)


# Opaque to clients: base64url of "seq:<n>", the arrival number of the page's last (oldest) run.
def _cursor_of(seq: int) -> str:
    return base64.urlsafe_b64encode(f"seq:{seq}".encode()).decode().rstrip("=")


def _seq_of_cursor(cursor: str) -> int:
    try:
        text = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode()
        kind, _, value = text.partition(":")
        if kind != "seq" or not value.isdigit():
            raise ValueError(text)
        return int(value)
    except ValueError as exc:  # binascii.Error and UnicodeDecodeError are ValueErrors
        raise ProblemError(
            422, "cursor is not one this service gave (take next_cursor of a GET /runs page)", field="query.cursor"
        ) from exc


@router.get("/runs", response_model=RunList, tags=["runs"], summary="Runs, newest first, with filters")
def list_runs(
    request: Request,
    status: RunStatus | None = None,
    workflow: str | None = None,
    flask: str | None = None,
    created_after: str | None = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=MAX_OFFSET)] = 0,
    cursor: Annotated[
        str | None, Query(description="next_cursor of the page before: the runs older than that page's last")
    ] = None,
) -> Response:
    """A page of runs. ``next_cursor`` continues after this page (null on the last): runs added
    meanwhile are newer, so they never shift a later page (``offset`` pages do shift)."""
    store, _, _ = app_state(request)
    cache: RunViewCache = request.app.state.run_views
    if workflow is not None and workflow not in WORKFLOWS:
        raise ProblemError(422, f"Unknown workflow {workflow!r}", field="query.workflow")
    if cursor is not None and offset:
        raise ProblemError(422, "Give cursor or offset, not both", field="query.offset")
    query = select(RunRow)
    if status:
        query = query.where(RunRow.status == status)
    if workflow:
        query = query.where(RunRow.workflow == workflow)
    if flask:
        query = query.where(RunRow.flask == flask)
    if created_after:
        query = query.where(RunRow.created_at > created_after)
    page = query if cursor is None else query.where(RunRow.seq < _seq_of_cursor(cursor))
    # Versions read before the session's snapshot, as for one view (RunViewCache.load).
    run_versions, store_version = store.run_versions(), store.version
    with store.read() as session:
        total = int(session.scalar(select(func.count()).select_from(query.subquery())) or 0)
        rows = session.scalars(page.order_by(RunRow.seq.desc()).limit(limit + 1).offset(offset)).all()
        more, rows = len(rows) > limit, rows[:limit]
        views = []
        for row in rows:
            view = cache.get(row.id) or cache.build(session, row, run_versions.get(row.id, 0), store_version)
            views.append(view.body)
    next_cursor = json.dumps(_cursor_of(rows[-1].seq) if more else None)
    body = b'{"runs":[' + b",".join(views) + f'],"total":{total},"next_cursor":{next_cursor}}}'.encode()
    return Response(body, media_type="application/json")


@router.post(
    "/runs/{run_id}/cancel",
    response_model=Run,
    tags=["runs"],
    summary="Cancel: at once while queued, else at the next safe point (never mid-pour); 409 once finished",
    responses=problem_responses(404),
)
def cancel_run(run_id: str, store: StoreDep, engine: EngineDep) -> Run:
    with store.write() as session:
        run = _get_run(session, run_id)
        if run.status in TERMINAL_STATUSES:
            raise ProblemError(
                409,
                f"Run {run_id} has finished ({run.status}); it cannot be cancelled",
                field="path.run_id",
                status_of_run=run.status,
            )
        if not run.cancel_requested:
            run.cancel_requested = True
            store.add_event(session, run.id, EventType.RUN_CANCEL_REQUESTED, {})
        if run.status in ("waiting", "waitingForOperator"):
            engine.finish(session, run, "cancelled", "cancelled by request")
        view = run_view(session, run, engine)
    engine.wake()
    return view


def _operator(run_id: str, store: Store, engine: Engine, action: str, body: OperatorAction | None) -> Run:
    with store.write() as session:
        run = _get_run(session, run_id)
        if run.status != "waitingForOperator":
            raise ProblemError(
                409,
                f"Run {run_id} is {run.status}; only a run waiting for an operator can be {action}d",
                field="path.run_id",
                status_of_run=run.status,
            )
        note = body.note if body else None
        (engine.resume if action == "resume" else engine.abort)(session, run, note)
        return run_view(session, run, engine)


@router.post(
    "/runs/{run_id}/resume",
    response_model=Run,
    tags=["operator"],
    summary="Resume a run waiting for an operator (retries the step that stopped it)",
    responses=problem_responses(404),
)
def resume_run(run_id: str, store: StoreDep, engine: EngineDep, body: OperatorAction | None = None) -> Run:
    return _operator(run_id, store, engine, "resume", body)


@router.post(
    "/runs/{run_id}/abort",
    response_model=Run,
    tags=["operator"],
    summary="Abort a run waiting for an operator (finishedWithError)",
    responses=problem_responses(404),
)
def abort_run(run_id: str, store: StoreDep, engine: EngineDep, body: OperatorAction | None = None) -> Run:
    return _operator(run_id, store, engine, "abort", body)


# A stream with nothing to send reads the database this often: events that another process wrote reach
# it that way. While it sends nothing, FastAPI's EventSourceResponse writes its keep-alive comment
# (``: ping``, every 15 s) so proxies keep the connection.
RESYNC_S = 10.0


def _events_since(store: Store, run_id: str, after: int) -> tuple[list[Frame], bool]:
    """The run's events after ``after`` from the database, and whether the run has finished."""
    with store.read() as session:
        run = session.get(RunRow, run_id)
        finished = run is None or run.status in TERMINAL_STATUSES
    # Read after the status: an event that finished the run meanwhile is still in the list.
    events = store.events_after(run_id, after)
    return [sse_frame(ev.seq, ev.run_id, ev.type, ev.at, ev.data) for ev in events], finished


async def stream_start(
    run_id: str, request: Request, last_event_id: Annotated[str | None, Header(alias="Last-Event-ID")] = None
) -> int:
    """The seq a stream starts after; a 404 or 422 here, before the stream's 200 is sent."""
    await cached_view(request, run_id)  # 404 for an unknown run
    try:
        start = int(last_event_id) if last_event_id else 0
    except ValueError as exc:
        raise ProblemError(422, "Last-Event-ID must be an event id", field="header.Last-Event-ID") from exc
    if not 0 <= start <= MAX_EVENT_ID:
        raise ProblemError(422, f"Last-Event-ID must be an event id in [0, {MAX_EVENT_ID}]", field="header.Last-Event-ID")
    return start


@router.get(
    "/runs/{run_id}/events",
    tags=["runs"],
    summary="Server-Sent Events of a run (resumes at Last-Event-ID)",
    response_class=EventSourceResponse,
    responses=problem_responses(404),
)
async def run_events(
    run_id: str, request: Request, start: Annotated[int, Depends(stream_start)]
) -> AsyncIterator[ServerSentEvent]:
    store, _, _ = app_state(request)
    after, finished = start, False
    # Subscribed before the database is read: an event committed in between is in both, and dropped
    # once by its seq.
    with store.feed.subscribe(run_id) as sub:
        frames, finished = await run_in_threadpool(_events_since, store, run_id, after)
        while True:
            for frame in frames:
                if frame.seq > after:
                    after = frame.seq
                    finished = finished or frame.type == FINISHED_EVENT
                    yield frame.event
            live = sub.frames_after(after)
            if live is None:  # the channel dropped some already: read those back
                frames, ended = await run_in_threadpool(_events_since, store, run_id, after)
                finished = finished or ended
                continue
            if live:
                frames = live
                continue
            if finished:
                return
            if not await sub.wait(RESYNC_S):
                frames, finished = await run_in_threadpool(_events_since, store, run_id, after)
            else:
                frames = []


@router.get(
    "/runs/{run_id}/steps/{index}/plan",
    response_model=PlanPourResponse,
    tags=["runs"],
    summary="The full pour plan a plan step received from the planner (trajectory included)",
    responses=problem_responses(404),
)
def step_plan(run_id: str, index: Annotated[int, FastAPIPath(ge=0, le=MAX_STEP_INDEX)], store: StoreDep) -> Response:
    with store.read() as session:
        _get_run(session, run_id)
        row = session.get(StepRow, (run_id, index))
        if row is None or "plan" not in row.result:
            raise ProblemError(404, f"Step {index} of run {run_id} has no plan", field="path.index")
        return Response(json.dumps(row.result["plan"]).encode(), media_type="application/json")


@router.get(
    "/runs/{run_id}/images/{name}",
    tags=["runs"],
    summary="An image a step recorded (PNG)",
    response_class=FileResponse,
    responses={200: {"content": {"image/png": {}}}, **problem_responses(404)},
)
def run_image(run_id: str, name: str, handlers: HandlersDep) -> FileResponse:
    path = found_or_404(handlers.image_path(run_id, name), f"No image {name} for run {run_id}", field="path.name")
    return FileResponse(path, media_type="image/png")
