"""Robot backends behind the gateway's one front end: the twin (``backends.twin``) and a real UR controller
(``backends.ur``), both ``RobotBackend`` (``backends.base``)."""

from __future__ import annotations

from labpour.gateway.backends.base import RobotBackend
from labpour.gateway.settings import GatewaySettings


def create_backend(settings: GatewaySettings) -> RobotBackend:
    """The backend the settings name: ``twin`` (serving UR's sockets unless told not to) or ``ur``."""
    if settings.backend == "ur":
        from labpour.gateway.backends.ur import URBackend

        return URBackend(
            settings.ur_host,
            dashboard_port=settings.ur_dashboard_port,
            secondary_port=settings.ur_secondary_port,
            rtde_port=settings.ur_rtde_port,
            seed=settings.seed,
            program_start_s=settings.ur_program_start_s,
            rtde_stale_s=settings.ur_rtde_stale_s,
            rtde_reconnect_max_s=settings.ur_rtde_reconnect_max_s,
            secondary_stale_s=settings.ur_secondary_stale_s,
            secondary_reconnect_max_s=settings.ur_secondary_reconnect_max_s,
        )
    from labpour.gateway.backends.twin import TwinBackend

    twin = TwinBackend(speed_factor=settings.speed(), seed=settings.seed)
    if settings.serve_ur_sockets:
        twin.serve_ur_sockets(
            settings.ur_bind_host,
            {
                "dashboard": settings.dashboard_port,
                "primary": settings.primary_port,
                "secondary": settings.secondary_port,
                "realtime": settings.realtime_port,
                "rtde": settings.rtde_port,
            },
            settings.state_dir / "programs",
        )
    return twin
