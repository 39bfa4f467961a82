"""The pour planner's HTTP app: ``POST /plan-pour``, ``GET /containers``, ``GET /pool``."""

from __future__ import annotations

import functools
import math
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

import numpy as np
from fastapi import APIRouter, FastAPI, Request, Response
from pydantic_core import to_json
from threadpoolctl import threadpool_limits

from labpour.core.app import create_app as create_service_app
from labpour.core.containers import CONTAINERS, UnknownContainerError, get_container
from labpour.core.contracts.planner import (
    DEFAULT_RECEIVER,
    UR_CONTROLLER_RATE_HZ,
    ContainerEntry,
    ContainersResponse,
    CoveredRange,
    PlannablePair,
    PlanPourRequest,
    PlanPourResponse,
    PoolSummary,
)
from labpour.core.problems import ProblemError
from labpour.planner import __version__
from labpour.planner.planner import Plan, Planner, PlanningError
from labpour.planner.pool import Pool, shipped_pool_dir
from labpour.planner.settings import PlannerSettings
from labpour.planner.trajectory import GripGeometry, PourFrame, PourProfile, urscript_program

SERVICE_NAME = "pour-planner"


@functools.cache
def grip_for(container: str) -> GripGeometry:
    c = get_container(container)
    lever, angle = c.pour_lever(c.pour_start_tilt_rad)
    return GripGeometry(lever, angle)


MAX_CURVE_POINTS = 100
FRAMES_KEPT = 256  # pour frames by (container, start pose): the default pose's, and recent ones a client names


def received_curve(pool: Pool, row: int | None) -> tuple[list[dict[str, float]], dict[str, float] | None]:
    """(points of ``CurvePoint``, the pour's ``curve_pour``) of one pool row's received curve, as plain values."""
    curve = pool.curve(row) if row is not None else None
    if curve is None or row is None:
        return [], None
    t, v = curve
    t, v = t[t >= 0.0], v[t >= 0.0]  # from the start of the rotation (the simulation settles the liquid first)
    if len(t) == 0:
        return [], None
    keep = np.unique(np.linspace(0, len(t) - 1, min(len(t), MAX_CURVE_POINTS)).round().astype(int))
    r = pool.rows[row]
    source = {
        "start_volume_ml": float(r["start_volume_ml"]),
        "stop_angle_deg": float(r["stop_angle_deg"]),
        "hold_s": float(r["hold_s"]),
    }
    times, received = _rounded(t[keep].tolist(), 4), _rounded(v[keep].tolist(), 3)
    return [{"t_s": a, "received_ml": b} for a, b in zip(times, received, strict=True)], source


def _rounded(values: list[float], digits: int) -> list[float]:
    """``round(v, digits)`` of every value: "%.Nf" rounds to the same nearest decimal as ``round`` does, and reading it
    back gives the same float; formatted in one string, at half the cost of a ``round`` each."""
    return list(map(float, (f"%.{digits}f " * len(values) % tuple(values)).split()))


