"""ur_rtde's RTDE control script, served natively by the twin's controller.

ur_rtde's ``RTDEControlInterface`` uploads a URScript program (``def rtde_control():``) that runs a
command loop on RTDE registers: the client writes a command number to ``input_int_register_0`` (plus the
register offset, 0 or 24) and its arguments to the following int and double input registers; the script
answers on ``output_int_register_0`` (1: ready for a command, 2: done with it), returns values in the
output registers and keeps an asynchronous operation's progress in ``output_int_register_2``. Moves,
stops, servo and speed control run in URScript threads beside that loop, and a path (``moveL(path)``) is
injected into the uploaded script as ``movel``/``movej`` lines in ``exec_move_path``.

The twin recognises that script and runs its protocol here, command by command as the script does, in
one controller loop: each pass reads the command register and then advances the running motion (the
script's move, servo, speed or stop thread) by one 2 ms step, or lets 2 ms pass. A command the twin does
not model (force mode, tool contact, jogging, freedrive ...) ends the program with a runtime exception
naming it, as an unknown function would on a controller: the client's call returns False at once and
its next calls fail until ``reuploadScript``.
"""

from __future__ import annotations

import re
import time
from collections.abc import Generator, Iterator
from enum import IntEnum
from typing import Any, cast

import numpy as np

from labpour.gateway.controller import ProgramHandle, ProgramRunner
from labpour.gateway.kinematics import pose_to_se3, se3_to_pose
from labpour.gateway.motion import CONTROL_PERIOD_S, MotionError
from labpour.gateway.robot import ProtectiveStop, Robot
from labpour.gateway.urscript import Call, ExprStmt, Interpreter, Pose, ScriptError, compile_script


class Command(IntEnum):
    """ur_rtde's command numbers (``RTDE::RobotCommand::Type``)."""

    NO_CMD = 0
    MOVEJ = 1
    MOVEJ_IK = 2
    MOVEL = 3
    MOVEL_FK = 4
    FORCE_MODE = 6
    FORCE_MODE_STOP = 7
    ZERO_FT_SENSOR = 8
    SPEEDJ = 9
    SPEEDL = 10
    SERVOJ = 11
    SERVOC = 12
    SPEED_STOP = 15
    SERVO_STOP = 16
    SET_PAYLOAD = 17
    TEACH_MODE = 18
    END_TEACH_MODE = 19
    FORCE_MODE_SET_DAMPING = 20
    FORCE_MODE_SET_GAIN_SCALING = 21
    SERVOL = 24
    TOOL_CONTACT = 25
    GET_STEPTIME = 26
    GET_ACTUAL_JOINT_POSITIONS_HISTORY = 27
    GET_TARGET_WAYPOINT = 28
    SET_TCP = 29
    GET_INVERSE_KINEMATICS_ARGS = 30
    PROTECTIVE_STOP = 31
    STOPL = 33
    STOPJ = 34
    SET_WATCHDOG = 35
    IS_POSE_WITHIN_SAFETY_LIMITS = 36
    IS_JOINTS_WITHIN_SAFETY_LIMITS = 37
    GET_JOINT_TORQUES = 38
    POSE_TRANS = 39
    GET_TCP_OFFSET = 40
    JOG_START = 41
    JOG_STOP = 42
    GET_FORWARD_KINEMATICS_DEFAULT = 43
    GET_FORWARD_KINEMATICS_ARGS = 44
    MOVE_PATH = 45
    GET_INVERSE_KINEMATICS_DEFAULT = 46
    IS_STEADY = 47
    MOVE_UNTIL_CONTACT = 51
    FREEDRIVE_MODE = 52
    END_FREEDRIVE_MODE = 53
    GET_FREEDRIVE_STATUS = 54
    FT_RTDE_INPUT_ENABLE = 56
    ENABLE_EXTERNAL_FT_SENSOR = 57
    GET_ACTUAL_TOOL_FLANGE_POSE = 58
    SET_GRAVITY = 59
    GET_INVERSE_KINEMATICS_HAS_SOLUTION_DEFAULT = 60
    GET_INVERSE_KINEMATICS_HAS_SOLUTION_ARGS = 61
    START_CONTACT_DETECTION = 62
    STOP_CONTACT_DETECTION = 63
    READ_CONTACT_DETECTION = 64
    SET_TARGET_PAYLOAD = 65
    WATCHDOG = 99
    STOP_SCRIPT = 255


