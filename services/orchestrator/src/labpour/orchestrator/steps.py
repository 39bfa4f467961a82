"""What each kind of step does, against the real services.

Physical steps (``move``, ``device``, ``capture``, ``empty``, ``pour``) are one gateway execution
each, sent with the step's idempotency key. Before sending, the gateway is asked for an
execution with that key (``GET /executions?idempotency_key=``): after an orchestrator crash the
action that was in flight is found and followed instead of being sent again. The job body is
journalled with the step before it is sent, so a retry sends byte-for-byte the same job.
"""

from __future__ import annotations

import asyncio
import base64
import logging
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from pydantic import ValidationError
from sqlalchemy import select

from labpour.core.clients import AsyncClient, RetryPolicy, ServiceError, ServiceUnavailable
from labpour.core.clients import gateway as gw
from labpour.core.clients import planner as pl
from labpour.core.clients import vision as vision_api
from labpour.core.contracts.gateway import ExecuteRequest, Execution
from labpour.core.contracts.orchestrator import EventType
from labpour.core.contracts.planner import PlanPourRequest, PlanPourResponse
from labpour.core.contracts.vision import (
    AnalyzeCellsRequest,
    CameraIntrinsics,
    EstimateVolumeRequest,
    EstimateVolumeResponse,
)
from labpour.core.idempotency import IN_FLIGHT_PROBLEM_TYPE
from labpour.core.liquids import density_g_per_ml
from labpour.orchestrator import inventory as inv
from labpour.orchestrator import layout
from labpour.orchestrator.belief import Belief, add_sd, fuse, sd_of_interval
from labpour.orchestrator.dosing import DosingRule
from labpour.orchestrator.engine import StepError, StepOutcome, skip
from labpour.orchestrator.inventory import JsonObject
from labpour.orchestrator.results import (
    AnalyzeOutput,
    BalanceOutput,
    CaptureOutput,
    DeviceOutput,
    EmptyOutput,
    EstimateOutput,
    EstimateView,
    ExecutionOutput,
    MoveOutput,
    PlanOutput,
    PourOutput,
    Skipped,
    StepOutput,
    TareOutput,
    WeighOutput,
)
from labpour.orchestrator.settings import OrchestratorSettings
from labpour.orchestrator.store import InventoryRow, RunRow, StepRow, Store
from labpour.orchestrator.workflows import (
    WORKFLOWS,
    AnalyzeArgs,
    CaptureArgs,
    DeviceArgs,
    EmptyArgs,
    EstimateArgs,
    FreeSlot,
    HomeOf,
    LocationOf,
    MoveArgs,
    Number,
    Param,
    Place,
    PlanArgs,
    PourArgs,
    Role,
    Step,
    StepArgs,
    WeighArgs,
)

log = logging.getLogger("labpour.orchestrator.steps")
# Four sides of the container (docs/orchestrator.md): vision answers their median, which one misread view cannot
# move far (the paper averaged two views).
CAMERA_VIEWS = (1, 2, 3, 4)
TERMINAL_EXECUTION = frozenset({"succeeded", "failed", "aborted"})


# Problem types a provider answers for a refusal that goes away by itself: the step is retried.
TRANSIENT_PROBLEM_TYPES = frozenset({IN_FLIGHT_PROBLEM_TYPE})


def _unreadable_image(exc: ServiceError, n_images: int) -> int | None:
    """The index of the image a vision 422 is about (no vessel in it, or its level not readable), if it names one."""
    if exc.status != 422 or isinstance(exc, ServiceUnavailable):
        return None
    problem = exc.problem or {}
    index = problem.get("image")
    if index is None and problem.get("images"):
        index = problem["images"][0].get("index")
    return index if isinstance(index, int) and 0 <= index < n_images else None


def _service_error(exc: ServiceError, what: str) -> StepError:
    if isinstance(exc, ServiceUnavailable):
        return StepError(f"{what}: {exc}", transient=True)
    detail = exc.problem.get("detail") if exc.problem else str(exc)
    if exc.problem.get("type") in TRANSIENT_PROBLEM_TYPES:
        return StepError(f"{what}: {detail}", transient=True)
    return StepError(f"{what}: {exc.status} {detail}")


OutputT = TypeVar("OutputT", bound=StepOutput)
ExecutionT = TypeVar("ExecutionT", bound=ExecutionOutput)
ArgsT = TypeVar("ArgsT", bound=StepArgs)


