"""The inventory routes: the record of the cell's objects, its corrections and its journal."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import select

from labpour.core.app import problem_responses
from labpour.core.clients import ServiceError
from labpour.core.contracts.orchestrator import (
    TERMINAL_STATUSES,
    Inventory,
    InventoryChange,
    InventoryCorrection,
    InventoryEntry,
    InventoryItem,
)
from labpour.core.problems import ProblemError
from labpour.orchestrator import inventory as inv
from labpour.orchestrator.api.deps import HandlersDep, SettingsDep, StoreDep
from labpour.orchestrator.api.routes import found_or_404
from labpour.orchestrator.belief import entered_sd_ml, unknown_fill
from labpour.orchestrator.settings import OrchestratorSettings
from labpour.orchestrator.store import (
    InventoryChangeRow,
    InventoryRow,
    RunRow,
    Store,
    utcnow,
)

router = APIRouter()


def _entered_sd_ml(volume_ml: float, settings: OrchestratorSettings) -> float:
    return float(entered_sd_ml(volume_ml, settings.entered_volume_sd_fraction))


def _all_items(store: Store) -> Inventory:
    with store.read() as session:
        return Inventory(items=[inv.item_of(r) for r in session.scalars(select(InventoryRow).order_by(InventoryRow.name))])


def _active_run(store: Store) -> str | None:
    with store.read() as session:
        return session.scalar(select(RunRow.id).where(RunRow.status.in_(("running", "waitingForOperator"))))


@router.get(
    "/inventory",
    response_model=Inventory,
    tags=["inventory"],
    summary="Flasks, bottles, waste: location, contents, volume, cap",
    responses=problem_responses(503),
)
async def get_inventory(store: StoreDep, handlers: HandlersDep) -> Inventory:
    try:
        await handlers.ensure_inventory()
    except ServiceError as exc:
        raise ProblemError(503, f"The cell's inventory is not known yet (robot gateway: {exc})") from exc
    return await run_in_threadpool(_all_items, store)


@router.patch(
    "/inventory/{name}",
    response_model=InventoryItem,
    tags=["inventory"],
    summary="Correct what the record says about an object (journalled)",
    responses=problem_responses(404),
)
def correct_inventory(name: str, body: InventoryCorrection, store: StoreDep, settings: SettingsDep) -> InventoryItem:
    changes = body.model_dump(exclude_none=True, exclude={"note"})
    if not changes:
        raise ProblemError(422, "Give at least one of volume_ml, volume_sd_ml, location, contents, capped", field="body")
    if "volume_ml" in changes:
        changes.setdefault("volume_sd_ml", _entered_sd_ml(changes["volume_ml"], settings))
    with store.write() as session:
        row = found_or_404(session.get(InventoryRow, name), f"No object {name} in the inventory", field="path.name")
        if "volume_ml" in changes and row.capacity_ml is not None and changes["volume_ml"] > row.capacity_ml:
            raise ProblemError(
                422,
                f"{changes['volume_ml']} mL exceeds the capacity of {name} ({row.container}, {row.capacity_ml:g} mL)",
                field="body.volume_ml",
            )
        if row.reserved_by:
            active = session.get(RunRow, row.reserved_by)
            if active is not None and active.status == "running":
                raise ProblemError(
                    409,
                    f"{name} is in use by run {row.reserved_by}; correct it when the run waits for an operator or has finished",
                    field="path.name",
                )
        inv.apply_changes(session, name, changes, "correction", body.note)
        return inv.item_of(row)


@router.put(
    "/inventory/{name}",
    response_model=InventoryItem,
    tags=["inventory"],
    summary="Record an object a person put into the cell (or replace its record)",
)
def put_inventory(name: str, body: InventoryEntry, store: StoreDep, settings: SettingsDep) -> InventoryItem:
    if not 1 <= len(name) <= 100:
        raise ProblemError(422, "name must be 1 to 100 characters", field="path.name")
    try:
        capacity = inv.capacity_ml(body.container)
    except LookupError as exc:
        raise ProblemError(422, f"Unknown container {body.container!r}", field="body.container") from exc
    if body.volume_ml is not None and body.volume_ml > capacity:
        raise ProblemError(
            422, f"{body.volume_ml} mL exceeds the capacity of {body.container} ({capacity:g} mL)", field="body.volume_ml"
        )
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
            fields["volume_sd_ml"] = _entered_sd_ml(body.volume_ml, settings)
        if row is None:
            row = InventoryRow(name=name, capacity_ml=capacity, updated_at=utcnow(), **fields)
            session.add(row)
            session.add(
                InventoryChangeRow(at=row.updated_at, name=name, source="correction", changes={"created": fields}, note=body.note)
            )
        else:
            row.kind, row.container, row.capacity_ml = body.kind, body.container, capacity
            inv.apply_changes(session, name, {k: fields[k] for k in inv.EDITABLE}, "correction", body.note)
        session.flush()
        return inv.item_of(row)


@router.post(
    "/inventory/sync",
    response_model=Inventory,
    tags=["inventory"],
    summary="Replace the record with the cell's state as the robot gateway reports it",
    responses=problem_responses(503),
)
async def sync_inventory(store: StoreDep, handlers: HandlersDep) -> Inventory:
    active = await run_in_threadpool(_active_run, store)
    if active:
        raise ProblemError(409, f"Run {active} holds the cell; sync when no run is running or waiting for an operator")
    try:
        await handlers.resync_inventory()
    except ServiceError as exc:
        raise ProblemError(503, f"Robot gateway unavailable: {exc}") from exc
    return await run_in_threadpool(_all_items, store)


@router.get(
    "/inventory/changes",
    response_model=list[InventoryChange],
    tags=["inventory"],
    summary="The inventory journal: workflow effects and corrections",
)
def inventory_changes(
    store: StoreDep, name: str | None = None, limit: Annotated[int, Query(ge=1, le=1000)] = 200
) -> list[InventoryChange]:
    query = select(InventoryChangeRow)
    if name:
        query = query.where(InventoryChangeRow.name == name)
    with store.read() as session:
        return [inv.change_of(r) for r in session.scalars(query.order_by(InventoryChangeRow.seq.desc()).limit(limit))]