# Commands the script's loop answers with "ready" at once, without the done/clear handshake.
CONTINUOUS = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71}
NO_OP = {66, 67, 68, 69, 70, 71, int(Command.WATCHDOG)}  # the script has no branch (or an empty one) for these
READY, DONE = 1, 2

_MARKERS = ("def rtde_control():", "def process_cmd(cmd):", "RTDE Control Script Loaded")
_OFFSET = r"global\s+reg_offset_{kind}\s*=\s*(?:#[^\n]*\n)?\s*(\d+)"
_PROGRESS = re.compile(r"^\s*signal_async_progress\((\d+)\)\s*$")


def is_rtde_control_script(text: str) -> bool:
    return text.lstrip().startswith(_MARKERS[0]) and all(m in text for m in _MARKERS[1:])


def start_rtde_control(robot: Robot, runner: ProgramRunner, text: str) -> ProgramHandle:
    program = RTDEControlProgram(robot, text)  # ScriptError before anything runs, as compile_script
    return runner.start(program.run, "rtde_control")


class RTDEControlProgram:
    def __init__(self, robot: Robot, text: str) -> None:
        self.robot = robot
        self.received_at = time.perf_counter()  # the client may write its first command before run() starts
        self.int_offset = self._offset(text, "int")
        self.float_offset = self._offset(text, "float")
        self.path = self._move_path(text)
        self.interpreter = Interpreter(robot)
        self.async_write_count = 0
        self.async_op_id = 0
        self.motion: Generator[None, None, None] | None = None
        self.motion_kind: str | None = None  # "move", "stop", "speed", "servo"
        self.speed: tuple[int, np.ndarray, float] = (1, np.zeros(6), 0.5)  # type (1 joint, 0 tool), target, acc
        self.servo_target = robot.q.copy()
        self.servo_time = CONTROL_PERIOD_S
        self.watchdog: tuple[str, float, float] | None = None  # input, min frequency, armed at (wall)

    @staticmethod
    def _offset(text: str, kind: str) -> int:
        m = re.search(_OFFSET.format(kind=kind), text)
        return int(m.group(1)) if m else 0

    @staticmethod
    def _move_path(text: str) -> list[tuple[int, Call]]:
        """The moves ur_rtde injected into ``exec_move_path``, each with its waypoint index."""
        m = re.search(r"def exec_move_path\(\):\n(.*?)\n\s*end\n", text, re.S)
        if m is None:
            return []
        lines: list[str] = []
        indices: list[int] = []
        index = 0
        for line in m.group(1).splitlines():
            progress = _PROGRESS.match(line)
            if progress:
                index = int(progress.group(1))
            elif line.split("#", 1)[0].strip() and "textmsg(" not in line:
                lines.append(line.strip())
                indices.append(index)
        if not lines:
            return []
        program = compile_script("def exec_move_path():\n" + "".join(f"  {ln}\n" for ln in lines) + "end\n")
        moves: list[tuple[int, Call]] = []
        body = program.functions["exec_move_path"].body
        for stmt, index in zip(body, indices, strict=True):
            if not (isinstance(stmt, ExprStmt) and isinstance(stmt.expr, Call) and stmt.expr.func in ("movel", "movej", "movep")):
                raise ScriptError("a move path holds only movel, movej and movep", stmt.line, stmt.col)
            moves.append((index, stmt.expr))
        return moves

    # ---- registers ------------------------------------------------------------------------------------
    def read_int(self, i: int) -> int:
        return int(cast(int, self.robot.registers["input_int"].get(i + self.int_offset, 0)))

    def read_float(self, i: int) -> float:
        return float(cast(float, self.robot.registers["input_double"].get(i + self.float_offset, 0.0)))

    def read_vector(self, i: int) -> list[float]:
        return [self.read_float(i + k) for k in range(6)]

    def write_int(self, i: int, value: int) -> None:
        self.robot.registers["output_int"][i + self.int_offset] = int(value)

    def write_vector(self, i: int, values: Any) -> None:
        for k, v in enumerate(values):
            self.robot.registers["output_double"][i + k + self.float_offset] = float(v)

    def write_async_progress(self, value: int) -> None:
        """Output int register 2 as the script keeps it: operation id in bits 24-30, write count in 16-23,
        bit 15 while an asynchronous operation runs, its progress in bits 0-14."""
        self.async_write_count = (self.async_write_count + 1) % 128
        if value == 0:
            self.async_op_id = (self.async_op_id + 1) % 128
        reg = self.async_write_count * 65536 + self.async_op_id * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self.write_int(2, reg)

    # ---- the loop ----------------------------------------------------------------------------------------
    def command(self) -> int:
        """The command register; a value no RTDE package wrote since the script arrived is no command (a call
        that failed leaves its command there, and a program that ran it again would fail again)."""
        written = self.robot.input_written_at.get(f"input_int_register_{self.int_offset}", 0.0)
        return self.read_int(0) if written >= self.received_at else int(Command.NO_CMD)

    def run(self) -> None:
        self.write_async_progress(-1)
        self.write_int(0, READY)
        executing = False
        keep_running = True
        try:
            while keep_running:
                self.check_watchdog()
                cmd = self.command()
                if cmd in CONTINUOUS:
                    keep_running = self.process(cmd)
                    self.write_int(0, READY)
                elif cmd == Command.NO_CMD:
                    executing = False
                    self.write_int(0, READY)
                elif not executing:
                    keep_running = self.process(cmd)
                    executing = True
                if keep_running:
                    self.tick()
        finally:
            self.robot._pending = []

    def tick(self) -> None:
        """One controller step: the running motion's next step, or 2 ms with the arm still."""
        if self.motion is not None:
            try:
                next(self.motion)
                return
            except StopIteration:
                self.end_motion()
            except MotionError as exc:  # an asynchronous move's path refused: a runtime error, as for a sync one
                raise ScriptError(str(exc)) from None
        self.robot.idle(CONTROL_PERIOD_S)
        if self.robot.speed_factor is None:
            time.sleep(CONTROL_PERIOD_S)  # no pacing: waiting for the client must not spin

    def end_motion(self) -> None:
        kind, self.motion, self.motion_kind = self.motion_kind, None, None
        if kind in ("move", "stop"):
            self.write_async_progress(-1)

    def start_motion(self, kind: str, steps: Generator[None, None, None]) -> None:
        self.kill_motion()
        self.motion, self.motion_kind = steps, kind
        if kind in ("move", "stop"):
            self.write_async_progress(0)

    def kill_motion(self, kinds: tuple[str, ...] = ("move", "stop", "speed", "servo")) -> None:
        if self.motion is not None and self.motion_kind in kinds:
            self.motion.close()
            self.robot._pending = []
            self.end_motion()

    def run_now(self, steps: Iterator[None]) -> None:
        """A synchronous command: its motion to the end before the loop reads the next command."""
        for _ in steps:
            self.check_watchdog()

    def check_watchdog(self) -> None:
        if self.watchdog is None:
            return
        name, min_frequency, armed = self.watchdog
        last = max(self.robot.input_written_at.get(name, armed), armed)
        if time.perf_counter() - last > 1.0 / min_frequency:
            raise ScriptError(f"RTDE watchdog: {name} not updated at {min_frequency:g} Hz, program stopped")

    # ---- motions (generators: one 2 ms step per iteration) ---------------------------------------------
    def moves(self, kind: str, target: Any, a: float, v: float) -> Generator[None, None, None]:
        r = self.robot
        if kind == "movej":
            yield from r.path_steps(r.movej_path(np.asarray(target, float), a, v))
        else:
            yield from r.path_steps(r.movel_path(list(target), a, v))

    def path_moves(self) -> Generator[None, None, None]:
        r = self.robot
        for index, call in self.path:
            if self.motion_kind == "move":
                self.write_async_progress(index)
            values = self.interpreter.builtin_arguments(call)
            target, a, v = values["q"] if call.func == "movej" else values["pose"], float(values["a"]), float(values["v"])
            radius = max(float(values["r"]), 0.0)
            try:
                if call.func == "movej":
                    q = r.ik(list(target), r.plan_start) if isinstance(target, Pose) else np.asarray(target, float)
                    path = r.movej_path(q, a, v)
                else:
                    path = r.movel_path(list(target), a, v)
            except MotionError as exc:
                raise ScriptError(f"{call.func}: {exc}", call.line, call.col) from None
            yield from r.path_steps(path, radius)
        yield from r.flush_steps()

    def stop_steps(self, deceleration: float) -> Generator[None, None, None]:
        r = self.robot
        qd = r.qd.copy()
        deceleration = max(deceleration, 1e-6)
        while np.max(np.abs(qd)) > 1e-9:
            qd = np.sign(qd) * np.maximum(np.abs(qd) - deceleration * CONTROL_PERIOD_S, 0.0)
            r.step_to(r.q + qd * CONTROL_PERIOD_S)
            yield
        r.come_to_rest()

    def speed_steps(self) -> Generator[None, None, None]:
        r = self.robot
        current = r.qd.copy()
        while True:
            kind, target, acceleration = self.speed
            limit = max(acceleration, 1e-6) * CONTROL_PERIOD_S
            if kind == 1:
                current = current + np.clip(target - current, -limit, limit)
                r.step_to(r.q + current * CONTROL_PERIOD_S)
            else:
                tool = np.asarray(r.tcp_speed())
                tool = tool + np.clip(target - tool, -limit, limit)
                current = np.linalg.lstsq(r.kin.jacobian(r.q), tool, rcond=1e-6)[0]
                r.step_to(r.q + current * CONTROL_PERIOD_S)
            yield

    def servo_steps(self) -> Generator[None, None, None]:
        r = self.robot
        while True:
            target, t = self.servo_target.copy(), self.servo_time
            # A client streams targets on the wall clock. After the host stalled the twin, the latest target is as
            # far ahead as the stream went meanwhile; reaching it in ``t`` would be a speed no client commanded, so
            # it is reached over the time the twin owes instead (run unpaced: the arm is back on the stream's time).
            duration = max(t, r.clock.owed_sim_s(r.sim_time))
            steps = max(1, round(duration / CONTROL_PERIOD_S))
            q0 = r.q.copy()
            for i in range(1, steps + 1):
                r.step_to(q0 + (target - q0) * (i / steps))
                yield

    # ---- commands ---------------------------------------------------------------------------------------
    def process(self, cmd: int) -> bool:
        """One command, as the script's ``process_cmd``; False ends the program (stop script)."""
        r = self.robot
        try:
            if cmd in (Command.MOVEJ, Command.MOVEJ_IK, Command.MOVEL, Command.MOVEL_FK):
                values = self.read_vector(0)
                v, a, asynchronous = self.read_float(6), self.read_float(7), self.read_int(1) == 1
                if cmd == Command.MOVEJ_IK:
                    values = list(r.ik(values, r.q))
                if cmd == Command.MOVEL_FK:
                    values = r.kin.forward(np.asarray(values))
                kind = "movej" if cmd in (Command.MOVEJ, Command.MOVEJ_IK) else "movel"
                self.kill_motion(("move",))
                steps = self.moves(kind, values, a, v)
                if asynchronous:
                    self.start_motion("move", steps)
                else:
                    self.run_now(steps)
            elif cmd == Command.MOVE_PATH:
                self.kill_motion(("move",))
                if self.read_int(1) == 1:
                    self.start_motion("move", self.path_moves())
                else:
                    self.run_now(self.path_moves())
            elif cmd in (Command.SPEEDJ, Command.SPEEDL):
                self.speed = (1 if cmd == Command.SPEEDJ else 0, np.array(self.read_vector(0)), self.read_float(6))
                if self.motion_kind != "speed":
                    self.start_motion("speed", self.speed_steps())
            elif cmd in (Command.SERVOJ, Command.SERVOL):
                values = self.read_vector(0)
                self.servo_target = np.asarray(r.ik(values, r.q) if cmd == Command.SERVOL else values, float)
                self.servo_time = max(self.read_float(8), CONTROL_PERIOD_S)
                if self.motion_kind != "servo":
                    self.start_motion("servo", self.servo_steps())
            elif cmd in (Command.SPEED_STOP, Command.SERVO_STOP):
                deceleration = self.read_float(0)
                tool = cmd == Command.SERVO_STOP or self.speed[0] == 0  # the script's stopl, else stopj
                self.kill_motion(("speed",) if cmd == Command.SPEED_STOP else ("servo",))
                self.run_now(self.stop_steps(deceleration * 4 if tool else deceleration))
            elif cmd in (Command.STOPL, Command.STOPJ):
                deceleration, asynchronous = self.read_float(0), self.read_int(1) == 1
                self.kill_motion(("move", "stop"))
                factor = 4 if cmd == Command.STOPL else 1  # stopl's tool deceleration is in m/s²
                if asynchronous:
                    self.start_motion("stop", self.stop_steps(deceleration * factor))
                else:
                    self.run_now(self.stop_steps(deceleration * factor))
            elif cmd == Command.SET_PAYLOAD:
                mass, cog = self.read_float(0), [self.read_float(1), self.read_float(2), self.read_float(3)]
                with r.lock:
                    r.payload_kg = mass
                    if any(cog):
                        r.payload_cog = cog
            elif cmd in (Command.TEACH_MODE, Command.END_TEACH_MODE):
                self.kill_motion()
                r.teach_mode = cmd == Command.TEACH_MODE
            elif cmd == Command.SET_TCP:
                r.set_tcp(self.read_vector(0))
            elif cmd == Command.PROTECTIVE_STOP:
                r.protective_stop("protective_stop() called by the program")
                raise ProtectiveStop(r.stop_reason or "protective stop")
            elif cmd == Command.SET_WATCHDOG:
                name = f"input_int_register_{self.int_offset}"
                self.watchdog = (name, max(self.read_float(0), 1e-3), time.perf_counter())
            elif cmd in (Command.IS_POSE_WITHIN_SAFETY_LIMITS, Command.IS_JOINTS_WITHIN_SAFETY_LIMITS):
                values = self.read_vector(0)
                if cmd == Command.IS_POSE_WITHIN_SAFETY_LIMITS:
                    result = r.kin.inverse(values, r.q)
                    ok = result.ok and result.q is not None and r.violation(result.q, None, True) is None
                else:
                    ok = r.violation(np.asarray(values), None, True) is None
                self.write_int(1, 1 if ok else 0)
            elif cmd == Command.IS_STEADY:
                steady = self.motion is None and float(np.max(np.abs(r.qd))) < 1e-6
                self.write_int(1, 1 if steady else 0)
            elif cmd == Command.GET_STEPTIME:
                self.write_vector(0, [CONTROL_PERIOD_S])
            elif cmd == Command.GET_TCP_OFFSET:
                self.write_vector(0, r.kin.tcp_offset)
            elif cmd == Command.GET_FORWARD_KINEMATICS_DEFAULT:
                self.write_vector(0, r.kin.forward(r.q))
            elif cmd == Command.GET_FORWARD_KINEMATICS_ARGS:
                q = np.asarray(self.read_vector(0))
                tcp = self.read_vector(6)
                if any(tcp):
                    self.write_vector(0, se3_to_pose(r.kin.flange_se3(q) * pose_to_se3(tcp)))
                else:
                    self.write_vector(0, r.kin.forward(q))
            elif cmd in (Command.GET_INVERSE_KINEMATICS_DEFAULT, Command.GET_INVERSE_KINEMATICS_ARGS):
                near = np.asarray(self.read_vector(6)) if cmd == Command.GET_INVERSE_KINEMATICS_ARGS else r.q
                self.write_vector(0, r.ik(self.read_vector(0), near))
            elif cmd in (Command.GET_INVERSE_KINEMATICS_HAS_SOLUTION_DEFAULT, Command.GET_INVERSE_KINEMATICS_HAS_SOLUTION_ARGS):
                near = np.asarray(self.read_vector(6)) if cmd == Command.GET_INVERSE_KINEMATICS_HAS_SOLUTION_ARGS else r.q
                self.write_int(1, 1 if r.kin.inverse(self.read_vector(0), near).ok else 0)
            elif cmd == Command.POSE_TRANS:
                self.write_vector(0, self.interpreter.builtins.pose_trans(self.read_vector(0), self.read_vector(6)))
            elif cmd == Command.GET_ACTUAL_TOOL_FLANGE_POSE:
                self.write_vector(0, r.flange_pose())
            elif cmd == Command.STOP_SCRIPT:
                return False
            elif cmd in NO_OP:
                pass
            else:
                name = Command(cmd).name.lower() if cmd in Command._value2member_map_ else f"command {cmd}"
                raise ScriptError(f"{name} is not supported by the twin's controller")
        except MotionError as exc:
            raise ScriptError(str(exc)) from None
        if cmd not in CONTINUOUS:
            self.write_int(0, DONE)
        return True
