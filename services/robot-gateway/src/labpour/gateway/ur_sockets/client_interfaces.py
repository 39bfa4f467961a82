"""UR's client interfaces: primary/secondary (30001/30002: URScript in, robot state and messages out) and
real-time (30003: the fixed 1220-byte packet at 500 Hz, URScript in).

A URScript program arrives as text: a ``def``/``sec`` block up to its ``end``, or one line. A new program aborts
the running one; a ``sec`` program runs beside it; ur_rtde's control script is served natively
(``rtde_control``).
"""

from __future__ import annotations

import collections
import re
import select
import socket
import socketserver
import struct
import threading
import time
from collections.abc import Sequence

import numpy as np

from labpour.gateway import primary
from labpour.gateway.rtde_control import is_rtde_control_script, start_rtde_control
from labpour.gateway.ur_protocol import (
    CONTROLLER_BUILD_DATE,
    CONTROLLER_VERSION,
    REALTIME_DOUBLES,
    REALTIME_FIELDS,
    JointMode,
    ProgramKey,
    RuntimeState,
    SafetyMode,
)
from labpour.gateway.ur_sockets.context import ArmState, SocketContext, URServer, bits
from labpour.gateway.urscript import ScriptError

MAX_PENDING_SCRIPT_BYTES = 1_000_000  # a connection that sends more without a newline is closed


# ---- messages ---------------------------------------------------------------------------------------


def robot_state_message(ctx: SocketContext) -> bytes:
    s = ArmState.of(ctx.robot)
    runner = ctx.runner
    mode = primary.RobotModeData(
        timestamp_ms=int(s.time * 1000),
        # The twin's controller drives an arm (the simulated one), not URSim's simulation mode: a client that
        # refuses to move a robot it thinks is not connected (python-urx) moves the twin.
        real_robot_connected=True,
        real_robot_enabled=True,
        power_on=s.powered,
        emergency_stopped=False,
        protective_stopped=s.safety_mode == SafetyMode.PROTECTIVE_STOP,
        program_running=runner.running,
        program_paused=runner.paused,
        robot_mode=s.robot_mode,
    )
    board = primary.MasterBoardData(
        digital_input_bits=bits(s.digital_in),
        digital_output_bits=s.digital_output_bits,
        analog_inputs=(s.analog_in[0], s.analog_in[1]),
        analog_outputs=(s.analog_out[0], s.analog_out[1]),
        safety_mode=s.safety_mode,
    )
    return primary.robot_state(
        mode.pack(), primary.joint_data(s.q, s.q_target, s.qd), board.pack(), primary.cartesian_info(s.tcp_pose, s.tcp_offset)
    )


def version_message() -> bytes:
    return primary.version_message("URControl", CONTROLLER_VERSION, CONTROLLER_BUILD_DATE)


PROGRAM_KEYS = {"program_started": ProgramKey.STARTED, "program_stopped": ProgramKey.STOPPED}


def program_message(kind: str, text: str) -> bytes:
    """A controller message: a program's start or stop (a key message naming it), a runtime exception (with the
    line and column its text names), or a text message."""
    if kind in PROGRAM_KEYS:
        return primary.key_message(PROGRAM_KEYS[kind], text)
    if kind != "runtime_exception":
        return primary.text_message(text)
    where = re.search(r"\(line (\d+), column (\d+)\)", text)
    line, column = (int(where.group(1)), int(where.group(2))) if where else (0, 0)
    return primary.runtime_exception(text, line, column)


def realtime_packet(ctx: SocketContext) -> bytes:
    s = ArmState.of(ctx.robot)
    values: dict[str, Sequence[float]] = {
        "time": [s.time],
        "q_target": s.q_target,
        "qd_target": s.qd_target,
        "q_actual": s.q,
        "qd_actual": s.qd,
        "tool_vector_actual": s.tcp_pose,
        "tcp_speed_actual": s.tcp_speed,
        "tool_vector_target": s.target_tcp_pose,
        "tcp_speed_target": s.tcp_speed,
        "digital_input_bits": [bits(s.digital_in)],
        "motor_temperatures": [35.0] * 6,
        "robot_mode": [s.robot_mode],
        "joint_modes": [JointMode.RUNNING] * 6,
        "safety_mode": [s.safety_mode],
        "speed_scaling": [1.0],
        "digital_output_bits": [bits(s.digital_out)],
        # the packet's program state knows only stopped and playing
        "program_state": [RuntimeState.PLAYING if ctx.runner.running else RuntimeState.STOPPED],
    }
    packet = np.zeros(REALTIME_DOUBLES)
    for name, (start, count) in REALTIME_FIELDS.items():
        packet[start : start + count] = values[name]
    return struct.pack(">i", 4 + 8 * REALTIME_DOUBLES) + packet.astype(">f8").tobytes()


# ---- URScript in ------------------------------------------------------------------------------------

_OPEN = re.compile(r"^\s*(def|sec|thread|if|while)\b")
_END = re.compile(r"^\s*end\b")


