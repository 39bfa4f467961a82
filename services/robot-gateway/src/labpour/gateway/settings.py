"""Settings of the robot gateway (env prefix ``LABPOUR_GATEWAY_``)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from labpour.core.settings import ServiceSettings


class GatewaySettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="LABPOUR_GATEWAY_", extra="ignore")

    port: int = Field(8003, ge=0, le=65535, description="HTTP port.")
    # Pour plans may carry long waypoint lists and their URScript program.
    max_body_bytes: int = Field(8 * 1_048_576, ge=1, description="Largest request body accepted; larger bodies get 413.")
    # The twin listens on UR's own port numbers so UR clients need no configuration.
    ur_bind_host: str = Field("127.0.0.1", description="Interface the twin's UR sockets bind to.")
    dashboard_port: int = Field(29999, ge=0, le=65535, description="UR dashboard server port.")
    primary_port: int = Field(30001, ge=0, le=65535, description="UR primary interface port.")
    secondary_port: int = Field(30002, ge=0, le=65535, description="UR secondary interface port.")
    realtime_port: int = Field(30003, ge=0, le=65535, description="UR real-time interface port.")
    rtde_port: int = Field(30004, ge=0, le=65535, description="UR RTDE port.")
    speed_factor: str = Field("1", description="Twin speed: a factor of real time (e.g. 1, 10) or 'max'.")
    seed: int = Field(0, description="Seed of the twin's randomisation (pour model parameters, camera scenes).")
    # The vision models are trained on 'pbr' renders at 8 spp: the camera shows them the same kind of image
    # (at 640×480 it costs about as much as 'raster').
    camera_method: str = Field("pbr", description="Renderer method for GET /camera: 'pbr' (Mitsuba) or 'raster'.")
    camera_spp: int = Field(8, ge=1, le=1024, description="Samples per pixel for the 'pbr' camera method.")
    backend: Literal["twin", "ur"] = Field(
        "twin", description="'twin' (the PyBullet UR5e twin) or 'ur' (a UR controller at ur_host)."
    )
    ur_host: str = Field("127.0.0.1", description="Host of the UR controller for backend 'ur'.")
    ur_dashboard_port: int = Field(29999, ge=1, le=65535, description="Dashboard port of the UR controller (backend 'ur').")
    ur_secondary_port: int = Field(30002, ge=1, le=65535, description="Secondary port of the UR controller (backend 'ur').")
    ur_rtde_port: int = Field(30004, ge=1, le=65535, description="RTDE port of the UR controller (backend 'ur').")
    ur_program_start_s: float = Field(
        2.0,
        gt=0,
        le=60,
        description="How long a program sent to the UR controller "
        "may take to show as running on RTDE (backend 'ur'); one never seen running by "
        "then has ended between two RTDE packages.",
    )
    ur_rtde_stale_s: float = Field(
        0.5,
        gt=0,
        le=30,
        description="Oldest RTDE sample taken as the UR's present state (backend 'ur'); with none "
        "fresher, /state answers 503, a running job fails and the stream is reconnected.",
    )
    ur_rtde_reconnect_max_s: float = Field(
        2.0,
        gt=0,
        le=60,
        description="Longest wait between two attempts to reconnect RTDE to the UR controller (backend 'ur'); "
        "the waits double up to it.",
    )
    ur_secondary_stale_s: float = Field(
        1.0,
        gt=0,
        le=30,
        description="Longest silence of the UR controller's secondary interface taken as the link being up "
        "(backend 'ur'; the controller sends its state there at 10 Hz); past it, /state and /ready answer 503, "
        "a running job fails and the connection is made again.",
    )
    ur_secondary_reconnect_max_s: float = Field(
        2.0,
        gt=0,
        le=60,
        description="Longest wait between two attempts to reconnect the secondary interface to the UR controller "
        "(backend 'ur'); the waits double up to it.",
    )
    serve_ur_sockets: bool = Field(True, description="Serve the twin's UR sockets (backend 'twin').")

    def speed(self) -> float | None:
        """The speed factor as a number, None for 'max'."""
        if self.speed_factor.strip().lower() == "max":
            return None
        value = float(self.speed_factor)
        if value <= 0:
            raise ValueError("speed_factor must be positive or 'max'")
        return value
