"""The twin backend: the PyBullet UR5e cell with its devices, executing plans on its simulated controller.

A plan runs as the controller's program (``ProgramRunner``), step by step: moves on the ``Robot``, grips
checked against the cell (the closed gripper must hold the object, an opened one must leave it where the
plan says), pours with the pour model running, device operations from ``labpour.gateway.devices``. The
twin also serves UR's own sockets (``URSockets``) on the same robot.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from labpour.core.contracts.gateway import CellState, ExecutionError, RobotState
from labpour.gateway.backends.base import JOB_KINDS, Capabilities, EventLog, RunContext, StopReply, UnlockReply
from labpour.gateway.cell import ActivePour, Cell, CellError
from labpour.gateway.controller import ProgramRunner
from labpour.gateway.devices import DeviceSet
from labpour.gateway.executions import JobOutcome
from labpour.gateway.motion import MotionError
from labpour.gateway.pour import PourParameters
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
from labpour.gateway.robot import ProgramAborted, ProtectiveStop, Robot
from labpour.gateway.ur_sockets import URSockets
from labpour.gateway.urscript import Interpreter, ScriptError, compile_script

SERVO_START_A, SERVO_START_V = 1.0, 0.5  # the joint move to a servo path's first set point
EXPECTED_ERRORS = (ScriptError, CellError, MotionError, ProgramAborted, ProtectiveStop)


def _no_log(event: str, **detail: Any) -> None:
    return None


@dataclass
class _Clock:
    t0: float
    t1: float


class TwinBackend:
    name = "twin"
    description = "the twin"
    capabilities = Capabilities(job_kinds=JOB_KINDS, features=frozenset({"reset", "devices", "camera"}))

    def __init__(self, *, speed_factor: float | None, seed: int = 0) -> None:
        self.seed = seed
        self.robot = Robot(speed_factor=speed_factor)
        self.runner = ProgramRunner(self.robot)
        self.cell = Cell(self.robot, seed=seed)
        cfg = self.cell.data["robot"]
        self.robot.set_tcp(cfg["tcp_offset"])
        self.home_q = np.array(cfg["home_q"])
        self.robot.q = self.home_q.copy()
        self.robot.refresh()
        self.cell.on_step(self.robot)
        self.devices = DeviceSet(self.cell, self.robot)
        self.pours_run = 0
        self.sockets: URSockets | None = None

    def serve_ur_sockets(self, host: str, ports: dict[str, int], programs_dir: Path) -> None:
        """Serve UR's dashboard, primary, secondary, real-time and RTDE interfaces on this twin's robot."""
        programs_dir.mkdir(parents=True, exist_ok=True)
        self.sockets = URSockets(self.robot, self.runner, host, ports, programs_dir)

    # ---- state --------------------------------------------------------------------------------------
    def state(self) -> CellState:
        self.devices.update()
        snap = self.robot.snapshot()
        with self.cell.lock:
            objects = self.cell.objects_state()
            held = self.cell.held
        speed = self.robot.speed_factor
        robot = RobotState(
            joints=[float(x) for x in snap["q"]],
            tcp_pose=snap["tcp_pose"],
            robot_mode=snap["robot_mode"],
            safety_mode=snap["safety_mode"],
            stop_reason=self.robot.stop_reason,
            program_running=self.runner.running,
            gripper_position_mm=round(snap["gripper_mm"], 3),
            held_object=held,
            speed_factor="max" if speed is None else str(speed),
            digital_out=snap["digital_out"],
            tool_digital_out=snap["tool_out"],
        )
        return CellState(robot=robot, objects=objects, devices=self.devices_state(), simulated_s=snap["time"])

    def devices_state(self) -> dict[str, dict[str, Any]]:
        self.devices.update()
        with self.cell.lock:
            return self.devices.state()

    def reset(self, seed: int | None, liquid_ml: dict[str, float]) -> int:
        """Back to the start conditions; ``seed`` (if given) replaces the seed of the per-pour variations,
        ``liquid_ml`` the start volumes of the named objects."""
        if seed is not None:
            self.seed = seed
        self.runner.stop()
        self.robot.unlock()
        with self.cell.lock:
            self.cell.reset_objects()
            for name, volume in liquid_ml.items():
                self.cell.objects[name].liquid_ml = float(volume)
        self.robot.q = self.home_q.copy()
        self.robot.qd[:] = 0
        self.robot.q_target = self.robot.q.copy()
        self.robot.gripper.opening_mm = 50.0
        self.robot.refresh()
        self.cell.on_step(self.robot)
        self.devices = DeviceSet(self.cell, self.robot)
        self.pours_run = 0  # the same seed gives the same pours again after a reset
        return self.seed

    def stop(self, reason: str) -> StopReply:
        self.robot.protective_stop(reason)
        self.runner.abort_current("protective stop")
        return StopReply(safety_mode=self.robot.safety_mode)

    def unlock(self) -> UnlockReply:
        released = self.robot.unlock()
        return UnlockReply(released=released, safety_mode=self.robot.safety_mode)

    def unreachable_reason(self) -> str | None:
        return None  # the twin's arm is in this process

    def close(self) -> None:
        if self.sockets is not None:
            self.sockets.close()
        self.runner.stop()
        self.cell.close()

    # ---- execution ----------------------------------------------------------------------------------
    def execute(self, plan: Plan, run: RunContext) -> JobOutcome:
        robot = self.robot
        clock = _Clock(robot.sim_time, robot.sim_time)

        def log(event: str, **detail: Any) -> None:
            run.record(event, robot.sim_time - clock.t0, **detail)

        def body() -> dict[str, Any]:
            # Controller time of this execution starts when its program does (idle time before is not its own).
            clock.t0 = robot.sim_time
            log("started", kind=run.kind)
            try:
                if plan.moves_arm:
                    robot.ensure_can_move()
                return {**plan.result, **self.run_steps(plan.steps, log, run.seed)}
            finally:
                clock.t1 = robot.sim_time

        ambient_before = (self.cell.ambient_received_ml, self.cell.ambient_spilled_ml)
        handle = self.runner.start(body, f"execution {run.execution_id}")
        handle.wait()
        ambient = (self.cell.ambient_received_ml - ambient_before[0], self.cell.ambient_spilled_ml - ambient_before[1])
        outcome = JobOutcome(status="succeeded", simulated_s=round(clock.t1 - clock.t0, 4))
        err = handle.error
        if err is None:
            result: dict[str, Any] = handle.result or {}
            outcome.result = {k: v for k, v in result.items() if k not in ("poured_ml", "spilled_ml")}
            if "poured_ml" in result:
                outcome.poured_ml = round(float(result["poured_ml"]), 4)
                outcome.spilled_ml = round(float(result["spilled_ml"]), 4)
            elif ambient[0] > 0 or ambient[1] > 0:  # e.g. a URScript pour with an open container in the gripper
                outcome.poured_ml = round(ambient[0], 4)
                outcome.spilled_ml = round(ambient[1], 4)
            log("succeeded")
        else:
            outcome.status = "aborted" if isinstance(err, ProgramAborted | ProtectiveStop) else "failed"
            message = getattr(err, "message", None) or str(err) or type(err).__name__
            if not isinstance(err, EXPECTED_ERRORS):
                message = f"internal error in the twin: {type(err).__name__}: {err}"
            outcome.error = ExecutionError(message=message, line=getattr(err, "line", None), column=getattr(err, "column", None))
            log(outcome.status, reason=message)
            pour = self.cell.end_pour()
            if pour is not None:
                outcome.poured_ml = round(pour.received_ml, 4)
                outcome.spilled_ml = round(pour.spilled_ml, 4)
        outcome.final_state = self.state()
        return outcome

    def run_steps(self, steps: list[Step], log: EventLog | None = None, seed: int = 0) -> dict[str, Any]:
        """Run steps in the calling thread (a program of its own, e.g. a benchmark's): their results."""
        result: dict[str, Any] = {}
        for step in steps:
            result.update(self._run(step, log or _no_log, seed))
        return result

    def _run(self, step: Step, log: EventLog, seed: int, pour: ActivePour | None = None) -> dict[str, Any]:
        """One step in the program thread; returns what it adds to the execution's result."""
        robot = self.robot
        if isinstance(step, MoveJ):
            robot.movej(step.q, step.a, step.v)
        elif isinstance(step, MoveL):
            robot.movel(step.pose, step.a, step.v)
        elif isinstance(step, Grip):
            self._grip(step)
            if step.event:
                log(step.event, **step.detail)
            return {}
        elif isinstance(step, ServoPath):
            robot.ensure_can_move()
            robot.movej(step.set_points[0], SERVO_START_A, SERVO_START_V)
            log(step.start_event)
            robot.run_path(step.interpolated())
            return {}
        elif isinstance(step, HoldWhileFlowing):
            self._hold_while_flowing(step, pour)
            return {}
        elif isinstance(step, Pour):
            return self._pour(step, log, seed)
        elif isinstance(step, DeviceCall):
            return self.devices.call(step.device, step.operation, step.args, seed)
        elif isinstance(step, RunScript):
            messages: list[str] = []
            Interpreter(robot, messages.append).run(compile_script(step.script))
            for m in messages:
                log("textmsg", text=m)
            return {"messages": messages}
        if step.event:
            log(step.event)
        return {}

    def _grip(self, step: Grip) -> None:
        self.robot.gripper.activated = True
        self.robot.gripper_move(step.position)
        if step.position == GRIPPER_CLOSED and step.holds is not None and self.cell.held != step.holds:
            raise CellError(f"gripper closed but did not hold {step.holds}", "body.job", 409)
        if step.places is not None:
            name, location = step.places
            if self.cell.objects[name].location != location:
                raise CellError(f"{name} was released but is not at {location}", "body.job", 409)

    def _hold_while_flowing(self, step: HoldWhileFlowing, pour: ActivePour | None) -> None:
        held_s = 0.0
        while held_s < step.max_s:
            before = pour.poured_ml if pour is not None else 0.0
            self.robot.idle(step.check_s)
            held_s += step.check_s
            if pour is None or pour.poured_ml - before < step.min_ml:
                break

    def _pour_parameters(self, container: str | None = None) -> PourParameters:
        """Drawn around the container's calibrated nominal values (the defaults for None), seeded by (seed,
        pour number)."""
        self.pours_run += 1
        return PourParameters.randomised(np.random.default_rng([self.seed, self.pours_run]), container)

    def _pour(self, step: Pour, log: EventLog, seed: int) -> dict[str, Any]:
        src, dst = self.cell.objects[step.source], self.cell.objects[step.receiver]
        params = self._pour_parameters(src.container_name)
        start_src, start_dst = src.liquid_ml, dst.liquid_ml
        pour = self.cell.begin_pour(src, dst, params)
        if step.kind == "pour":
            log("pour started", source=src.name, receiver=dst.name, source_ml=round(start_src, 3))
        else:
            log("emptying", source=src.name, receiver=dst.name)
        try:
            for inner in step.steps:
                self._run(inner, log, seed, pour)
        finally:
            self.cell.end_pour()
        report: dict[str, Any] = {"poured_ml": pour.received_ml, "spilled_ml": pour.spilled_ml}
        if step.kind == "pour":
            log(
                "pour finished",
                poured_ml=round(pour.poured_ml, 3),
                received_ml=round(pour.received_ml, 3),
                spilled_ml=round(pour.spilled_ml, 3),
            )
            report["left_source_ml"] = pour.poured_ml
        else:
            log("emptied", received_ml=round(pour.received_ml, 3), spilled_ml=round(pour.spilled_ml, 3))
        report.update(
            source_before_ml=start_src,
            source_after_ml=src.liquid_ml,
            receiver_before_ml=start_dst,
            receiver_after_ml=dst.liquid_ml,
        )
        if step.kind == "pour":
            report["max_tilt_deg"] = float(np.degrees(pour.max_tilt_rad))
        report["pour_model"] = params.as_dict()
        return report
