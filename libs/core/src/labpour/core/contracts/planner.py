"""Pour planner contracts: ``POST /plan-pour`` and the trajectory format the gateway executes."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from labpour.core.contracts.common import Pose6, Vec3

DEFAULT_RECEIVER = "Cell_Flask_160mL"


class PourWaypoint(BaseModel):
    t_s: float = Field(description="Time from the start of the pour (s).")
    angle_deg: float = Field(description="Pouring angle θ at this time (deg).")
    tcp_pose: Pose6 = Field(description="Tool pose in the robot's base frame.")


class PourTrajectory(BaseModel):
    """Rotation about the liquid exit point: rotate at ω to θ_stop, hold, rotate back."""

    frame: Literal["base"] = "base"
    start_tcp_pose: Pose6
    exit_point: Vec3 = Field(description="Centre of rotation (liquid exit point) in the base frame (m).")
    rotation_axis: Vec3 = Field(description="Unit axis of the pouring rotation in the base frame.")
    angular_speed_deg_s: float
    stop_angle_deg: float
    hold_s: float
    duration_s: float
    controller_rate_hz: float = 500.0
    waypoints: list[PourWaypoint]


class PlanPourRequest(BaseModel):
    container: str = Field(description="Catalogue name of the container poured from.", examples=["Gibco_500mL"])
    receiver: str = Field(DEFAULT_RECEIVER, description="Catalogue name of the receiving container.")
    start_volume_ml: float = Field(gt=0, description="Liquid in the pouring container before the pour (mL).")
    target_volume_ml: float = Field(gt=0, description="Volume to deliver into the receiver (mL).")
    max_spill_ml: float | None = Field(None, ge=0, description="Reject plans predicted to spill more than this.")
    method: Literal["surface", "lookup"] = Field("surface", description="Response surface (default) or table lookup.")
    start_tcp_pose: Pose6 | None = Field(
        None, description="Tool pose at the start of the pour; default: the cell's holder pose."
    )

    model_config = {"json_schema_extra": {"examples": [
        {"container": "Gibco_500mL", "receiver": "Cell_Flask_160mL", "start_volume_ml": 300, "target_volume_ml": 30}
    ]}}


class PredictionInterval(BaseModel):
    received_low_ml: float
    received_high_ml: float
    std_ml: float = Field(description="Spread of received volume among neighbouring simulations (mL).")
    neighbours: int = Field(description="Number of pool simulations the estimate rests on.")


class CurvePoint(BaseModel):
    t_s: float = Field(description="Time from the start of the rotation (s).")
    received_ml: float


class PlanPourResponse(BaseModel):
    container: str
    receiver: str
    method: Literal["surface", "lookup"]
    start_volume_ml: float
    target_volume_ml: float
    stop_angle_deg: float
    stop_time_s: float
    angular_speed_deg_s: float
    predicted_received_ml: float
    predicted_spill_ml: float
    cost_ml: float
    uncertainty: PredictionInterval
    near_pool_edge: bool = False
    warnings: list[str] = []
    trajectory: PourTrajectory
    urscript: str = Field(description="Ready-to-run URScript program for the gateway.")
    pool_hash: str
    simulated_start_volume_ml: float | None = Field(
        None, description="Start volume of the simulation the plan rests on (lookup: the chosen row's).")
    received_curve: list[CurvePoint] = Field(
        [], description="Received volume over time of the simulated pour nearest to this plan (lookup: the chosen "
                        "row's); its parameters are in curve_pour.")
    curve_pour: dict[str, float] | None = Field(
        None, description="start_volume_ml, stop_angle_deg and hold_s of the simulated pour the curve comes from.")


class CoveredRange(BaseModel):
    low: float
    high: float


class PlannablePair(BaseModel):
    receiver: str
    pours: int = Field(description="Simulated pours this pair's plans rest on.")
    start_volume_ml: CoveredRange = Field(description="Start volumes the pool covers; requests outside get 422.")
    stop_angle_deg: CoveredRange
    hold_s: CoveredRange
    angular_speed_deg_s: float
    received_ml: CoveredRange | None = Field(
        None, description="Received volumes the simulations produced; targets far above the high end get 422.")


class ContainerEntry(BaseModel):
    name: str
    capacity_ml: float = Field(description="Largest usable liquid volume (catalogue).")
    plannable: bool = Field(description="Whether the pool holds enough pours from this container to plan.")
    receivers: list[PlannablePair] = []


class ContainersResponse(BaseModel):
    default_receiver: str = DEFAULT_RECEIVER
    containers: list[ContainerEntry]


class PoolPair(BaseModel):
    container: str
    receiver: str
    pours: int
    ranges: dict[str, list[float]]
    angular_speed_deg_s: list[float]
    received_ml: list[float]
    spilled_ml: list[float]
    particle_volume_ml: float


class PoolSummary(BaseModel):
    pours: int
    pool_hash: str
    engine: str | None = None
    pour_wall_s_total: float | None = None
    pairs: list[PoolPair]
    sweep: dict[str, object] | None = None