class PlanAnswers:
    """Writes the answer to a plan: ``PlanPourResponse``'s fields, in its order, as plain values encoded once
    (pydantic-core's JSON encoder, the one ``model_dump_json`` uses). Building the nested models of an answer
    (its ~40 waypoints and 100 curve points each validated) took longer than the lookup itself; the values come
    from the planner and the trajectory code, and the contract tests hold answers to the model. Kept between
    plans: a pool row's received curve (a pool pour's curve never changes) and the pour frame of a container and
    start pose."""

    def __init__(self, settings: PlannerSettings, pool: Pool) -> None:
        self.settings = settings
        self.pool = pool
        self.direction = np.asarray(settings.pour_direction, dtype=np.float64)
        self.waypoint_step_rad = math.radians(settings.waypoint_step_deg)
        self.curves: dict[int | None, tuple[list[dict[str, float]], dict[str, float] | None]] = {}
        self.frame = functools.lru_cache(maxsize=FRAMES_KEPT)(self._frame)

    def _frame(self, container: str, pose: tuple[float, ...]) -> PourFrame:
        return PourFrame.of(np.array(pose, dtype=np.float64), grip_for(container), self.direction)

    def curve(self, row: int | None) -> tuple[list[dict[str, float]], dict[str, float] | None]:
        if row not in self.curves:
            self.curves[row] = received_curve(self.pool, row)
        return self.curves[row]

    def body(self, req: PlanPourRequest, plan: Plan) -> dict[str, Any]:
        pose = [float(v) for v in (req.start_tcp_pose or self.settings.start_tcp_pose)]
        frame = self.frame(req.container, tuple(pose))
        profile = PourProfile(math.radians(plan.angular_speed_deg_s), math.radians(plan.stop_angle_deg), plan.hold_s)
        path = frame.path(profile, profile.waypoint_times(self.waypoint_step_rad))
        times, angles, poses = path.t_s.tolist(), np.degrees(path.angle_rad).tolist(), path.tcp_poses.tolist()
        curve, curve_pour = self.curve(plan.pool_row)
        trajectory = {
            "frame": "base",
            "start_tcp_pose": pose,
            "exit_point": path.exit_point.tolist(),
            "rotation_axis": path.rotation_axis.tolist(),
            "angular_speed_deg_s": plan.angular_speed_deg_s,
            "stop_angle_deg": plan.stop_angle_deg,
            "hold_s": plan.hold_s,
            "duration_s": profile.duration_s,
            "controller_rate_hz": UR_CONTROLLER_RATE_HZ,
            "waypoints": [{"t_s": t, "angle_deg": a, "tcp_pose": p} for t, a, p in zip(times, angles, poses, strict=True)],
        }
        return {
            "container": req.container,
            "receiver": req.receiver,
            "method": req.method,
            "start_volume_ml": req.start_volume_ml,
            "target_volume_ml": req.target_volume_ml,
            "stop_angle_deg": plan.stop_angle_deg,
            "stop_time_s": plan.hold_s,
            "angular_speed_deg_s": plan.angular_speed_deg_s,
            "predicted_received_ml": plan.predicted_received_ml,
            "predicted_spill_ml": plan.predicted_spill_ml,
            "cost_ml": plan.cost_ml,
            "uncertainty": {
                "received_low_ml": plan.received_low_ml,
                "received_high_ml": plan.received_high_ml,
                "std_ml": plan.std_ml,
                "neighbours": plan.neighbours,
            },
            "near_pool_edge": plan.near_edge,
            "warnings": plan.warnings,
            "trajectory": trajectory,
            "urscript": urscript_program(path),
            "pool_hash": self.pool.digest,
            "simulated_start_volume_ml": plan.simulated_start_ml,
            "received_curve": curve,
            "curve_pour": dict(curve_pour) if curve_pour is not None else None,
        }

    def json(self, req: PlanPourRequest, plan: Plan) -> bytes:
        return to_json(self.body(req, plan))


def _check_request(req: PlanPourRequest) -> None:
    for field, name in (("body.container", req.container), ("body.receiver", req.receiver)):
        try:
            get_container(name)
        except UnknownContainerError as exc:
            raise ProblemError(422, str(exc), field=field, valid=list(CONTAINERS)) from None
    capacity = get_container(req.container).capacity_ml
    if not math.isfinite(req.start_volume_ml) or req.start_volume_ml > capacity:
        raise ProblemError(
            422,
            f"start volume {req.start_volume_ml:g} mL exceeds the capacity of {req.container} ({capacity:.1f} mL)",
            field="body.start_volume_ml",
            valid=[0.0, round(capacity, 2)],
        )
    if req.target_volume_ml >= req.start_volume_ml:
        raise ProblemError(
            422,
            f"target {req.target_volume_ml:g} mL must be less than the start volume {req.start_volume_ml:g} mL",
            field="body.target_volume_ml",
            valid=[0.0, req.start_volume_ml],
        )


