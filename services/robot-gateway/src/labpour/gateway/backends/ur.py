"""The UR backend: a real UR controller driven over UR's own protocols.

A plan is rendered as one URScript program (``movej``, ``movel``, ``rq_*``, ``servoj`` at 50 Hz; a
``urscript`` job as its own text) and sent to the secondary interface (30002); state comes from RTDE
(30004), stop and unlock go through the dashboard (29999). The planner plans against this backend's cell
model (the same named locations and grasps as the twin), which records where the backend's programs put
objects down; the lab devices, the camera and ``empty`` (it needs to see the flow stop) are the twin's only.
"""

from __future__ import annotations

import contextlib
import logging
import re
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any, TypedDict

import numpy as np

from labpour.core.contracts.gateway import CellState, RobotState
from labpour.gateway import primary, rtde
from labpour.gateway.backends.base import (
    Capabilities,
    EventLog,
    RobotUnreachable,
    RunContext,
    StopReply,
    UnlockReply,
    Unsupported,
    failed,
)
from labpour.gateway.cell import Cell
from labpour.gateway.executions import JobOutcome
from labpour.gateway.motion import TwinError
from labpour.gateway.primitives import (
    GRIPPER_CLOSED,
    DeviceCall,
    Grip,
    HoldWhileFlowing,
    MoveJ,
    MoveL,
    Plan,
    Pour,
    RunScript,
    ServoPath,
    Step,
)
from labpour.gateway.robot import Robot
from labpour.gateway.ur_protocol import ProgramKey, RobotMode, RTDEMessage, RuntimeState, SafetyMode, mode_name
from labpour.gateway.urscript import compile_script

log = logging.getLogger("labpour.gateway.ur")
RTDE_OUTPUTS = (
    "timestamp",
    "actual_q",
    "actual_qd",
    "actual_TCP_pose",
    "robot_mode",
    "safety_mode",
    "runtime_state",
    "actual_digital_output_bits",
)
RTDE_FORMAT = rtde.output_package_struct(RTDE_OUTPUTS)


class URError(TwinError):
    pass


class RTDEState(TypedDict):
    timestamp: float
    q: list[float]
    qd: list[float]
    tcp_pose: list[float]
    robot_mode: int
    safety_mode: int
    runtime_state: int
    digital_out_bits: int