@dataclass(frozen=True)
class StepCall:
    """One attempt at a step: the run, the step's index and declaration, the idempotency key of its action."""

    run: RunRow
    idx: int
    step: Step
    key: str


Handler = Callable[["StepHandlers", StepCall, ArgsT], Awaitable[StepOutcome]]
# The handler of each kind of step, by its argument model (registered with ``handles``).
HANDLERS: dict[type[StepArgs], Handler[Any]] = {}


def handles(kind: type[ArgsT]) -> Callable[[Handler[ArgsT]], Handler[ArgsT]]:
    def register(handler: Handler[ArgsT]) -> Handler[ArgsT]:
        HANDLERS[kind] = handler
        return handler

    return register


class StepHandlers:
    def __init__(self, store: Store, settings: OrchestratorSettings) -> None:
        self.store = store
        self.settings = settings
        retry = RetryPolicy(attempts=settings.service_retries, backoff_s=0.2, max_backoff_s=2.0)
        kwargs: dict[str, Any] = {"token": settings.service_token, "timeout_s": settings.service_timeout_s, "retry": retry}
        self.gateway = AsyncClient(settings.gateway_url, **kwargs)
        self.planner = AsyncClient(settings.planner_url, **kwargs)
        self.vision = AsyncClient(settings.vision_url, **kwargs)
        self.images_dir = settings.state_dir / "images"
        self._seeded = False

    async def aclose(self) -> None:
        for client in (self.gateway, self.planner, self.vision):
            await client.aclose()

    # ---- inventory seed -------------------------------------------------------------------------------

    async def ensure_inventory(self) -> None:
        """Seed an empty inventory from the gateway's state (once). The database work runs in a thread:
        the API's routes await this on the event loop."""
        if self._seeded:
            return
        if await asyncio.to_thread(self._has_inventory):
            self._seeded = True
            return
        state, devices, cell = await self._cell_state()
        added = await asyncio.to_thread(self._seed, state, devices, cell, False)
        log.info("inventory seeded from the gateway: %d items", added)
        self._seeded = True

    def _has_inventory(self) -> bool:
        with self.store.read() as session:
            return session.scalar(select(InventoryRow.name).limit(1)) is not None

    def _seed(self, state: JsonObject, devices: JsonObject | None, cell: JsonObject | None, replace: bool) -> int:
        with self.store.write() as session:
            if replace:
                for row in session.scalars(select(InventoryRow)):
                    session.delete(row)
                session.flush()
            return inv.seed_from_state(session, state, devices, cell, self.settings.entered_volume_sd_fraction)

    async def _cell_state(self) -> tuple[JsonObject, JsonObject | None, JsonObject | None]:
        """The gateway's state, and its devices and cell description where it answers them."""
        state: JsonObject = await self.gateway.send(gw.state())
        extras: list[JsonObject | None] = []
        for call in (gw.devices(), gw.cell()):
            try:
                extras.append(await self.gateway.send(call))
            except ServiceError:
                extras.append(None)
        return state, extras[0], extras[1]

    async def resync_inventory(self) -> None:
        state, devices, cell = await self._cell_state()
        await asyncio.to_thread(self._seed, state, devices, cell, True)
        self._seeded = True

    # ---- dispatch -------------------------------------------------------------------------------------

    async def run(self, run: RunRow, idx: int, step: Step, key: str) -> StepOutcome:
        """Run ``step`` with the handler registered for its kind (``handles``)."""
        return await HANDLERS[type(step.args)](self, StepCall(run, idx, step, key), step.args)

    # ---- references and the results of earlier steps ---------------------------------------------------

    def _prior(self, run_id: str) -> dict[str, dict[str, Any]]:
        """Results of the run's finished steps by step id, as journalled (a skipped step's says ``skipped``)."""
        with self.store.read() as session:
            rows = session.scalars(
                select(StepRow)
                .where(StepRow.run_id == run_id, StepRow.status.in_(("succeeded", "skipped")))
                .order_by(StepRow.idx)
            )
            return {r.step_id: r.result for r in rows}

    def output_of(self, run_id: str, step_id: str | None, model: type[OutputT]) -> OutputT | Skipped | None:
        """The result of the run's finished step ``step_id`` as ``model`` (``Skipped`` if it was skipped), or None
        when that step has not finished."""
        if step_id is None:
            return None
        journalled = self._prior(run_id).get(step_id)
        if journalled is None:
            return None
        if "skipped" in journalled:
            return Skipped.model_validate(journalled)
        return model.model_validate(journalled)

    def _item(self, name: str) -> InventoryRow:
        with self.store.read() as session:
            row = session.get(InventoryRow, name)
        if row is None:
            raise StepError(f"{name} is not in the inventory")
        return row

    def _free(self, slot: FreeSlot) -> str:
        with self.store.read() as session:
            taken = inv.occupied_locations(session)
        for location in slot.slots:
            if location not in taken:
                return location
        raise StepError(f"no free location among {', '.join(slot.slots)}")

    def _home(self, run: RunRow, name: str) -> str:
        """Where ``name`` stood before the run's first move of it (the journalled job says), else where it is."""
        for journalled in self._prior(run.id).values():
            job = journalled.get("job", {})
            if job.get("kind") == "pick_place" and job.get("object") == name:
                return str(job["from_location"])
        return self._item(name).location

    def name_of(self, run: RunRow, role: Role) -> str:
        return str(run.roles[role.role])

    def place(self, run: RunRow, place: Place) -> str:
        if isinstance(place, LocationOf):
            return self._item(self.name_of(run, Role(place.role))).location
        if isinstance(place, HomeOf):
            return self._home(run, self.name_of(run, Role(place.role)))
        if isinstance(place, FreeSlot):
            return self._free(place)
        return place

    def number(self, run: RunRow, value: Number) -> float:
        if isinstance(value, Param):
            return float(WORKFLOWS[run.workflow].parameter(run.parameters, value))
        return float(value)

    # ---- physical steps -------------------------------------------------------------------------------

    def _journal_job(self, run: RunRow, idx: int, build: Callable[[], dict[str, Any]]) -> dict[str, Any]:
        """The job of this step: the journalled one if there is one, else a new one, journalled now."""
        with self.store.read() as session:
            row = session.get(StepRow, (run.id, idx))
            assert row is not None
            if "job" in row.result:
                return dict(row.result["job"])
        job = build()
        with self.store.write() as session:
            row = session.get(StepRow, (run.id, idx))
            assert row is not None
            row.result = {**row.result, "job": job}
        return job

    async def _execute(self, call: StepCall, build: Callable[[], dict[str, Any]]) -> Execution:
        run, idx, key = call.run, call.idx, call.key
        job = self._journal_job(run, idx, build)
        try:
            request = ExecuteRequest.model_validate({"job": job})
        except ValidationError as exc:
            raise StepError(f"job does not fit the gateway contract: {exc.errors()[0]['msg']}") from exc
        execution: Execution | None = None
        try:
            execution = await self.gateway.send(gw.execution_by_key(key))
            with self.store.write() as session:
                self.store.add_event(
                    session,
                    run.id,
                    EventType.STEP_RECONCILED,
                    {"index": idx, "execution_id": execution.id, "status": execution.status},
                )
        except ServiceError as exc:
            if exc.status != 404:
                raise _service_error(exc, "gateway lookup by key") from exc
        if execution is None:
            try:
                execution = await self.gateway.send(gw.execute(request, key))
            except ServiceError as exc:
                raise _service_error(exc, f"gateway {job['kind']} job") from exc
        with self.store.write() as session:
            row = session.get(StepRow, (run.id, idx))
            assert row is not None
            row.execution_id = execution.id
            self.store.add_event(
                session, run.id, EventType.STEP_DISPATCHED, {"index": idx, "execution_id": execution.id, "key": key}
            )
        deadline = time.monotonic() + self.settings.execution_timeout_s
        while execution.status not in TERMINAL_EXECUTION:
            if time.monotonic() > deadline:
                raise StepError(
                    f"execution {execution.id} still {execution.status} after {self.settings.execution_timeout_s:.0f} s",
                    transient=True,
                )
            await asyncio.sleep(self.settings.execution_poll_s)
            try:
                execution = await self.gateway.send(gw.execution(execution.id))
            except ServiceError as exc:
                raise _service_error(exc, "gateway execution poll") from exc
        if execution.status != "succeeded":
            message = execution.error.message if execution.error else execution.status
            raise StepError(f"execution {execution.id} {execution.status}: {message}", physical=True)
        return execution

    @staticmethod
    def _outcome(execution: Execution, model: type[ExecutionT], **fields: Any) -> StepOutcome:
        """The step's result: ``fields``, the execution's status and what the twin says was poured."""
        outcome = execution.result or {}
        volumes = ("source_before_ml", "source_after_ml", "receiver_before_ml", "receiver_after_ml")
        if all(isinstance(outcome.get(k), int | float) for k in volumes):
            # The twin's own before/after volumes: what left the source and what arrived (for comparison
            # with the plan; the inventory moves the plan's expected volumes).
            poured = round(outcome["source_before_ml"] - outcome["source_after_ml"], 3)
            received = round(outcome["receiver_after_ml"] - outcome["receiver_before_ml"], 3)
            fields.update(
                poured_ml=poured,
                received_ml=received,
                spilled_ml=round(max(poured - received, 0.0), 3),
                twin_source_before_ml=round(outcome["source_before_ml"], 3),
            )
        elif execution.poured_ml is not None:
            spilled = execution.spilled_ml or 0.0
            fields.update(
                poured_ml=round(execution.poured_ml, 3),
                spilled_ml=round(spilled, 3),
                received_ml=round(execution.poured_ml - spilled, 3),
            )
        result = model(execution_status=execution.status, **fields)
        return StepOutcome(result=result, simulated_s=round(execution.simulated_s, 3), execution_id=execution.id)

    @handles(MoveArgs)
    async def _move(self, call: StepCall, a: MoveArgs) -> StepOutcome:
        def build() -> dict[str, Any]:
            return {
                "kind": "pick_place",
                "object": self.name_of(call.run, a.object),
                "from_location": self.place(call.run, a.source),
                "to_location": self.place(call.run, a.to),
            }

        execution = await self._execute(call, build)
        job = self._journal_job(call.run, call.idx, build)
        return self._outcome(execution, MoveOutput, to=job["to_location"], from_=job["from_location"])

    @handles(DeviceArgs)
    async def _device(self, call: StepCall, a: DeviceArgs) -> StepOutcome:
        def build() -> dict[str, Any]:
            return {
                "kind": "device",
                "device": a.device,
                "operation": a.operation,
                "args": {name: self.number(call.run, value) for name, value in a.args.items()},
            }

        execution = await self._execute(call, build)
        return self._outcome(execution, DeviceOutput, device_result=_small(execution.result))

    @handles(CaptureArgs)
    async def _capture(self, call: StepCall, a: CaptureArgs) -> StepOutcome:
        def build() -> dict[str, Any]:
            return {"kind": "device", "device": a.device, "operation": a.operation, "args": {}}

        execution = await self._execute(call, build)
        encoded = (execution.result or {}).get("image_png_base64")
        if not encoded:
            raise StepError(f"microscope capture {execution.id} returned no image")
        image = self._save_image(call.run.id, f"{call.idx:03d}-microscope.png", base64.b64decode(encoded))
        return self._outcome(execution, CaptureOutput, image=image)

    @handles(EmptyArgs)
    async def _empty(self, call: StepCall, a: EmptyArgs) -> StepOutcome:
        run = call.run

        def build() -> dict[str, Any]:
            return {"kind": "empty", "source": self.name_of(run, a.source), "receiver": self.name_of(run, a.receiver)}

        with self.store.read() as session:
            believed = session.get(InventoryRow, self.name_of(run, a.source))
            moved = (believed.volume_ml, believed.volume_sd_ml) if believed else (0.0, 0.0)
        execution = await self._execute(call, build)
        return self._outcome(execution, EmptyOutput, expected_poured_ml=round(moved[0], 3), moved_sd_ml=round(moved[1], 3))

    @handles(PourArgs)
    async def _pour(self, call: StepCall, a: PourArgs) -> StepOutcome:
        run = call.run
        planned = self.output_of(run.id, a.plan_from, PlanOutput)
        if isinstance(planned, Skipped):
            return skip(f"nothing planned ({planned.skipped})")
        if planned is None:
            raise StepError(f"no plan from step {a.plan_from}")
        plan = planned.plan

        def build() -> dict[str, Any]:
            return {
                "kind": "pour",
                "plan": plan.model_dump(mode="json"),
                "source": self.name_of(run, a.source),
                "receiver": self.name_of(run, a.receiver),
            }

        with self.store.read() as session:
            source = session.get(InventoryRow, self.name_of(run, a.source))
            source_sd = source.volume_sd_ml if source else 0.0
        execution = await self._execute(call, build)
        # What the inventory moves: the plan's prediction (a weigh step after it replaces that by the
        # balance's reading). The moved volume is as uncertain as the plan, as the pour's repeatability and as
        # the source's volume: a pour to a fixed angle moves more from a fuller container.
        poured = plan.predicted_received_ml + plan.predicted_spill_ml
        repeat = self.settings.pour_repeatability_fraction
        plan_sd = add_sd(plan.uncertainty.std_ml, repeat * plan.predicted_received_ml)
        return self._outcome(
            execution,
            PourOutput,
            moved_sd_ml=round(add_sd(plan_sd, source_sd), 3),
            target_ml=plan.target_volume_ml,
            predicted_received_ml=plan.predicted_received_ml,
            expected_poured_ml=round(poured, 3),
            expected_received_ml=round(plan.predicted_received_ml, 3),
            expected_sd_ml=round(add_sd(plan.uncertainty.std_ml, repeat * poured), 3),
        )

    @handles(WeighArgs)
    async def _weigh(self, call: StepCall, a: WeighArgs) -> StepOutcome:
        """Tare the balance under the flask holder, or weigh what the pour before delivered. The net mass,
        by the poured liquid's density, is the volume the flask received since the tare: it replaces the
        plan's prediction in the inventory (``workflows._weighed``)."""
        run = call.run
        poured = self.output_of(run.id, a.pour_from, PourOutput)
        if a.operation == "weigh" and isinstance(poured, Skipped):
            return skip("no pour to weigh")

        def build() -> dict[str, Any]:
            return {"kind": "device", "device": layout.BALANCE, "operation": a.operation, "args": {}}

        execution = await self._execute(call, build)
        reading = execution.result or {}
        if not reading.get("stable") or reading.get("unit") != "g" or not isinstance(reading.get("net_g"), int | float):
            raise StepError(f"balance {a.operation}: no stable reading in grams ({reading})")
        if a.operation == "tare":
            flask = self._item(self.name_of(run, a.object))
            return self._outcome(
                execution,
                TareOutput,
                device_result=reading,
                measured_ml=0.0,
                receiver_at_tare_ml=flask.volume_ml,
                receiver_sd_at_tare_ml=flask.volume_sd_ml,
            )
        before = self.output_of(run.id, a.weighed_from, BalanceOutput)
        tare = self.output_of(run.id, a.tare_from, TareOutput)
        if (
            a.source is None
            or a.target_ml is None
            or not isinstance(poured, PourOutput)
            or not isinstance(tare, TareOutput)
            or not isinstance(before, BalanceOutput)
        ):
            raise StepError(f"weigh step {call.step.id}: no pour, tare or weighing before it to compare with")
        source = self._item(self.name_of(run, a.source))
        density = density_g_per_ml(source.contents)
        measured = float(reading["net_g"]) / density
        expected = poured.expected_received_ml
        target = self.number(run, a.target_ml)
        balance_sd = self.settings.balance_sd_g / density
        return self._outcome(
            execution,
            WeighOutput,
            device_result=reading,
            density_g_per_ml=density,
            target_ml=target,
            measured_ml=round(measured, 3),
            pour_measured_ml=round(measured - before.measured_ml, 3),
            planned_ml=expected,
            correction_ml=round(measured - before.measured_ml - expected, 3),
            deficit_ml=round(target - measured, 3),
            receiver_sd_ml=round(math.hypot(tare.receiver_sd_at_tare_ml or 0.0, balance_sd), 3),
        )

    # ---- computing steps ------------------------------------------------------------------------------

    def _aim(self, run: RunRow, a: PlanArgs) -> tuple[float | None, str]:
        """What a dosing pour aims at and why, or (None, why it is skipped): ``labpour.orchestrator.dosing``
        on what the balance weighed before."""
        rule = DosingRule.from_settings(self.settings)
        assert a.target_ml is not None and a.top_up is not None
        target = self.number(run, a.target_ml)
        if a.top_up == 0:
            return rule.first_aim(target)
        weighed = self.output_of(run.id, a.weighed_from, WeighOutput)
        if not isinstance(weighed, WeighOutput):
            return None, "the top-up before was not needed"
        return rule.top_up_aim(target, a.top_up, weighed.measured_ml, weighed.pour_measured_ml, weighed.planned_ml)

    def _save_image(self, run_id: str, name: str, data: bytes) -> str:
        folder = self.images_dir / run_id
        folder.mkdir(parents=True, exist_ok=True)
        (folder / name).write_bytes(data)
        return f"/runs/{run_id}/images/{name}"

    def image_path(self, run_id: str, name: str) -> Path | None:
        path = self.images_dir / run_id / name
        return path if path.is_file() and path.parent == self.images_dir / run_id else None

    @handles(AnalyzeArgs)
    async def _analyze(self, call: StepCall, a: AnalyzeArgs) -> StepOutcome:
        run = call.run
        captured = self.output_of(run.id, a.image_from, CaptureOutput)
        if not isinstance(captured, CaptureOutput):
            raise StepError("no microscope image to analyse")
        image_ref = captured.image
        data = (self.images_dir / run.id / image_ref.rsplit("/", 1)[1]).read_bytes()
        try:
            analysis = await self.vision.send(
                vision_api.analyze_cells(AnalyzeCellsRequest(image_base64=vision_api.encode_image(data)))
            )
        except ServiceError as exc:
            raise _service_error(exc, "vision /analyze-cells") from exc
        return StepOutcome(
            result=AnalyzeOutput(
                confluence=round(analysis.confluence_pct / 100.0, 4),
                confluence_pct=analysis.confluence_pct,
                cell_count=analysis.cell_count,
                mean_cell_area_px=analysis.mean_cell_area_px,
                image=image_ref,
                method=analysis.method,
            )
        )

    @handles(EstimateArgs)
    async def _estimate(self, call: StepCall, a: EstimateArgs) -> StepOutcome:
        """Camera → vision, fused with the inventory's belief. Every view in ``CAMERA_VIEWS`` in one request: vision
        answers their median, and views that disagree widen the interval, so one misread view cannot outvote the
        record. A view vision cannot read is dropped; none readable, too little vessel confidence, or far from the
        belief → the operator decides."""
        run, idx = call.run, call.idx
        name = self.name_of(run, a.object)
        container = self._item(name).container
        pngs: list[bytes] = []
        images: list[str] = []
        intrinsics: dict[str, float] | None = None
        poses: list[list[list[float]]] = []
        twin_truth: float | None = None
        for view in CAMERA_VIEWS:
            try:
                shot = await self.gateway.send(gw.camera_view(name, view=view))
            except ServiceError as exc:
                raise _service_error(exc, "gateway /camera") from exc
            pngs.append(shot.png)
            images.append(self._save_image(run.id, f"{idx:03d}-camera-{view}.png", shot.png))
            intrinsics = shot.intrinsics or intrinsics
            if shot.camera_pose is not None:
                poses.append(shot.camera_pose)
            # Recorded for the report only (estimate vs truth); never used to decide anything.
            twin_truth = shot.true_volume_ml
        kept = list(range(len(pngs)))
        estimate = None
        while kept:
            try:
                # One estimate over the views (the service averages them), with the masks for the report. With the
                # camera's pose for every view the level is read with the vessel's geometry (method geometry).
                estimate = await self.vision.send(
                    vision_api.estimate_volume(
                        EstimateVolumeRequest(
                            images_base64=[vision_api.encode_image(pngs[k]) for k in kept],
                            vessel=container,
                            return_masks=True,
                            intrinsics=CameraIntrinsics(**intrinsics) if intrinsics else None,
                            camera_poses=[poses[k] for k in kept] if len(poses) == len(pngs) else None,
                        )
                    )
                )
                break
            except ServiceError as exc:
                unreadable = _unreadable_image(exc, len(kept))
                if unreadable is None or len(kept) == 1:
                    raise _service_error(exc, "vision /estimate-volume") from exc
                # That view shows no vessel or cannot show its level: the others are estimated on their own.
                del kept[unreadable]
        assert estimate is not None  # the loop ends with an estimate or raises
        if not self._confident(estimate):
            raise StepError(
                f"volume estimate of {name} not confident after {len(pngs)} views "
                f"({estimate.volume_ml:.0f} mL, vessel confidence {estimate.vessel_confidence:.2f})"
            )
        images = [images[k] for k in kept]
        views: list[EstimateView] = []
        for image, per_image in zip(images, estimate.images, strict=True):
            stem = image.rsplit("/", 1)[1].removesuffix(".png")
            masks = {
                mask: self._save_image(run.id, f"{stem}-{mask}-mask.png", base64.b64decode(data))
                for mask, data in (per_image.masks_png or {}).items()
            }
            views.append(
                EstimateView(
                    image=image,
                    volume_ml=per_image.volume_ml,
                    confidence=per_image.vessel_confidence,
                    interval_ml=[per_image.interval_low_ml, per_image.interval_high_ml],
                    masks=masks,
                )
            )
        with self.store.read() as session:
            row = session.get(InventoryRow, name)
            prior = Belief(row.volume_ml, row.volume_sd_ml) if row else None
        camera_sd = sd_of_interval(estimate.interval_low_ml, estimate.interval_high_ml, estimate.interval_confidence)
        fused = fuse(prior, estimate.volume_ml, camera_sd) if prior else None
        if prior and fused and fused.disagreement_sigma > self.settings.max_volume_disagreement_sigma:
            raise StepError(
                f"the camera reads {estimate.volume_ml:.0f} mL in {name} (sd {camera_sd:.0f} mL), the "
                f"inventory believes {prior.volume_ml:.0f} ± {prior.sd_ml:.0f} mL: "
                f"{fused.disagreement_sigma:.1f} sd apart; check {name} and correct the inventory"
            )
        belief = fused.belief if fused else Belief(estimate.volume_ml, camera_sd)
        return StepOutcome(
            result=EstimateOutput(
                object=name,
                container=container,
                volume_ml=round(belief.volume_ml, 3),
                volume_sd_ml=round(belief.sd_ml, 3),
                camera_volume_ml=round(estimate.volume_ml, 3),
                camera_sd_ml=round(camera_sd, 3),
                interval_ml=[estimate.interval_low_ml, estimate.interval_high_ml],
                prior_volume_ml=round(prior.volume_ml, 3) if prior else None,
                prior_sd_ml=round(prior.sd_ml, 3) if prior else None,
                camera_weight=round(fused.camera_weight, 4) if fused else 1.0,
                disagreement_sigma=round(fused.disagreement_sigma, 3) if fused else None,
                confidence=estimate.vessel_confidence,
                views_used=len(estimate.images),
                model_variant=estimate.model_variant,
                method=estimate.method,
                low_confidence=estimate.low_confidence,
                views=views,
                twin_true_volume_ml=twin_truth,
            )
        )

    def _confident(self, estimate: EstimateVolumeResponse) -> bool:
        # A reading vision flags low_confidence is still used: its interval (so its weight in the belief) says how
        # little it knows.
        return bool(estimate.vessel_found) and estimate.vessel_confidence >= self.settings.min_volume_confidence

    @handles(PlanArgs)
    async def _plan(self, call: StepCall, a: PlanArgs) -> StepOutcome:
        run = call.run
        if self.output_of(run.id, a.start_from, EstimateOutput) is None:
            raise StepError(f"no volume estimate from step {a.start_from}")
        source, receiver = self._item(self.name_of(run, a.source)), self._item(self.name_of(run, a.receiver))
        # The estimate set the belief; pours planned since have moved it.
        start = source.volume_ml
        why = None
        if a.split_of is not None:
            target = start / float(a.split_of)
        elif a.top_up is not None:
            aim, why = self._aim(run, a)
            if aim is None:
                return skip(why)
            target = aim
        elif a.target_ml is not None:
            target = self.number(run, a.target_ml)
        else:
            raise StepError(f"plan step {call.step.id} has no target")
        request = PlanPourRequest(
            container=source.container,
            receiver=receiver.container,
            start_volume_ml=max(start, 0.1),
            target_volume_ml=max(target, 0.1),
        )
        try:
            plan: PlanPourResponse = await self.planner.send(pl.plan_pour(request))
        except ServiceError as exc:
            raise _service_error(exc, "planner /plan-pour") from exc
        return StepOutcome(
            result=PlanOutput(
                start_volume_ml=round(request.start_volume_ml, 3),
                target_ml=round(request.target_volume_ml, 3),
                aim=why,
                planned_received_ml=plan.predicted_received_ml,
                planned_spill_ml=plan.predicted_spill_ml,
                stop_angle_deg=plan.stop_angle_deg,
                plan=plan,
            )
        )


def _small(value: Any) -> Any:
    """Keep device results in the journal, minus large blobs."""
    if isinstance(value, dict):
        return {k: _small(v) for k, v in value.items() if not (isinstance(v, str) and len(v) > 2000)}
    return value


_UNHANDLED = {kind.kind for kind in StepArgs.__subclasses__()} - {kind.kind for kind in HANDLERS}
assert not _UNHANDLED, f"step kinds without a handler: {_UNHANDLED}"