def create_app(settings: PlannerSettings | None = None) -> FastAPI:
    settings = settings or PlannerSettings()
    pool_dir = settings.pool_dir or shipped_pool_dir()
    holder: dict[str, object] = {}
    # One BLAS thread: a plan's products are small (the grid's largest is 193 x 512 by 512 x 33), and OpenBLAS's own
    # threads, on top of the server's, made that one take 16 ms instead of 0.13 ms on a busy two-core machine.
    threadpool_limits(1, user_api="blas")

    def planner() -> Planner:
        if "planner" not in holder:
            holder["planner"] = Planner(Pool.load(pool_dir))
        return holder["planner"]  # type: ignore[return-value]

    def answers() -> PlanAnswers:
        if "answers" not in holder:
            holder["answers"] = PlanAnswers(settings, planner().pool)
        return holder["answers"]  # type: ignore[return-value]

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        planner()  # fit the surfaces once at start-up
        yield

    def ready(app: FastAPI) -> str | None:
        return None if planner().models else f"no plannable pool in {pool_dir}"

    router = APIRouter(tags=["planner"])

    # On the event loop, not in the threadpool: a plan is a few milliseconds of CPU that holds the GIL, and the two
    # hand-offs to a worker thread and back (the route and its response) cost a busy machine more than the plan.
    # The answer is written as plain values and encoded once (PlanAnswers); response_model documents it.
    @router.post("/plan-pour", response_model=PlanPourResponse, summary="Plan a pour (rotation about the exit point)")
    async def plan_pour(req: PlanPourRequest, request: Request) -> Response:
        _check_request(req)
        p = planner()
        try:
            plan = p.plan(req.container, req.receiver, req.start_volume_ml, req.target_volume_ml, req.max_spill_ml, req.method)
        except PlanningError as exc:
            extra: dict[str, Any] = {"valid": exc.valid} if exc.valid else {}
            raise ProblemError(422, exc.detail, field=exc.field, **extra) from None
        request.app.state.plans_total.labels(req.method).inc()
        return Response(answers().json(req, plan), media_type="application/json")

    @router.get("/containers", response_model=ContainersResponse, summary="What can be planned, and the covered ranges")
    def containers() -> ContainersResponse:
        p = planner()
        out = []
        for name, c in CONTAINERS.items():
            pairs = []
            for (src, rcv), m in p.models.items():
                if src != name:
                    continue
                cov = m.covered()
                pairs.append(
                    PlannablePair(
                        receiver=rcv,
                        pours=len(m.sl),
                        start_volume_ml=CoveredRange(low=cov["start_volume_ml"][0], high=cov["start_volume_ml"][1]),
                        stop_angle_deg=CoveredRange(low=cov["stop_angle_deg"][0], high=cov["stop_angle_deg"][1]),
                        hold_s=CoveredRange(low=cov["hold_s"][0], high=cov["hold_s"][1]),
                        angular_speed_deg_s=m.speed,
                        received_ml=CoveredRange(low=float(m.sl.received_ml.min()), high=float(m.sl.received_ml.max())),
                    )
                )
            out.append(ContainerEntry(name=name, capacity_ml=round(c.capacity_ml, 2), plannable=bool(pairs), receivers=pairs))
        return ContainersResponse(default_receiver=DEFAULT_RECEIVER, containers=out)

    @router.get("/pool", response_model=PoolSummary, summary="Summary of the simulation pool")
    def pool() -> PoolSummary:
        return PoolSummary.model_validate(planner().pool.summary())

    app = create_service_app(
        name=SERVICE_NAME,
        version=__version__,
        settings=settings,
        description="Pours about the liquid exit point, planned from a particle-simulation pool",
        routers=[router],
        lifespan=lifespan,
        readiness=[ready],
    )
    app.state.plans_total = app.state.metrics.counter("planner_plans_total", "Pour plans made", ("method",))
    return app