class ControllerStream:
    """One of the controller's streams, kept open by a reader thread.

    A connection that closes, or stays silent for ``stale_after_s``, is dropped and made again after a wait
    that doubles from ``RECONNECT_FIRST_WAIT_S`` up to ``reconnect_max_s``. The stream counts as up only while
    its latest message is younger than ``stale_after_s``; ``unreachable_reason()`` says why it is not. A
    subclass names its interface, makes a new connection ready (``_handshake``) and reads it (``_read``, which
    calls ``_received`` per message and raises when the connection fails)."""

    RECONNECT_FIRST_WAIT_S = 0.05
    interface = "controller"  # in the reasons given: "no <interface> data from port ..."

    def __init__(self, host: str, port: int, *, stale_after_s: float, reconnect_max_s: float, connect_timeout_s: float) -> None:
        self.address = (host, port)
        self.stale_after_s = stale_after_s
        self.reconnect_max_s = reconnect_max_s
        self.connect_timeout_s = connect_timeout_s
        self.lock = threading.Lock()
        self._received_at: float | None = None  # time.monotonic() of the latest message
        self._problem = f"no {self.interface} data yet"  # why the stream stopped, for the reason given
        self._sock: socket.socket | None = None
        self._closed = threading.Event()
        self.updated = threading.Event()

    def _start(self) -> None:
        """The first connection, made by the caller: a gateway whose controller does not answer at start-up
        does not start."""
        sock = self._connect()
        self.thread = threading.Thread(target=self._loop, args=(sock,), daemon=True, name=f"ur-{self.interface}-reader")
        self.thread.start()
        if not self.updated.wait(self.connect_timeout_s):
            self.close()
            raise URError(f"no {self.interface} data from the controller")

    def _handshake(self, sock: socket.socket) -> None:
        """Make a new connection ready to read (raises when the controller refuses)."""

    def _read(self, sock: socket.socket) -> None:
        raise NotImplementedError

    def _connect(self) -> socket.socket:
        """A new connection, ready; the read timeout is the staleness limit."""
        sock = socket.create_connection(self.address, timeout=self.connect_timeout_s)
        try:
            self._handshake(sock)
        except BaseException:
            sock.close()
            raise
        sock.settimeout(self.stale_after_s)
        with self.lock:
            if self._closed.is_set():
                sock.close()
                raise ConnectionError(f"{self.interface} reader closed")
            self._sock = sock
        return sock

    def _loop(self, sock: socket.socket | None) -> None:
        wait_s = self.RECONNECT_FIRST_WAIT_S
        while not self._closed.is_set():
            if sock is None:
                if self._closed.wait(wait_s):
                    return
                wait_s = min(2 * wait_s, self.reconnect_max_s)
                try:
                    sock = self._connect()
                except (OSError, URError, struct.error, IndexError) as exc:
                    self._lost(f"reconnecting: {exc or type(exc).__name__}")
                    continue
                log.info("%s stream from %s:%d resumed", self.interface, *self.address)
            try:
                self._read(sock)
            except (OSError, struct.error) as exc:  # closed, reset, or silent past the staleness limit
                if not self._closed.is_set():
                    name = exc or type(exc).__name__
                    log.warning("%s stream from %s:%d lost (%s); reconnecting", self.interface, *self.address, name)
                    self._lost(f"connection lost: {name}")
            with self.lock:
                self._sock = None
            with contextlib.suppress(OSError):
                sock.close()
            sock = None
            if self.updated.is_set():  # that connection delivered: the next attempts start from the first wait
                wait_s = self.RECONNECT_FIRST_WAIT_S
            self.updated.clear()

    def _received(self) -> None:
        """A message arrived (called by ``_read`` after it has stored what the message says)."""
        with self.lock:
            self._received_at = time.monotonic()
        self.updated.set()

    def _lost(self, problem: str) -> None:
        with self.lock:
            self._problem = problem

    def _reason_locked(self) -> str | None:
        """Why the stream is not up (None while it is); ``self.lock`` held."""
        age = None if self._received_at is None else time.monotonic() - self._received_at
        if age is not None and age <= self.stale_after_s:
            return None
        host, port = self.address
        since = f"for {age:.1f} s" if age is not None else "yet"
        return f"the UR controller at {host} is unreachable: no {self.interface} data from port {port} {since} ({self._problem})"

    def unreachable_reason(self) -> str | None:
        """Why the stream is not up (None while it is)."""
        with self.lock:
            return self._reason_locked()

    def send(self, data: bytes) -> None:
        """``data`` to the controller over the present connection; ``RobotUnreachable`` while the stream is down."""
        with self.lock:
            reason, sock = self._reason_locked(), self._sock
        if reason is not None or sock is None:
            raise RobotUnreachable(reason or f"no {self.interface} connection to the UR controller")
        sock.sendall(data)

    def close(self) -> None:
        with self.lock:
            self._closed.set()
            sock = self._sock
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                sock.close()


class RTDEReader(ControllerStream):
    """A minimal RTDE protocol-2 client: subscribes to the state the gateway reports, at 125 Hz, and keeps the
    subscription (a new connection: protocol version, output setup, start). ``state()`` answers only a sample
    younger than ``stale_after_s``: the arm moves at up to a metre a second, so an older one is not where it is,
    and ``state()`` raises ``RobotUnreachable``."""

    interface = "RTDE"

    def __init__(
        self, host: str, port: int, *, stale_after_s: float = 0.5, reconnect_max_s: float = 2.0, connect_timeout_s: float = 5.0
    ) -> None:
        super().__init__(
            host, port, stale_after_s=stale_after_s, reconnect_max_s=reconnect_max_s, connect_timeout_s=connect_timeout_s
        )
        self.latest: RTDEState | None = None
        self._start()

    def _handshake(self, sock: socket.socket) -> None:
        if rtde.request(sock, RTDEMessage.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2))[0] != 1:
            raise URError("controller refused RTDE protocol 2")
        reply = rtde.request(sock, RTDEMessage.CONTROL_PACKAGE_SETUP_OUTPUTS, rtde.setup_outputs_payload(125.0, RTDE_OUTPUTS))
        if b"NOT_FOUND" in reply:
            raise URError(f"controller lacks RTDE outputs: {reply[1:].decode()}")
        if rtde.request(sock, RTDEMessage.CONTROL_PACKAGE_START)[0] != 1:
            raise URError("controller refused RTDE start")

    def _read(self, sock: socket.socket) -> None:
        """Data packages into ``latest`` until the connection fails (raises)."""
        while not self._closed.is_set():
            kind, body = rtde.read_package(sock)
            if kind != RTDEMessage.DATA_PACKAGE:
                continue
            v = RTDE_FORMAT.unpack(body)
            state = RTDEState(
                timestamp=v[1],
                q=list(v[2:8]),
                qd=list(v[8:14]),
                tcp_pose=list(v[14:20]),
                robot_mode=v[20],
                safety_mode=v[21],
                runtime_state=v[22],
                digital_out_bits=v[23],
            )
            with self.lock:
                self.latest = state
            self._received()

    def state(self) -> RTDEState:
        """The latest sample; ``RobotUnreachable`` when it is older than the staleness limit."""
        with self.lock:
            reason, sample = self._reason_locked(), self.latest
        if reason is not None or sample is None:
            raise RobotUnreachable(reason or "no RTDE data yet")
        return sample.copy()