class ScriptAccumulator:
    """Splits a byte stream into programs: a def/sec block up to its end, or one line."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self.depth = 0

    def feed(self, line: str) -> str | None:
        stripped = line.split("#", 1)[0]
        if not self.lines and not stripped.strip():
            return None
        if _OPEN.match(stripped):
            self.depth += 1
        elif _END.match(stripped):
            self.depth -= 1
        self.lines.append(line)
        if self.depth <= 0:
            text = "\n".join(self.lines) + "\n"
            self.lines, self.depth = [], 0
            return text
        return None


class ScriptStateHandler(socketserver.BaseRequestHandler):
    """30001/30002: version message on connect, robot state at 10 Hz, URScript text accepted.

    Every message on a connection goes through ``send`` to one writer thread, so messages from the state
    ticker, the program's runtime exceptions and the real-time writer never interleave.

    The socket stays blocking: a timeout on it would make its file description non-blocking for the writer as
    well (a ``dup`` shares it), and a client that reads slowly or never (ur_rtde's script client) would then
    lose its connection to EAGAIN once the kernel's buffer fills, and with it every script it sends later. The
    reader waits with ``select`` instead.
    """

    server: URServer
    state_period_s = 0.1  # robot-state messages
    forward_messages = True  # the version message on connect, runtime exceptions and text messages of programs

    MAX_QUEUED = 64  # messages; a client that stops reading (ur_rtde's script client never reads) loses the oldest
    # The kernel's send buffer, bounded: left to grow (to megabytes on loopback), a client that reads late would get
    # seconds-old state; with 64 KiB (the kernel doubles it) it is a fifth of a second of real-time packets.
    SEND_BUFFER_BYTES = 64 * 1024

    def setup(self) -> None:
        self.closed = threading.Event()
        self.queue: collections.deque[bytes] = collections.deque(maxlen=self.MAX_QUEUED)
        self.queued = threading.Condition()
        self.request.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.SEND_BUFFER_BYTES)
        threading.Thread(target=self.write_loop, daemon=True).start()

    def send(self, data: bytes) -> None:
        """Queue one whole message; one writer sends them in order, so messages never interleave and no
        producer (the controller's program thread among them) waits on a slow client."""
        with self.queued:
            self.queue.append(data)
            self.queued.notify()

    def write_loop(self) -> None:
        try:
            while not self.closed.is_set():
                with self.queued:
                    while not self.queue and not self.closed.is_set():
                        self.queued.wait(0.2)
                    batch = b"".join(self.queue)
                    self.queue.clear()
                if batch:
                    self.request.sendall(batch)  # blocks while the client does not read; the queue drops the oldest
        except OSError:  # the connection is gone (socketserver's shutdown of it also ends a blocked sendall)
            self.closed.set()

    def on_message(self, kind: str, text: str) -> None:
        self.send(program_message(kind, text))

    def stream(self) -> None:
        ctx = self.server.context
        while not self.closed.is_set() and not ctx.stopping.is_set():
            self.send(robot_state_message(ctx))
            self.closed.wait(self.state_period_s)

    def handle(self) -> None:
        ctx = self.server.context
        sock: socket.socket = self.request
        if self.forward_messages:
            self.send(version_message())
            ctx.runner.on_message.append(self.on_message)
        threading.Thread(target=self.stream, daemon=True).start()
        acc = ScriptAccumulator()
        buffer = b""
        try:
            while not self.closed.is_set() and not ctx.stopping.is_set():
                try:
                    readable, _, _ = select.select([sock], [], [], 0.5)
                    if not readable:
                        continue
                    chunk = sock.recv(65536)
                except OSError:
                    break
                if not chunk:
                    break
                buffer += chunk
                if len(buffer) > MAX_PENDING_SCRIPT_BYTES:
                    break
                while b"\n" in buffer:
                    raw, buffer = buffer.split(b"\n", 1)
                    try:
                        text = raw.decode("utf-8")
                    except UnicodeDecodeError:
                        return  # garbage: close this connection
                    if any(ord(c) < 32 and c not in "\t\r" for c in text):
                        return
                    program = acc.feed(text)
                    if program is not None:
                        self.start_program(program)
        finally:
            self.closed.set()
            if self.on_message in ctx.runner.on_message:
                ctx.runner.on_message.remove(self.on_message)

    def start_program(self, program: str) -> None:
        ctx = self.server.context
        try:
            if is_rtde_control_script(program):
                start_rtde_control(ctx.robot, ctx.runner, program)
            elif program.lstrip().startswith("sec "):
                ctx.runner.run_secondary(program)
            else:
                ctx.runner.start_script(program)
        except ScriptError as exc:  # to every primary/secondary client, as the controller reports it
            ctx.runner.report("runtime_exception", str(exc))
        except RecursionError:  # a program nested deeper than the parser follows
            ctx.runner.report("runtime_exception", "program nested too deeply (line 1, column 1)")


class RealtimeHandler(ScriptStateHandler):
    """30003: the fixed-layout packet at 500 Hz; URScript text accepted as on 30002. As on a UR controller
    the stream carries nothing else (no version message, no program messages): 1220-byte packets only."""

    forward_messages = False
    PERIOD_S = 0.002

    def stream(self) -> None:
        ctx = self.server.context
        due = time.perf_counter()
        while not self.closed.is_set() and not ctx.stopping.is_set():
            self.send(realtime_packet(ctx))
            due += self.PERIOD_S
            delay = due - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            else:
                due = time.perf_counter()
