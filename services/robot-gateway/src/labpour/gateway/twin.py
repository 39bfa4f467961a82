"""The twin: robot, cell, devices and the jobs ``POST /execute`` runs (in the controller's program thread).

``validate_*`` run in the request thread before anything is queued (422/409 before any motion);
``run_*`` run as the controller's program and move the arm.
"""

from __future__ import annotations

import base64
import io
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin

from labpour.core.contracts.gateway import (
    HEATER_CELSIUS_RANGE,
    HEATER_WAIT_S_RANGE,
    TRYPSIN_DOSE_ML_RANGE,
    DeviceJob,
    EmptyJob,
    PickPlaceJob,
    PourJob,
    ScriptJob,
)
from labpour.core.liquids import density_g_per_ml
from labpour.gateway.cell import R_TOOL_CONTAINER, UP, Cell, CellError, CellObject
from labpour.gateway.controller import ProgramRunner
from labpour.gateway.kinematics import UR5eKinematics, pose_to_se3, se3_to_pose
from labpour.gateway.motion import CONTROL_PERIOD_S, MotionError
from labpour.gateway.pour import PourParameters
from labpour.gateway.robot import HOME_Q, Robot
from labpour.gateway.urscript import Interpreter, compile_script

EventLog = Callable[..., None]
RGI100_DEFAULTS = {256: 0, 259: 1000, 260: 50, 261: 0, 263: 50, 264: 50, 220: 0}


@dataclass
class Devices:
    """Twin devices; times are controller (simulated) seconds."""

    heater_setpoint_c: float = 37.0
    heater_tau_s: float = 120.0
    heater_updated_s: float = 0.0
    trypsin_reservoir_ml: float = 100.0
    decapper_registers: dict[int, int] = field(default_factory=lambda: dict(RGI100_DEFAULTS))
    caps_parked: list[str] = field(default_factory=list)  # objects whose cap the decapper took off
    microscope_captures: int = 0
    balance_tare_g: float = 0.0
    balance_readings: int = 0


OPERATIONS: dict[str, dict[str, dict[str, str]]] = {
    "incubator": {"open_door": {}, "close_door": {}},
    "microscope": {"capture": {}},
    "decapper": {"open": {}, "close": {}, "write_register": {"register": "int", "value": "int"},
                 "read_registers": {}},
    "trypsin_dispenser": {"dose": {"volume_ml": "number {:g}–{:g}".format(*TRYPSIN_DOSE_ML_RANGE)}},
    "heater": {"set_temperature": {"celsius": "number {:g}–{:g}".format(*HEATER_CELSIUS_RANGE)},
               "wait": {"seconds": "number {:g}–{:g}".format(*HEATER_WAIT_S_RANGE)}},
    "balance": {"tare": {}, "weigh": {}},
}