class SecondaryReader(ControllerStream):
    """The secondary interface (30002): programs go to the controller over it, and its messages come back on it
    (robot state at 10 Hz, a runtime exception, a program's key messages), each handed to ``on_message``."""

    interface = "secondary-interface"

    def __init__(
        self,
        host: str,
        port: int,
        on_message: Callable[[int, bytes], None],
        *,
        stale_after_s: float = 1.0,
        reconnect_max_s: float = 2.0,
        connect_timeout_s: float = 5.0,
    ) -> None:
        super().__init__(
            host, port, stale_after_s=stale_after_s, reconnect_max_s=reconnect_max_s, connect_timeout_s=connect_timeout_s
        )
        self.on_message = on_message
        self._start()

    def _read(self, sock: socket.socket) -> None:
        buffer = b""
        while not self._closed.is_set():
            chunk = sock.recv(65536)
            if not chunk:
                raise ConnectionError("connection closed by the controller")
            buffer += chunk
            try:
                messages, buffer = primary.split_messages(buffer)
            except ValueError as exc:  # out of step with the framing: only a new connection recovers
                raise ConnectionError(f"unreadable message: {exc}") from None
            for kind, payload in messages:
                self.on_message(kind, payload)
            if messages:
                self._received()


class Dashboard:
    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self.lock = threading.Lock()

    def command(self, line: str) -> str:
        with self.lock, socket.create_connection((self.host, self.port), timeout=5) as s:
            f = s.makefile("rwb")
            f.readline()  # welcome
            f.write(line.encode() + b"\n")
            f.flush()
            return f.readline().decode().strip()


