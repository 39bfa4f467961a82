"""What the twin's UR socket servers share: the robot, its program runner, the stop flag, and the robot's
state as the servers read it."""

from __future__ import annotations

import socketserver
import threading
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import cast

from labpour.gateway.controller import ProgramRunner
from labpour.gateway.robot import Robot
from labpour.gateway.ur_protocol import RobotMode, RuntimeState, SafetyMode


class SocketContext:
    """The robot, its program runner, the dashboard's program folder and the servers' stop flag."""

    def __init__(self, robot: Robot, runner: ProgramRunner, programs_dir: Path) -> None:
        self.robot = robot
        self.runner = runner
        self.programs_dir = programs_dir
        self.stopping = threading.Event()
        self.rtde_input_taken: set[str] = set()  # RTDE inputs some connection's recipe holds
        self.rtde_lock = threading.Lock()

    @property
    def runtime_state(self) -> RuntimeState:
        runner = self.runner
        if not runner.running:
            return RuntimeState.STOPPED
        return RuntimeState.PAUSED if runner.paused else RuntimeState.PLAYING


class URServer(socketserver.ThreadingTCPServer):
    """One UR interface: a threaded TCP server whose handlers reach the shared context as ``server.context``."""

    allow_reuse_address = True
    daemon_threads = True

    def __init__(self, addr: tuple[str, int], handler: type[socketserver.BaseRequestHandler], context: SocketContext) -> None:
        self.context = context
        super().__init__(addr, handler)


def _floats(value: object) -> list[float]:
    return [float(x) for x in cast(Iterable[float], value)]


def _flags(value: object) -> list[bool]:
    return [bool(x) for x in cast(Iterable[bool], value)]


def bits(flags: Iterable[bool]) -> int:
    """Flags as an integer's bits, the first flag bit 0."""
    return sum(1 << i for i, b in enumerate(flags) if b)


@dataclass(frozen=True)
class ArmState:
    """One snapshot of the twin's controller, typed as UR's interfaces report it."""

    time: float
    q: list[float]
    qd: list[float]
    q_target: list[float]
    qd_target: list[float]
    tcp_pose: list[float]
    tcp_speed: list[float]
    target_tcp_pose: list[float]
    elbow: list[float]
    tcp_offset: list[float]
    robot_mode: RobotMode
    safety_mode: SafetyMode
    digital_out: list[bool]
    digital_in: list[bool]
    tool_out: list[bool]
    analog_out: list[float]
    analog_in: list[float]

    @classmethod
    def of(cls, robot: Robot) -> ArmState:
        s = robot.snapshot()
        return cls(
            time=s["time"],
            q=_floats(s["q"]),
            qd=_floats(s["qd"]),
            q_target=_floats(s["q_target"]),
            qd_target=_floats(s["qd_target"]),
            tcp_pose=_floats(s["tcp_pose"]),
            tcp_speed=_floats(s["tcp_speed"]),
            target_tcp_pose=_floats(s["target_tcp_pose"]),
            elbow=_floats(s["elbow"]),
            tcp_offset=_floats(s["tcp_offset"]),
            robot_mode=RobotMode[s["robot_mode"]],
            safety_mode=SafetyMode[s["safety_mode"]],
            digital_out=_flags(s["digital_out"]),
            digital_in=_flags(s["digital_in"]),
            tool_out=_flags(s["tool_out"]),
            analog_out=_floats(s["analog_out"]),
            analog_in=_floats(s["analog_in"]),
        )

    @property
    def powered(self) -> bool:
        return self.robot_mode in (RobotMode.IDLE, RobotMode.RUNNING)

    @property
    def digital_output_bits(self) -> int:
        """Standard outputs at bits 0-7, tool outputs at 16-17 (as MasterBoardData and RTDE carry them)."""
        return bits(self.digital_out) | bits(self.tool_out) << 16