class Twin:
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
        self.devices = Devices(trypsin_reservoir_ml=float(self.cell.data["trypsin_dispenser"]["reservoir_ml"]))
        self.validation_kin = UR5eKinematics(tcp_offset=tuple(cfg["tcp_offset"]), seed=seed + 1)
        self.pours_run = 0
        self.last_alignment: dict[str, float] = {}

    # ---- state --------------------------------------------------------------------------------------
    def update_devices(self) -> None:
        now = self.robot.controller_time()
        dt = max(0.0, now - self.devices.heater_updated_s)
        self.devices.heater_updated_s = now
        with self.cell.lock:
            for obj in self.cell.objects.values():
                if obj.location == "heater" and dt > 0:
                    k = 1.0 - math.exp(-dt / self.devices.heater_tau_s)
                    obj.temperature_c += (self.devices.heater_setpoint_c - obj.temperature_c) * k

    def state(self) -> dict[str, Any]:
        self.update_devices()
        snap = self.robot.snapshot()
        with self.cell.lock:
            objects = self.cell.objects_state()
            held = self.cell.held
        return {
            "robot": {
                "joints": [float(x) for x in snap["q"]], "tcp_pose": snap["tcp_pose"],
                "robot_mode": snap["robot_mode"], "safety_mode": snap["safety_mode"],
                "stop_reason": self.robot.stop_reason,
                "program_running": self.runner.running, "gripper_position_mm": round(snap["gripper_mm"], 3),
                "held_object": held, "speed_factor": "max" if self.robot.speed_factor is None
                else str(self.robot.speed_factor),
                "digital_out": snap["digital_out"], "tool_digital_out": snap["tool_out"],
            },
            "objects": objects,
            "devices": self.devices_state(),
            "simulated_s": snap["time"],
        }

    def devices_state(self) -> dict[str, dict[str, Any]]:
        d = self.devices
        with self.cell.lock:
            stage = self.cell.location_occupant("microscope_stage")
            holder = self.cell.location_occupant("flask_holder")
            at_decapper = self.cell.location_occupant("decapper")
            on_heater = self.cell.location_occupant("heater")
        return {
            "incubator": {"door_open": self.cell.door_open,
                          "shelves": {n: self.cell.location_occupant(n) for n in
                                      ("incubator_shelf_1", "incubator_shelf_2", "incubator_shelf_3")},
                          "operations": OPERATIONS["incubator"]},
            "microscope": {"on_stage": stage, "captures": d.microscope_captures, "operations": OPERATIONS["microscope"]},
            "decapper": {"holding": at_decapper, "caps_parked": list(d.caps_parked),
                         "registers": {str(k): v for k, v in d.decapper_registers.items()},
                         "operations": OPERATIONS["decapper"]},
            "trypsin_dispenser": {"reservoir_ml": round(d.trypsin_reservoir_ml, 3), "doses_into": holder,
                                  "operations": OPERATIONS["trypsin_dispenser"]},
            "heater": {"setpoint_c": d.heater_setpoint_c, "on_plate": on_heater, "tau_s": d.heater_tau_s,
                       "operations": OPERATIONS["heater"]},
            "balance": {"under": self.cell.data["balance"]["under"], "on_pan": holder, "tare_g": d.balance_tare_g,
                        "capacity_g": self.cell.data["balance"]["capacity_g"],
                        "readability_g": self.cell.data["balance"]["readability_g"],
                        "operations": OPERATIONS["balance"]},
        }

    def reset(self, seed: int | None = None, liquid_ml: dict[str, float] | None = None) -> None:
        """Back to the start conditions; ``seed`` (if given) replaces the seed of the per-pour variations,
        ``liquid_ml`` the start volumes of the named objects."""
        if seed is not None:
            self.seed = seed
        self.runner.stop()
        self.robot.unlock()
        with self.cell.lock:
            self.cell.reset_objects()
            for name, volume in (liquid_ml or {}).items():
                self.cell.objects[name].liquid_ml = float(volume)
        self.robot.q = self.home_q.copy()
        self.robot.qd[:] = 0
        self.robot.q_target = self.robot.q.copy()
        self.robot.gripper.opening_mm = 50.0
        self.robot.refresh()
        self.cell.on_step(self.robot)
        self.devices = Devices(trypsin_reservoir_ml=float(self.cell.data["trypsin_dispenser"]["reservoir_ml"]),
                               heater_updated_s=self.robot.controller_time())
        self.pours_run = 0  # the same seed gives the same pours again after a reset

    def close(self) -> None:
        self.runner.stop()
        self.cell.close()

    # ---- validation (request thread; nothing moves) ------------------------------------------------
    def _object(self, name: str, field_name: str) -> CellObject:
        obj = self.cell.objects.get(name)
        if obj is None:
            raise CellError(f"unknown object {name!r}; known: {', '.join(sorted(self.cell.objects))}", field_name, 422)
        return obj

    def _location(self, name: str, field_name: str) -> None:
        if name not in self.cell.locations:
            raise CellError(f"unknown location {name!r}; known: {', '.join(sorted(self.cell.locations))}",
                            field_name, 422)

    def validate(self, job: Any) -> None:
        if isinstance(job, ScriptJob):
            self.validate_script_poses(compile_script(job.script))
        elif isinstance(job, PickPlaceJob):
            self.validate_pick_place(job)
        elif isinstance(job, PourJob):
            self.validate_pour(job)
        elif isinstance(job, EmptyJob):
            self._validate_source_receiver(job.source, job.receiver)
        elif isinstance(job, DeviceJob):
            self.validate_device(job)

    def validate_script_poses(self, program: Any) -> None:
        """Constant target poses of movej/movel/movep must be reachable (422 before any motion)."""
        from labpour.gateway.urscript import Call, ListLit, Num, ScriptError, Unary, walk

        def constant(node: Any) -> float | None:
            if isinstance(node, Num):
                return float(node.value)
            if isinstance(node, Unary) and node.op in "+-" and isinstance(node.operand, Num):
                return float(node.operand.value) * (-1.0 if node.op == "-" else 1.0)
            return None

        nodes = list(program.functions.values()) + list(program.body)
        for node in walk(nodes):
            if isinstance(node, Call) and node.func in ("movej", "movel", "movep") and node.args:
                target = node.args[0]
                if isinstance(target, ListLit) and target.is_pose:
                    values = [constant(item) for item in target.items]
                    if all(v is not None for v in values):
                        res = self.validation_kin.inverse(values, self.home_q)
                        if not res.ok:
                            raise ScriptError(f"{node.func}: pose {values} is not reachable "
                                              f"({res.position_error_m * 1000:.0f} mm from the nearest solution)",
                                              target.line, target.col)

    def validate_pick_place(self, job: PickPlaceJob) -> None:
        obj = self._object(job.object, "body.job.object")
        if obj.container is None:
            raise CellError(f"{obj.name} is fixed in the cell and cannot be moved", "body.job.object", 422)
        if job.from_location != "gripper":
            self._location(job.from_location, "body.job.from_location")
        self._location(job.to_location, "body.job.to_location")
        if self.cell.locations[job.to_location].fixed:
            raise CellError(f"{job.to_location} is not a place to put objects", "body.job.to_location", 422)
        self.cell.plan_grasp(obj, job.to_location)
        if job.from_location != "gripper":
            self.cell.plan_grasp(obj, job.from_location)

    def _validate_source_receiver(self, source: str, receiver: str) -> tuple[CellObject, CellObject]:
        src = self._object(source, "body.job.source")
        dst = self._object(receiver, "body.job.receiver")
        if src.container is None:
            raise CellError(f"{source} cannot be poured from", "body.job.source", 422)
        if src is dst:
            raise CellError("source and receiver are the same object", "body.job.receiver", 422)
        return src, dst

    def validate_pour(self, job: PourJob) -> None:
        src, _dst = self._validate_source_receiver(job.source, job.receiver)
        if job.plan.container != src.container_name:
            raise CellError(f"the plan is for {job.plan.container} but {src.name} is a {src.container_name}",
                            "body.job.plan.container", 422)
        traj = job.plan.trajectory
        if len(traj.waypoints) < 2:
            raise CellError("the trajectory needs at least two waypoints", "body.job.plan.trajectory.waypoints", 422)
        times = [w.t_s for w in traj.waypoints]
        if any(b < a for a, b in zip(times, times[1:], strict=False)):
            raise CellError("waypoint times must not decrease", "body.job.plan.trajectory.waypoints", 422)
        q = self.home_q
        for i, pose in enumerate(self.pour_tcp_poses(job, src)[::10]):
            res = self.validation_kin.inverse(pose, q)
            if not res.ok:
                raise CellError(f"pour waypoint {i * 10} is not reachable "
                                f"({res.position_error_m * 1000:.1f} mm from the nearest solution)",
                                "body.job.plan.trajectory.waypoints", 422)
            q = res.q

    def validate_device(self, job: DeviceJob) -> None:
        if job.device not in OPERATIONS:
            raise CellError(f"unknown device {job.device!r}; known: {', '.join(OPERATIONS)}", "body.job.device", 422)
        ops = OPERATIONS[job.device]
        if job.operation not in ops:
            raise CellError(f"{job.device} has no operation {job.operation!r}; it has: {', '.join(ops)}",
                            "body.job.operation", 422)
        for arg in ops[job.operation]:
            if arg not in job.args:
                raise CellError(f"{job.device}.{job.operation} needs argument {arg!r}", f"body.job.args.{arg}", 422)
        a = job.args

        def number(name: str, lo: float, hi: float) -> None:
            v = a.get(name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not lo <= v <= hi:
                raise CellError(f"{name} must be a number in [{lo}, {hi}]", f"body.job.args.{name}", 422)

        if (job.device, job.operation) == ("trypsin_dispenser", "dose"):
            number("volume_ml", *TRYPSIN_DOSE_ML_RANGE)
        elif (job.device, job.operation) == ("heater", "set_temperature"):
            number("celsius", *HEATER_CELSIUS_RANGE)
        elif (job.device, job.operation) == ("heater", "wait"):
            number("seconds", *HEATER_WAIT_S_RANGE)
        elif (job.device, job.operation) == ("decapper", "write_register"):
            reg, val = a.get("register"), a.get("value")
            if reg not in RGI100_DEFAULTS or reg == 220:
                raise CellError(f"register must be one of {sorted(set(RGI100_DEFAULTS) - {220})}",
                                "body.job.args.register", 422)
            if isinstance(val, bool) or not isinstance(val, int) or not -(2**31) <= val < 2**31:
                raise CellError("value must be a 32-bit signed integer (e.g. a rotation of -720°)",
                                "body.job.args.value", 422)
            if reg == 259 and not 1 <= val <= 1000:
                raise CellError("grip position is 1 (closed) … 1000 (open)", "body.job.args.value", 422)

    # ---- motion building blocks (program thread) ---------------------------------------------------
    def transit_q(self, q: np.ndarray) -> np.ndarray:
        """The arm folded up above ``q``'s place, keeping the tool's orientation (joints 2–4 parallel)."""
        total = q[1] + q[2] + q[3]
        return np.array([q[0], -2.2, 2.4, total - 0.2, q[4], q[5]])

    def movej(self, q: np.ndarray, log: EventLog, what: str) -> None:
        cfg = self.cell.data["robot"]
        self.robot.movej(q, cfg["movej_acceleration"], cfg["movej_speed"])
        log(what)

    def movel_q(self, q: np.ndarray, log: EventLog, what: str) -> None:
        cfg = self.cell.data["robot"]
        with self.cell.lock:
            pose = self.cell.kin.forward(q)
        self.robot.movel(pose, 0.5, cfg["approach_speed_m_s"])
        log(what)

    def go_to_transit_of(self, target_q: np.ndarray, log: EventLog) -> None:
        here = self.transit_q(self.robot.q)
        if np.abs(here - self.robot.q).max() > 1e-3:
            self.movej(here, log, "arm raised")
        self.movej(self.transit_q(target_q), log, "transit")

    def pick(self, obj: CellObject, location: str, log: EventLog) -> None:
        plan = self.cell.plan_grasp(obj, location)
        if self.robot.gripper.opening_mm < 45:
            self.robot.gripper.activated = True
            self.robot.gripper_move(0)
        self.go_to_transit_of(plan["far"], log)
        self.movej(plan["far"], log, "in front")
        self.movel_q(plan["pre"], log, "pre-grasp")
        self.movel_q(plan["pre_low"], log, "approach height")
        self.movel_q(plan["grasp"], log, "at grasp")
        self.robot.gripper.activated = True
        self.robot.gripper_move(255)
        if self.cell.held != obj.name:
            raise CellError(f"gripper closed but did not hold {obj.name}", "body.job", 409)
        log("grasped", object=obj.name)
        self.movel_q(plan["lifted"], log, "lifted")
        self.movel_q(plan["pre"], log, "retreated")
        self.movel_q(plan["far"], log, "clear")

    def place(self, obj: CellObject, location: str, log: EventLog) -> None:
        plan = self.cell.plan_grasp(obj, location)
        self.go_to_transit_of(plan["far"], log)
        self.movej(plan["far"], log, "in front")
        self.movel_q(plan["pre"], log, "pre-place")
        self.movel_q(plan["lifted"], log, "above place")
        self.movel_q(plan["grasp"], log, "set down")
        self.robot.gripper_move(0)
        if obj.location != location:
            raise CellError(f"{obj.name} was released but is not at {location}", "body.job", 409)
        log("released", object=obj.name, location=location)
        self.movel_q(plan["pre_low"], log, "retreated")
        self.movel_q(plan["pre"], log, "raised")
        self.movel_q(plan["far"], log, "clear")

    def go_home(self, log: EventLog) -> None:
        self.go_to_transit_of(self.home_q, log)
        self.movej(self.home_q, log, "home")

    # ---- jobs ------------------------------------------------------------------------------------------
    def run_pick_place(self, job: PickPlaceJob, log: EventLog) -> dict[str, Any]:
        obj = self.cell.objects[job.object]
        if job.from_location == "gripper":
            if self.cell.held != obj.name:
                raise CellError(f"the gripper does not hold {obj.name}", "body.job.from_location")
        else:
            if obj.location != job.from_location:
                raise CellError(f"{obj.name} is at {obj.location}, not at {job.from_location}", "body.job.from_location")
            if self.cell.held is not None:
                raise CellError(f"the gripper already holds {self.cell.held}", "body.job")
        occupant = self.cell.location_occupant(job.to_location)
        if occupant is not None and occupant != obj.name:
            raise CellError(f"{job.to_location} is occupied by {occupant}", "body.job.to_location")
        if self.cell.locations[job.to_location].inside == "incubator" or (
                job.from_location in self.cell.locations and self.cell.locations[job.from_location].inside):
            if not self.cell.door_open:
                raise CellError("the incubator door is closed: open it first (device incubator, open_door)",
                                "body.job")
        if job.from_location != "gripper":
            self.pick(obj, job.from_location, log)
        self.place(obj, job.to_location, log)
        return {"object": obj.name, "location": obj.location}

    def pour_tcp_poses(self, job: PourJob, src: CellObject) -> list[list[float]]:
        """The planned container motion, sampled at 500 Hz, as TCP poses for the twin's grasp.

        The plan's tool path is a rigid motion ΔT(t) = P(t)·P(0)⁻¹ (a rotation about the exit point);
        the twin carries it over to the cell (exit point where the landing rule puts it, the receiver's
        opening centre the source's landing offset beyond it and ``Cell.pour_clearance_m`` below; axis along the receiver
        location's approach), applies it to the container placed there at the catalogue start
        tilt, and grips the container at its own grasp point.
        """
        traj = job.plan.trajectory
        with self.cell.lock:
            dst = self.cell.objects[job.receiver]
            assert src.container is not None
            cell_exit = self.cell.pour_exit_point(src.container, dst)
            cell_axis = self.cell.pour_axis(dst)
            grasp_c = self.cell.grasp_point(src.container_name)
        assert src.container is not None
        plan_axis = np.asarray(traj.rotation_axis, dtype=float)
        plan_axis /= np.linalg.norm(plan_axis)
        plan_exit = np.asarray(traj.exit_point, dtype=float)
        # The plan's pour happens where the planner assumed the receiver to be; the twin carries the same
        # motion over to the receiver's real opening (A maps the plan's exit point and axis onto the cell's).
        align_rot = pin.Quaternion.FromTwoVectors(plan_axis, cell_axis).matrix()
        align = pin.SE3(align_rot, cell_exit - align_rot @ plan_exit)
        align_inv = align.inverse()
        self.last_alignment = {"exit_point_offset_mm": round(float(np.linalg.norm(cell_exit - plan_exit)) * 1000, 3),
                               "axis_angle_deg": round(math.degrees(math.acos(max(-1.0, min(1.0, float(
                                   plan_axis @ cell_axis))))), 3)}
        axis = cell_axis
        exit_point = cell_exit
        tilt0 = src.container.pour_start_tilt_rad
        # Container frame at the start: y along the rotation axis, z up before tilting.
        z0 = UP - axis * float(UP @ axis)
        z0 /= np.linalg.norm(z0)
        x0 = np.cross(axis, z0)
        rot0 = np.column_stack([x0, axis, z0]) @ pin.exp3(np.array([0.0, tilt0, 0.0]))
        origin0 = exit_point - rot0 @ src.container.liquid_exit_point(tilt0)
        container0 = pin.SE3(rot0, origin0)
        container_to_tcp = pin.SE3(R_TOOL_CONTAINER.T, grasp_c)
        p0 = pose_to_se3(traj.waypoints[0].tcp_pose)
        times = np.array([w.t_s for w in traj.waypoints])
        poses = [pose_to_se3(w.tcp_pose) for w in traj.waypoints]
        out: list[list[float]] = []
        n = max(1, int(math.ceil((times[-1] - times[0]) / CONTROL_PERIOD_S)))
        k = 0
        for i in range(n + 1):
            t = times[0] + i * CONTROL_PERIOD_S
            while k < len(times) - 2 and t > times[k + 1]:
                k += 1
            span = times[k + 1] - times[k]
            alpha = 0.0 if span <= 0 else min(max((t - times[k]) / span, 0.0), 1.0)
            a, b = poses[k], poses[k + 1]
            rel = pin.log3(a.rotation.T @ b.rotation)
            pt = pin.SE3(a.rotation @ pin.exp3(rel * alpha), a.translation + (b.translation - a.translation) * alpha)
            delta = align * (pt * p0.inverse()) * align_inv
            container = delta * container0
            out.append(se3_to_pose(container * container_to_tcp))
        return out

    SET_POINT_EVERY = 10  # IK at 50 Hz set points; joint-linear in between, as servoj interpolates

    def follow_tcp_path(self, path: list[list[float]], log: EventLog) -> None:
        q = self.robot.q.copy()
        knots: list[tuple[int, np.ndarray]] = []
        indices = list(range(0, len(path), self.SET_POINT_EVERY))
        if indices[-1] != len(path) - 1:
            indices.append(len(path) - 1)
        for i in indices:
            res = self.robot.kin.inverse(path[i], q, seeds=0 if i else 8, max_iter=40)
            if not res.ok:
                raise MotionError(f"pour path sample {i} is not reachable")
            if i and np.abs(res.q - q).max() > 0.2:
                raise MotionError(f"pour path jumps between arm configurations at sample {i}")
            knots.append((i, res.q))
            q = res.q
        joints: list[np.ndarray] = [knots[0][1]]
        for (i0, q0), (i1, q1) in zip(knots, knots[1:], strict=False):
            for k in range(1, i1 - i0 + 1):
                joints.append(q0 + (q1 - q0) * (k / (i1 - i0)))
        self.robot.ensure_can_move()
        self.robot.movej(joints[0], 1.0, 0.5)
        log("at pour start")
        self.robot.run_path(joints[1:])

    def _take_open_source(self, source: str, receiver: str, log: EventLog) -> tuple[CellObject, CellObject, bool, str]:
        """Check both containers are open and hold the source: (source, receiver, was held, its location)."""
        src = self.cell.objects[source]
        dst = self.cell.objects[receiver]
        if src.capped:
            raise CellError(f"{src.name} is capped: open it at the decapper first", "body.job.source")
        if dst.capped:
            raise CellError(f"{dst.name} is capped: open it at the decapper first", "body.job.receiver")
        was_held = self.cell.held == src.name
        home_location = src.location
        if not was_held:
            if self.cell.held is not None:
                raise CellError(f"the gripper already holds {self.cell.held}", "body.job")
            self.pick(src, src.location, log)
        return src, dst, was_held, home_location

    def run_pour(self, job: PourJob, log: EventLog) -> dict[str, Any]:
        src, dst, was_held, home_location = self._take_open_source(job.source, job.receiver, log)
        path = self.pour_tcp_poses(job, src)
        self.go_to_transit_of(self.robot.ik(path[0], self.transit_q(self.robot.q)), log)
        params = self._pour_parameters(src.container_name)
        start_src, start_dst = src.liquid_ml, dst.liquid_ml
        pour = self.cell.begin_pour(src, dst, params)
        log("pour started", source=src.name, receiver=dst.name, source_ml=round(start_src, 3))
        try:
            self.follow_tcp_path(path, log)
        finally:
            self.cell.end_pour()
        log("pour finished", poured_ml=round(pour.poured_ml, 3), received_ml=round(pour.received_ml, 3),
            spilled_ml=round(pour.spilled_ml, 3))
        if not was_held:
            self.place(src, home_location, log)
        return {"poured_ml": pour.received_ml, "spilled_ml": pour.spilled_ml, "left_source_ml": pour.poured_ml,
                "source_before_ml": start_src, "source_after_ml": src.liquid_ml,
                "receiver_before_ml": start_dst, "receiver_after_ml": dst.liquid_ml,
                "max_tilt_deg": math.degrees(pour.max_tilt_rad), "pour_model": params.as_dict(),
                "plan_alignment": dict(self.last_alignment),
                "planned_received_ml": job.plan.predicted_received_ml}

    def _pour_parameters(self, container: str | None = None) -> PourParameters:
        """Drawn around the container's calibrated nominal values (the defaults for None), seeded by (seed,
        pour number)."""
        self.pours_run += 1
        return PourParameters.randomised(np.random.default_rng([self.seed, self.pours_run]), container)

    def run_empty(self, job: EmptyJob, log: EventLog) -> dict[str, Any]:
        src, dst, was_held, home_location = self._take_open_source(job.source, job.receiver, log)
        assert src.container is not None
        with self.cell.lock:
            start = pose_to_se3(self.cell.pour_start_tcp(src, dst))
            tilt0 = src.container.pour_start_tilt_rad
        axis = self.cell.pour_axis(dst)
        # Rotate about the exit point, about the pour axis (the container's tilt axis).
        with self.cell.lock:
            cont0 = start * pin.SE3(R_TOOL_CONTAINER.T, self.cell.grasp_point(src.container_name)).inverse()
        exit_w = cont0.act(src.container.liquid_exit_point(tilt0))
        target_tilt = math.radians(job.angle_deg)
        sweep = max(target_tilt - tilt0, 0.0)
        speed = math.radians(30.0)
        t_rot = sweep / speed
        samples: list[list[float]] = []
        steps = max(1, int(t_rot / CONTROL_PERIOD_S))
        for i in range(steps + 1):
            ang = sweep * i / steps
            rot = pin.SE3(pin.exp3(axis * ang), np.zeros(3))
            about = pin.SE3(np.eye(3), exit_w) * rot * pin.SE3(np.eye(3), -exit_w)
            samples.append(se3_to_pose(about * start))
        params = self._pour_parameters(src.container_name)
        start_src, start_dst = src.liquid_ml, dst.liquid_ml
        pour = self.cell.begin_pour(src, dst, params)
        log("emptying", source=src.name, receiver=dst.name)
        self.go_to_transit_of(self.robot.ik(samples[0], self.transit_q(self.robot.q)), log)
        try:
            self.follow_tcp_path(samples, log)
            held_s = 0.0
            while held_s < 30.0:
                before = pour.poured_ml
                self.robot.idle(0.5)
                held_s += 0.5
                if pour.poured_ml - before < 0.01:
                    break
            self.follow_tcp_path(samples[::-1], log)
        finally:
            self.cell.end_pour()
        log("emptied", received_ml=round(pour.received_ml, 3), spilled_ml=round(pour.spilled_ml, 3))
        if not was_held:
            self.place(src, home_location, log)
        return {"poured_ml": pour.received_ml, "spilled_ml": pour.spilled_ml, "source_before_ml": start_src,
                "source_after_ml": src.liquid_ml, "receiver_before_ml": start_dst,
                "receiver_after_ml": dst.liquid_ml, "pour_model": params.as_dict()}

    def run_device(self, job: DeviceJob, log: EventLog, seed: int) -> dict[str, Any]:
        d = self.devices
        a = job.args
        self.update_devices()
        key = (job.device, job.operation)
        if key == ("incubator", "open_door"):
            self.robot.idle(2.0)
            self.cell.set_door(True)
            return {"door_open": True}
        if key == ("incubator", "close_door"):
            self.robot.idle(2.0)
            self.cell.set_door(False)
            return {"door_open": False}
        if key == ("microscope", "capture"):
            name = self.cell.location_occupant("microscope_stage")
            if name is None:
                raise CellError("no flask on microscope_stage", "body.job")
            obj = self.cell.objects[name]
            from labpour.render import render_microscope_image
            self.robot.idle(1.5)
            image = render_microscope_image(float(obj.confluence or 0.0), seed=seed)
            d.microscope_captures += 1
            return {"object": name, "image_png_base64": _png_base64(image.image), "width": image.image.shape[1],
                    "height": image.image.shape[0]}
        if key in (("decapper", "open"), ("decapper", "close")):
            name = self.cell.location_occupant("decapper")
            if name is None:
                raise CellError("no container at the decapper", "body.job")
            obj = self.cell.objects[name]
            opening = job.operation == "open"
            if opening and not obj.capped:
                raise CellError(f"{name} is already open", "body.job")
            if not opening and obj.capped:
                raise CellError(f"{name} is already capped", "body.job")
            if not opening and name not in d.caps_parked:
                raise CellError(f"the decapper does not hold the cap of {name}", "body.job")
            regs = d.decapper_registers
            regs[256] = 1
            regs[259] = 1
            regs[220] = 2  # gripped
            self.robot.idle(1.0)
            regs[261] = -720 if opening else 720
            self.robot.idle(abs(regs[261]) / (3.6 * max(regs[263], 1)))
            regs[259] = 1000
            regs[220] = 0
            obj.capped = not opening
            if opening:
                d.caps_parked.append(name)
            else:
                d.caps_parked.remove(name)
            return {"object": name, "capped": obj.capped, "registers": {str(k): v for k, v in regs.items()}}
        if key == ("decapper", "write_register"):
            return self._decapper_register(int(a["register"]), int(a["value"]))
        if key == ("decapper", "read_registers"):
            return {"registers": {str(k): v for k, v in d.decapper_registers.items()}}
        if key == ("trypsin_dispenser", "dose"):
            name = self.cell.location_occupant("flask_holder")
            if name is None:
                raise CellError("no container in flask_holder to dose into", "body.job")
            obj = self.cell.objects[name]
            if obj.capped:
                raise CellError(f"{name} is capped", "body.job")
            volume = float(a["volume_ml"])
            if volume > d.trypsin_reservoir_ml:
                raise CellError(f"the trypsin reservoir holds only {d.trypsin_reservoir_ml:.1f} mL", "body.job")
            self.robot.idle(volume / 2.0)  # 2 mL/s
            d.trypsin_reservoir_ml -= volume
            obj.liquid_ml += volume
            parts = [p for p in obj.liquid.split(" + ") if p] if obj.liquid_ml - volume >= 0.5 else []
            obj.liquid = " + ".join([*parts, "trypsin"] if "trypsin" not in parts else parts)
            return {"object": name, "dosed_ml": volume, "reservoir_ml": d.trypsin_reservoir_ml}
        if key in (("balance", "tare"), ("balance", "weigh")):
            return self._balance(job.operation, seed)
        if key == ("heater", "set_temperature"):
            d.heater_setpoint_c = float(a["celsius"])
            return {"setpoint_c": d.heater_setpoint_c}
        if key == ("heater", "wait"):
            self.robot.idle(float(a["seconds"]))
            self.update_devices()
            name = self.cell.location_occupant("heater")
            return {"object": name, "temperature_c": None if name is None else self.cell.objects[name].temperature_c}
        raise CellError(f"unsupported operation {job.device}.{job.operation}", "body.job.operation", 422)

    def _balance_load_g(self) -> tuple[float, str | None]:
        """What lies on the pan, in grams: the holder and the container in it with its liquid."""
        cfg = self.cell.data["balance"]
        name = self.cell.location_occupant(cfg["under"])
        load = float(cfg["holder_mass_g"])
        if name is not None:
            obj = self.cell.objects[name]
            empty = cfg["empty_container_g"].get(obj.container_name)
            if empty is None:
                raise CellError(f"the balance has no empty mass for {obj.container_name} ({name})", "body.job")
            load += float(empty) + obj.liquid_ml * density_g_per_ml(obj.liquid)
        if load > float(cfg["capacity_g"]):
            raise CellError(f"the balance is overloaded ({load:.0f} g > {cfg['capacity_g']:.0f} g)", "body.job")
        return load, name

    def _balance(self, operation: str, seed: int) -> dict[str, Any]:
        """A stable reading (as a lab balance's "send stable weight"): wait until the pan has settled,
        then read with the balance's repeatability, rounded to its readability. ``tare`` zeroes the net
        reading at the current load."""
        cfg = self.cell.data["balance"]
        self.robot.idle(float(cfg["settle_s"]))
        load, name = self._balance_load_g()
        d = self.devices
        d.balance_readings += 1
        noise = float(np.random.default_rng([seed, d.balance_readings]).normal(0.0, float(cfg["repeatability_sd_g"])))
        step = float(cfg["readability_g"])

        def shown(grams: float) -> float:
            return round(round(grams / step) * step, 6)

        if operation == "tare":
            d.balance_tare_g = load + noise
            return {"on_pan": name, "net_g": 0.0, "gross_g": shown(load + noise), "unit": "g", "stable": True}
        return {"on_pan": name, "net_g": shown(load + noise - d.balance_tare_g), "gross_g": shown(load + noise),
                "unit": "g", "stable": True}

    def _decapper_register(self, register: int, value: int) -> dict[str, Any]:
        """RGI100 semantics: 256 = 1 initialises; 259 grips (1 closed … 1000 open; 220 reads 2 while
        gripping); 261 rotates by ``value`` degrees: −360 or more while gripping a capped container's cap
        unscrews it, +360 or more screws a parked cap back on."""
        d = self.devices
        regs = d.decapper_registers
        if register != 256 and regs[256] != 1:
            raise CellError("the decapper is not initialised: write 1 to register 256 first", "body.job.args.register")
        result: dict[str, Any] = {}
        if register == 259:
            regs[259] = value
            regs[220] = 2 if value < 1000 else 0
            self.robot.idle(abs(1000 - value) / 1000 * 100.0 / max(regs[260], 1))
        elif register == 261:
            name = self.cell.location_occupant("decapper")
            if regs[220] != 2 or name is None:
                raise CellError("rotation needs a container at the decapper and the gripper closed (259)",
                                "body.job.args.register")
            obj = self.cell.objects[name]
            self.robot.idle(abs(value) / (3.6 * max(regs[263], 1)))
            regs[261] = value
            if value <= -360 and obj.capped:
                obj.capped = False
                d.caps_parked.append(name)
                result["uncapped"] = name
            elif value >= 360 and not obj.capped and name in d.caps_parked:
                obj.capped = True
                d.caps_parked.remove(name)
                result["capped"] = name
        else:
            regs[register] = value
            self.robot.idle(0.05)
        return {**result, "registers": {str(k): v for k, v in regs.items()}}

    def run_script(self, job: ScriptJob, log: EventLog) -> dict[str, Any]:
        program = compile_script(job.script)
        messages: list[str] = []
        Interpreter(self.robot, messages.append).run(program)
        for m in messages:
            log("textmsg", text=m)
        return {"messages": messages}


def _png_base64(image: np.ndarray) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


__all__ = ["HOME_Q", "Robot", "Twin"]