class URBackend:
    """Drives a UR controller; plans against a cell model of its own that no controller moves."""

    name = "ur"
    capabilities = Capabilities(job_kinds=frozenset({"urscript", "pick_place", "pour"}), features=frozenset())

    def __init__(
        self,
        host: str,
        *,
        dashboard_port: int,
        secondary_port: int,
        rtde_port: int,
        seed: int = 0,
        program_start_s: float = 2.0,
        rtde_stale_s: float = 0.5,
        rtde_reconnect_max_s: float = 2.0,
        secondary_stale_s: float = 1.0,
        secondary_reconnect_max_s: float = 2.0,
    ) -> None:
        self.host = host
        self.program_start_s = program_start_s
        self.description = f"a real UR ({host})"
        self.dashboard = Dashboard(host, dashboard_port)
        self.rtde = RTDEReader(host, rtde_port, stale_after_s=rtde_stale_s, reconnect_max_s=rtde_reconnect_max_s)
        self._model_robot = Robot(speed_factor=None)  # the cell model's arm: grasps are planned with its geometry
        self.cell = Cell(self._model_robot, seed=seed)
        self._model_robot.set_tcp(self.cell.data["robot"]["tcp_offset"])
        self.errors: list[tuple[str, int, int]] = []
        self.program_keys: list[tuple[str, str]] = []  # (title, program name) of the key messages, in order
        self._messages_lock = threading.Lock()
        try:
            self.secondary = SecondaryReader(
                host,
                secondary_port,
                self._on_secondary_message,
                stale_after_s=secondary_stale_s,
                reconnect_max_s=secondary_reconnect_max_s,
            )
        except BaseException:  # no secondary interface: this backend does not start
            self.rtde.close()
            self.cell.close()
            raise

    def _on_secondary_message(self, kind: int, payload: bytes) -> None:
        error = primary.read_runtime_exception(kind, payload)
        key = primary.read_key_message(kind, payload)
        with self._messages_lock:
            if error is not None:
                self.errors.append(error)
            if key is not None and key[0] in ProgramKey._value2member_map_:
                self.program_keys.append(key)

    def close(self) -> None:
        self.rtde.close()
        self.secondary.close()
        self.cell.close()

    # ---- state ------------------------------------------------------------------------------------
    def state(self) -> CellState:
        """The arm as RTDE reads it; ``RobotUnreachable`` while either stream is down (without the secondary
        interface no program can be sent nor followed)."""
        s = self.rtde.state()
        reason = self.secondary.unreachable_reason()
        if reason is not None:
            raise RobotUnreachable(reason)
        robot = RobotState(
            joints=s["q"],
            tcp_pose=s["tcp_pose"],
            robot_mode=mode_name(RobotMode, s["robot_mode"]),
            safety_mode=mode_name(SafetyMode, s["safety_mode"]),
            stop_reason=None,
            program_running=s["runtime_state"] == RuntimeState.PLAYING,
            gripper_position_mm=None,
            held_object=None,
            speed_factor="1",
            digital_out=[bool(s["digital_out_bits"] >> i & 1) for i in range(8)],
        )
        return CellState(robot=robot, objects={}, devices={}, simulated_s=s["timestamp"], backend=f"ur@{self.host}")

    def unreachable_reason(self) -> str | None:
        return self.rtde.unreachable_reason() or self.secondary.unreachable_reason()

    def _state_if_reachable(self) -> CellState | None:
        """The state for a failed job's record: none while the controller is unreachable."""
        try:
            return self.state()
        except RobotUnreachable:
            return None

    def devices_state(self) -> dict[str, dict[str, Any]]:
        raise Unsupported(f"devices are served by the twin only; this gateway drives {self.description}")

    def reset(self, seed: int | None, liquid_ml: dict[str, float]) -> int:
        raise Unsupported(f"reset is served by the twin only; this gateway drives {self.description}")

    # ---- programs ---------------------------------------------------------------------------------
    def script_for(self, plan: Plan) -> str:
        """The plan as one URScript program (a ``urscript`` job's own text as it is)."""
        if len(plan.steps) == 1 and isinstance(plan.steps[0], RunScript):
            return plan.steps[0].script
        lines = [line for step in plan.steps for line in _render(step)]
        return "def labpour_job():\n  rq_activate()\n" + "\n".join(lines) + "\nend\n"

    def execute(self, plan: Plan, run: RunContext) -> JobOutcome:
        t0 = time.monotonic()

        def log_event(event: str, **detail: Any) -> None:
            run.record(event, time.monotonic() - t0, **detail)

        try:
            controller_s = self._run(self.script_for(plan), log_event, run.stop_requested)
        except _Stopped as exc:
            log_event("aborted", reason=str(exc))
            return failed(str(exc), self._state_if_reachable(), status="aborted")
        except TwinError as exc:
            return failed(
                getattr(exc, "message", None) or str(exc),
                self._state_if_reachable(),
                line=getattr(exc, "line", None),
                column=getattr(exc, "column", None),
            )
        except OSError as exc:
            return failed(f"controller connection: {exc}", self._state_if_reachable())
        with self.cell.lock:  # the model follows what the program did: objects set down where it put them
            for step in _walk(plan.steps):
                if isinstance(step, Grip) and step.places is not None:
                    name, location = step.places
                    self.cell.place_object_at(self.cell.objects[name], location)
        return JobOutcome(
            status="succeeded",
            result={**plan.result, "controller_s": controller_s},
            simulated_s=controller_s,
            final_state=self._state_if_reachable(),
        )

    def _run(self, script: str, log_event: EventLog, stop_requested: threading.Event, timeout_s: float = 3600.0) -> float:
        """Send the program and follow it until the controller says it stopped; its controller time (s).

        The controller's key messages on the secondary interface (``PROGRAM_XXX_STARTED`` / ``_STOPPED``)
        say when it ran: a program too short for one RTDE sample still sends both."""
        compile_script(script)  # never send the controller a program the twin's parser rejects
        with self._messages_lock:
            self.errors.clear()
            self.program_keys.clear()
        if stop_requested.is_set():
            raise _Stopped("stopped by POST /stop before the program was sent")
        try:
            t_start = self.rtde.state()["timestamp"]
            self.secondary.send(script.encode())
        except RobotUnreachable as exc:
            raise RobotUnreachable(f"{exc}; the program was not sent") from None
        log_event("program sent", bytes=len(script))
        sent_at = time.monotonic()
        deadline = sent_at + timeout_s
        started = False
        while time.monotonic() < deadline:
            try:
                s = self.rtde.state()
                reason = self.secondary.unreachable_reason()
                if reason is not None:  # the program's key messages and errors would be missed
                    raise RobotUnreachable(reason)
            except RobotUnreachable as exc:
                log_event("controller unreachable", reason=str(exc))
                message = f"lost the controller while its program ran ({exc}); it may still be running there"
                raise RobotUnreachable(message) from None
            with self._messages_lock:
                err = self.errors[0] if self.errors else None
                keys = [title for title, _ in self.program_keys]
            if err is not None:
                text, line, column = err
                message = re.sub(r"\s*\(line \d+, column \d+\)$", "", text)
                raise _ScriptFailed(message, line, column)
            if stop_requested.is_set():
                raise _Stopped("program stopped by POST /stop")
            if s["safety_mode"] != SafetyMode.NORMAL:
                raise URError(f"controller in {mode_name(SafetyMode, s['safety_mode'])}")
            if ProgramKey.STARTED in keys:
                started = True
                if ProgramKey.STOPPED in keys[keys.index(ProgramKey.STARTED) :]:
                    break
            elif time.monotonic() > sent_at + self.program_start_s:
                raise URError(f"the controller did not start the program within {self.program_start_s:g} s")
            time.sleep(0.01)
        else:
            raise URError("program did not finish in time" if started else "program did not start in time")
        log_event("program finished")
        try:
            return round(self.rtde.state()["timestamp"] - t_start, 4)
        except RobotUnreachable:  # the program ended (its key message says so); only its duration is unknown
            return round(time.monotonic() - sent_at, 4)

    def stop(self, reason: str) -> StopReply:
        return StopReply(controller=self.dashboard.command("stop"))

    def unlock(self) -> UnlockReply:
        return UnlockReply(controller=self.dashboard.command("unlock protective stop"))


