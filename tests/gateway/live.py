"""A gateway process of its own for tests that speak UR's sockets.

ur_rtde always connects to RTDE on port 30004 (and its control interface to the dashboard on 29999 and
the script port 30002), python-urx to 30002: each gateway binds a loopback address of its own (127.x.y.z),
which leaves 127.0.0.1's ports alone.
"""

from __future__ import annotations

import contextlib
import os
import random
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx

from labpour.core.testing import eventually
from labpour.gateway.settings import GatewaySettings

UR_STANDARD_PORTS = {"dashboard": 29999, "primary": 30001, "secondary": 30002, "realtime": 30003, "rtde": 30004}


def _free_port(host: str) -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


class LiveGateway:
    def __init__(self, ur_host: str, ports: dict[str, int], http: str, programs: Path, process: subprocess.Popen[bytes]) -> None:
        self.ur_host, self.ports, self.http, self.programs = ur_host, ports, http, programs
        self.process = process

    def state(self) -> dict[str, Any]:
        return httpx.get(f"{self.http}/state", timeout=10).json()  # type: ignore[no-any-return]


def _bindable(host: str, port: int) -> bool:
    try:
        with socket.socket() as s:
            s.bind((host, port))
        return True
    except OSError:
        return False


@contextlib.contextmanager
def live_gateway(state_dir: Path, speed_factor: str, *, standard_ports: bool = False) -> Iterator[LiveGateway]:
    """A gateway process; with ``standard_ports`` every UR socket is on UR's own port number (clients that
    cannot be told another one), else only RTDE is."""
    needed = list(UR_STANDARD_PORTS.values()) if standard_ports else [UR_STANDARD_PORTS["rtde"]]
    for _ in range(40):
        ur_host = f"127.{random.randint(1, 254)}.{random.randint(1, 254)}.{random.randint(2, 254)}"
        if all(_bindable(ur_host, port) for port in needed):
            break
    if standard_ports:
        ports = dict(UR_STANDARD_PORTS)
    else:
        ports = {
            "dashboard": _free_port(ur_host),
            "primary": _free_port(ur_host),
            "secondary": _free_port(ur_host),
            "realtime": _free_port(ur_host),
            "rtde": 30004,
        }
    http_port = _free_port("127.0.0.1")
    env = dict(
        os.environ,
        LABPOUR_GATEWAY_HOST="127.0.0.1",
        LABPOUR_GATEWAY_PORT=str(http_port),
        LABPOUR_GATEWAY_STATE_DIR=str(state_dir),
        LABPOUR_GATEWAY_SPEED_FACTOR=speed_factor,
        LABPOUR_GATEWAY_UR_BIND_HOST=ur_host,
        LABPOUR_GATEWAY_LOG_LEVEL="WARNING",
        LABPOUR_GATEWAY_DASHBOARD_PORT=str(ports["dashboard"]),
        LABPOUR_GATEWAY_PRIMARY_PORT=str(ports["primary"]),
        LABPOUR_GATEWAY_SECONDARY_PORT=str(ports["secondary"]),
        LABPOUR_GATEWAY_REALTIME_PORT=str(ports["realtime"]),
        LABPOUR_GATEWAY_RTDE_PORT=str(ports["rtde"]),
    )
    proc = subprocess.Popen([sys.executable, "-m", "labpour.gateway"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    http = f"http://127.0.0.1:{http_port}"
    try:

        def ready() -> bool:
            if proc.poll() is not None:
                raise RuntimeError(f"gateway exited: {proc.stderr.read().decode()[-2000:]}")  # type: ignore[union-attr]
            return httpx.get(f"{http}/ready", timeout=1).status_code == 200

        # A loaded machine starts the process slowly.
        eventually(ready, 120, what="the gateway ready", interval_s=0.2, ignoring=(httpx.HTTPError,))
        yield LiveGateway(ur_host, ports, http, state_dir / "programs", proc)
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def wait_idle(gw: LiveGateway, timeout_s: float = 30) -> dict[str, Any]:
    """The twin's state once no program runs."""

    def idle() -> dict[str, Any] | None:
        state = gw.state()
        return None if state["robot"]["program_running"] else state

    return eventually(idle, timeout_s, what="the twin idle (no program running)")


def ur_backend_settings(controller: LiveGateway, state_dir: Path, **overrides: Any) -> GatewaySettings:
    """A gateway whose UR backend drives ``controller`` as it would a real controller. The controller is a twin
    process on a shared machine: a program may take seconds to start, and its RTDE stream may pause for longer
    than a real controller's."""
    values: dict[str, Any] = {
        "state_dir": state_dir,
        "backend": "ur",
        "ur_host": controller.ur_host,
        "ur_dashboard_port": controller.ports["dashboard"],
        "ur_secondary_port": controller.ports["secondary"],
        "ur_rtde_port": controller.ports["rtde"],
        "serve_ur_sockets": False,
        "log_level": "WARNING",
        "ur_program_start_s": 15.0,
        "ur_rtde_stale_s": 5.0,
        "ur_secondary_stale_s": 5.0,
    }
    values.update(overrides)
    return GatewaySettings(**values)
