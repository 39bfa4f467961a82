"""Settings of the orchestrator (env prefix ``LABPOUR_ORCHESTRATOR_``)."""

from __future__ import annotations

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from labpour.core.settings import ServiceSettings
from labpour.orchestrator.dosing import DosingRule
from labpour.orchestrator.workflows import MAX_TOP_UPS


class OrchestratorSettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="LABPOUR_ORCHESTRATOR_", extra="ignore")

    port: int = Field(8000, ge=0, le=65535, description="HTTP port.")
    vision_url: str = Field("http://127.0.0.1:8001", description="Base URL of the vision service.")
    planner_url: str = Field("http://127.0.0.1:8002", description="Base URL of the pour planner.")
    gateway_url: str = Field("http://127.0.0.1:8003", description="Base URL of the robot gateway.")
    service_token: str | None = Field(None, description="Bearer token the orchestrator presents to the other services.")
    database_url: str | None = Field(
        None, description="SQLAlchemy URL of the run store; default: SQLite (WAL) in state_dir/orchestrator.sqlite3."
    )
    webhook_secret: str = Field(
        "labpour-dev-webhook-secret", description="HMAC-SHA256 key of the completion webhooks' X-LabPour-Signature."
    )
    webhook_max_attempts: int = Field(6, ge=1, description="Deliveries tried before a webhook is marked failed.")
    webhook_backoff_s: float = Field(1.0, gt=0, description="First retry delay; doubles per attempt (max 60 s).")
    webhook_timeout_s: float = Field(5.0, gt=0)
    step_attempts: int = Field(
        3, ge=1, description="Tries of a step whose dependency is down before the run waits for an operator."
    )
    step_backoff_s: float = Field(1.0, ge=0, description="First delay between step tries; doubles per try.")
    service_timeout_s: float = Field(30.0, gt=0, description="HTTP timeout of a call to another service.")
    service_retries: int = Field(3, ge=1, description="Transport-level tries of a retry-safe call.")
    execution_poll_s: float = Field(0.05, gt=0, description="How often an execution in flight is polled.")
    execution_timeout_s: float = Field(600.0, gt=0, description="Wall-clock limit for one gateway execution.")
    min_volume_confidence: float = Field(
        0.5,
        ge=0,
        le=1,
        description="Below this vessel confidence (the lower of the views') a volume estimate goes to the operator.",
    )
    entered_volume_sd_fraction: float = Field(
        0.02,
        ge=0,
        le=1,
        description="Uncertainty (standard deviation, as a fraction) of a volume a person entered or "
        "the cell's start state gave; 0.02 suits a supplier-filled bottle, a reading off "
        "a bottle's graduation is coarser.",
    )
    max_volume_disagreement_sigma: float = Field(
        4.0,
        gt=0,
        description="A camera estimate further than this many standard deviations from the believed "
        "volume stops the run for the operator (a swapped bottle, a wrong record).",
    )
    pour_repeatability_fraction: float = Field(
        0.15,
        ge=0,
        le=1,
        description="sd of what a pour delivers from one pour to the next, as a fraction of it, "
        "added to the plan's own sd in the inventory's belief (the twin's per-pour "
        "variations give 10–17 %, flask and media bottle; bench_pour_floor).",
    )
    # How an add-liquid module doses (labpour.orchestrator.dosing); the defaults are DosingRule's.
    pour_top_ups: int = Field(
        DosingRule.top_ups,
        ge=0,
        le=MAX_TOP_UPS,
        description="Top-up pours after the first pour of an add-liquid module, each weighed "
        "on the balance under the flask holder; 0: one open-loop pour to the target.",
    )
    pour_first_fraction: float = Field(
        DosingRule.first_fraction, gt=0, le=1, description="With top-ups, the first pour aims at this fraction of the target."
    )
    pour_tolerance_ml: float = Field(
        DosingRule.tolerance_ml, ge=0, description="No top-up once the weighed volume is this close to the target."
    )
    top_up_min_delivery: float = Field(
        DosingRule.min_delivery,
        gt=0,
        le=1,
        description="Least share of its plan a top-up is assumed to deliver when "
        "the next top-up's aim is scaled by the share the one before "
        "delivered.",
    )
    balance_sd_g: float = Field(
        0.02,
        ge=0,
        description="Standard deviation of a net reading of the balance under "
        "the flask holder (tare and reading; 0.01 g class: 0.014 g).",
    )
    engine: bool = Field(True, description="Run the step engine in this process (off: API only).")