def _walk(steps: Iterable[Step]) -> list[Step]:
    return Plan(list(steps)).walk()


def _render(step: Step) -> list[str]:
    """One primitive as URScript lines of the job's program."""
    if isinstance(step, MoveJ):
        return [f"  movej({_fmt(step.q)}, a={step.a:g}, v={step.v:g})"]
    if isinstance(step, MoveL):
        return [f"  movel(p{_fmt(step.pose)}, a={step.a:g}, v={step.v:g})"]
    if isinstance(step, Grip):
        return ["  rq_close()" if step.position == GRIPPER_CLOSED else "  rq_open()"]
    if isinstance(step, ServoPath):
        lines = [f"  movej({_fmt(step.set_points[0])}, a=1.0, v=0.5)"]
        lines += [
            f"  servoj({_fmt(q)}, t={step.servo_time_s(i):g}, lookahead_time=0.1, gain=300)"
            for i, q in enumerate(step.set_points)
            if i
        ]
        return lines
    if isinstance(step, Pour):  # the liquid is the cell's business; the arm only moves
        return [line for inner in step.steps for line in _render(inner)]
    if isinstance(step, HoldWhileFlowing | DeviceCall | RunScript):
        raise Unsupported(f"{type(step).__name__} is not available with a real UR")
    raise TypeError(step)


class _Stopped(URError):
    pass


class _ScriptFailed(URError):
    def __init__(self, message: str, line: int, column: int) -> None:
        super().__init__(message)
        self.message, self.line, self.column = message, line, column


def _fmt(values: Iterable[float] | np.ndarray) -> str:
    return "[" + ", ".join(f"{float(v):.9f}" for v in values) + "]"
