"""The cell planner: a job in, motion primitives out (``labpour.gateway.primitives``), for any backend.

It reads the cell model (locations, objects, grasps, collisions, the pour's landing rule) and never moves
anything. ``validate`` runs in the request thread before a job is queued (422 or 409 before any motion);
``plan`` runs when the job's turn comes, from the arm's present joints, and checks the cell's preconditions
(the object where the job says, the target free, the incubator door open, containers uncapped).

The pick and place choreography lives here once: far → pre → pre_low → grasp → lifted → pre → far, with a
transit above the arm's place between locations; a pour's path becomes joint set points at 50 Hz here once.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from labpour.core.contracts.gateway import DeviceJob, EmptyJob, Job, PickPlaceJob, PourJob, ScriptJob
from labpour.gateway import devices
from labpour.gateway.cell import R_TOOL_CONTAINER, UP, Cell, CellError, CellObject, GraspPlan
from labpour.gateway.kinematics import JOINT_LOWER, JOINT_UPPER, UR5eKinematics, pose_to_se3, se3_to_pose
from labpour.gateway.motion import CONTROL_PERIOD_S, SET_POINT_EVERY, MotionError
from labpour.gateway.primitives import (
    GRIPPER_CLOSED,
    GRIPPER_OPEN,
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
from labpour.gateway.urscript import Call, ListLit, Node, Num, Program, ScriptError, Unary, compile_script, walk

SERVO_JUMP_RAD = 0.2  # a set point further than this from the last one changed arm configuration
OPEN_ENOUGH_MM = 45.0  # a gripper open this far needs no opening before a grasp
EMPTY_TILT_SPEED_RAD_S = math.radians(30.0)


@dataclass
class ArmAt:
    """Where the arm is when planning starts; ``gripper_mm`` None where the controller does not report it."""

    q: np.ndarray
    gripper_mm: float | None = None


@dataclass
class _Cursor:
    """The arm's joints as the plan leaves them, step after step."""

    q: np.ndarray
    steps: list[Step] = field(default_factory=list)


class CellPlanner:
    def __init__(self, cell: Cell, *, seed: int = 0) -> None:
        self.cell = cell
        cfg = cell.data["robot"]
        self.home_q = np.array(cfg["home_q"], dtype=float)
        self.movej_a, self.movej_v = float(cfg["movej_acceleration"]), float(cfg["movej_speed"])
        self.approach_a, self.approach_v = 0.5, float(cfg["approach_speed_m_s"])
        self.validation_kin = UR5eKinematics(tcp_offset=tuple(cfg["tcp_offset"]), seed=seed + 1)
        self.kin = UR5eKinematics(tcp_offset=tuple(cfg["tcp_offset"]))

    # ---- validation (request thread; nothing moves) ------------------------------------------------
    def _object(self, name: str, field_name: str) -> CellObject:
        obj = self.cell.objects.get(name)
        if obj is None:
            raise CellError(f"unknown object {name!r}; known: {', '.join(sorted(self.cell.objects))}", field_name, 422)
        return obj

    def _location(self, name: str, field_name: str) -> None:
        if name not in self.cell.locations:
            raise CellError(f"unknown location {name!r}; known: {', '.join(sorted(self.cell.locations))}", field_name, 422)

    def validate(self, job: Job) -> None:
        if isinstance(job, ScriptJob):
            self.validate_script_poses(compile_script(job.script))
        elif isinstance(job, PickPlaceJob):
            self.validate_pick_place(job)
        elif isinstance(job, PourJob):
            self.validate_pour(job)
        elif isinstance(job, EmptyJob):
            self._validate_source_receiver(job.source, job.receiver)
        elif isinstance(job, DeviceJob):
            devices.validate_call(job.device, job.operation, job.args)

    def validate_script_poses(self, program: Program) -> None:
        """Constant target poses of movej/movel/movep must be reachable (422 before any motion)."""

        def constant(node: Node) -> float | None:
            if isinstance(node, Num):
                return float(node.value)
            if isinstance(node, Unary) and node.op in "+-" and isinstance(node.operand, Num):
                return float(node.operand.value) * (-1.0 if node.op == "-" else 1.0)
            return None

        nodes: list[Node] = [*program.functions.values(), *program.body]
        for node in walk(nodes):
            if isinstance(node, Call) and node.func in ("movej", "movel", "movep") and node.args:
                target = node.args[0]
                if isinstance(target, ListLit) and target.is_pose:
                    values = [constant(item) for item in target.items]
                    known = [v for v in values if v is not None]
                    if len(known) == len(values):
                        res = self.validation_kin.inverse(known, self.home_q)
                        if not res.ok:
                            raise ScriptError(
                                f"{node.func}: pose {known} is not reachable "
                                f"({res.position_error_m * 1000:.0f} mm from the nearest solution)",
                                target.line,
                                target.col,
                            )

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
            raise CellError(
                f"the plan is for {job.plan.container} but {src.name} is a {src.container_name}", "body.job.plan.container", 422
            )
        traj = job.plan.trajectory
        if len(traj.waypoints) < 2:
            raise CellError("the trajectory needs at least two waypoints", "body.job.plan.trajectory.waypoints", 422)
        times = [w.t_s for w in traj.waypoints]
        if any(b < a for a, b in itertools.pairwise(times)):
            raise CellError("waypoint times must not decrease", "body.job.plan.trajectory.waypoints", 422)
        q = self.home_q
        poses, _ = self.pour_tcp_poses(job, src)
        for i, pose in enumerate(poses[::10]):
            res = self.validation_kin.inverse(pose, q)
            if res.q is None:
                raise CellError(
                    f"pour waypoint {i * 10} is not reachable ({res.position_error_m * 1000:.1f} mm from the nearest solution)",
                    "body.job.plan.trajectory.waypoints",
                    422,
                )
            q = res.q

    # ---- planning (the job's turn; nothing moves) ----------------------------------------------------
    def plan(self, job: Job, at: ArmAt) -> Plan:
        with self.cell.lock:
            if isinstance(job, ScriptJob):
                return Plan([RunScript(job.script)])
            if isinstance(job, DeviceJob):
                return Plan([DeviceCall(job.device, job.operation, dict(job.args))])
            cursor = _Cursor(np.asarray(at.q, dtype=float).copy())
            if isinstance(job, PickPlaceJob):
                return self._plan_pick_place(job, at, cursor)
            if isinstance(job, PourJob):
                return self._plan_pour(job, at, cursor)
            return self._plan_empty(job, at, cursor)

    # Pieces of a plan, for programs that put their own together (the benchmarks).
    def pick_steps(self, obj: CellObject, location: str, at: ArmAt) -> list[Step]:
        cursor = _Cursor(np.asarray(at.q, dtype=float).copy())
        self._pick(cursor, obj, location, at.gripper_mm)
        return cursor.steps

    def place_steps(self, obj: CellObject, location: str, at: ArmAt) -> list[Step]:
        cursor = _Cursor(np.asarray(at.q, dtype=float).copy())
        self._place(cursor, obj, location)
        return cursor.steps

    def transit_to_pose_steps(self, pose: list[float], at: ArmAt) -> list[Step]:
        """Up from where the arm is, across, and down to above the joints that reach ``pose``."""
        cursor = _Cursor(np.asarray(at.q, dtype=float).copy())
        self._transit(cursor, self._first_set_point(cursor, pose))
        return cursor.steps

    @staticmethod
    def transit_q(q: np.ndarray) -> np.ndarray:
        """The arm folded up above ``q``'s place, keeping the tool's orientation (joints 2–4 parallel).

        Joint 4 takes up the sum of joints 2–4, which keeps the orientation at any whole number of turns: of
        those within joint 4's limits, the one nearest its angle in ``q`` (a sum near -360° would otherwise
        put it past its limit)."""
        wrist = q[1] + q[2] + q[3] - 0.2
        turns = np.arange(-3, 4) * 2 * math.pi
        wrist = min((w for w in wrist + turns if JOINT_LOWER[3] <= w <= JOINT_UPPER[3]), key=lambda w: abs(w - q[3]))
        return np.array([q[0], -2.2, 2.4, wrist, q[4], q[5]])

    def _movej(self, cursor: _Cursor, q: np.ndarray, event: str) -> None:
        cursor.steps.append(MoveJ(q, self.movej_a, self.movej_v, event))
        cursor.q = q

    def _movel(self, cursor: _Cursor, q: np.ndarray, event: str) -> None:
        """A linear move to where the arm would be at ``q`` (the cell's grasp plans are joint configurations)."""
        cursor.steps.append(MoveL(self.cell.kin.forward(q), self.approach_a, self.approach_v, event))
        cursor.q = q

    def _transit(self, cursor: _Cursor, target_q: np.ndarray) -> None:
        here = self.transit_q(cursor.q)
        if np.abs(here - cursor.q).max() > 1e-3:
            self._movej(cursor, here, "arm raised")
        self._movej(cursor, self.transit_q(target_q), "transit")

    def _pick(self, cursor: _Cursor, obj: CellObject, location: str, gripper_mm: float | None) -> None:
        plan: GraspPlan = self.cell.plan_grasp(obj, location)
        if gripper_mm is None or gripper_mm < OPEN_ENOUGH_MM:
            cursor.steps.append(Grip(GRIPPER_OPEN))
        self._transit(cursor, plan["far"])
        self._movej(cursor, plan["far"], "in front")
        self._movel(cursor, plan["pre"], "pre-grasp")
        self._movel(cursor, plan["pre_low"], "approach height")
        self._movel(cursor, plan["grasp"], "at grasp")
        cursor.steps.append(Grip(GRIPPER_CLOSED, holds=obj.name, event="grasped", detail={"object": obj.name}))
        self._movel(cursor, plan["lifted"], "lifted")
        self._movel(cursor, plan["pre"], "retreated")
        self._movel(cursor, plan["far"], "clear")

    def _place(self, cursor: _Cursor, obj: CellObject, location: str) -> None:
        plan = self.cell.plan_grasp(obj, location)
        self._transit(cursor, plan["far"])
        self._movej(cursor, plan["far"], "in front")
        self._movel(cursor, plan["pre"], "pre-place")
        self._movel(cursor, plan["lifted"], "above place")
        self._movel(cursor, plan["grasp"], "set down")
        cursor.steps.append(
            Grip(GRIPPER_OPEN, places=(obj.name, location), event="released", detail={"object": obj.name, "location": location})
        )
        self._movel(cursor, plan["pre_low"], "retreated")
        self._movel(cursor, plan["pre"], "raised")
        self._movel(cursor, plan["far"], "clear")

    def _plan_pick_place(self, job: PickPlaceJob, at: ArmAt, cursor: _Cursor) -> Plan:
        cell = self.cell
        obj = cell.objects[job.object]
        if job.from_location == "gripper":
            if cell.held != obj.name:
                raise CellError(f"the gripper does not hold {obj.name}", "body.job.from_location")
        else:
            if obj.location != job.from_location:
                raise CellError(f"{obj.name} is at {obj.location}, not at {job.from_location}", "body.job.from_location")
            if cell.held is not None:
                raise CellError(f"the gripper already holds {cell.held}", "body.job")
        occupant = cell.location_occupant(job.to_location)
        if occupant is not None and occupant != obj.name:
            raise CellError(f"{job.to_location} is occupied by {occupant}", "body.job.to_location")
        if (
            cell.locations[job.to_location].inside == "incubator"
            or (job.from_location in cell.locations and cell.locations[job.from_location].inside)
        ) and not cell.door_open:
            raise CellError("the incubator door is closed: open it first (device incubator, open_door)", "body.job")
        if job.from_location != "gripper":
            self._pick(cursor, obj, job.from_location, at.gripper_mm)
        self._place(cursor, obj, job.to_location)
        return Plan(cursor.steps, {"object": obj.name, "location": job.to_location})

    def _take_open_source(
        self, cursor: _Cursor, source: str, receiver: str, at: ArmAt
    ) -> tuple[CellObject, CellObject, str | None]:
        """Check both containers are open, and pick the source unless it is held: (source, receiver, where the
        source goes back to, None if it was held)."""
        src = self.cell.objects[source]
        dst = self.cell.objects[receiver]
        if src.capped:
            raise CellError(f"{src.name} is capped: open it at the decapper first", "body.job.source")
        if dst.capped:
            raise CellError(f"{dst.name} is capped: open it at the decapper first", "body.job.receiver")
        if self.cell.held == src.name:
            return src, dst, None
        if self.cell.held is not None:
            raise CellError(f"the gripper already holds {self.cell.held}", "body.job")
        home_location = src.location
        self._pick(cursor, src, home_location, at.gripper_mm)
        return src, dst, home_location

    def _first_set_point(self, cursor: _Cursor, pose: list[float]) -> np.ndarray:
        res = self.kin.inverse(pose, self.transit_q(cursor.q))
        if res.q is None:
            raise MotionError(
                f"pose {[round(x, 4) for x in pose]} is not reachable "
                f"(closest solution {res.position_error_m * 1000:.1f} mm away)"
            )
        return res.q

    def _plan_pour(self, job: PourJob, at: ArmAt, cursor: _Cursor) -> Plan:
        src, dst, home_location = self._take_open_source(cursor, job.source, job.receiver, at)
        path, alignment = self.pour_tcp_poses(job, src)
        self._transit(cursor, self._first_set_point(cursor, path[0]))
        servo = self.servo_path(path, cursor.q)
        cursor.q = servo.set_points[-1]
        cursor.steps.append(Pour(src.name, dst.name, [servo], kind="pour"))
        if home_location is not None:
            self._place(cursor, src, home_location)
        return Plan(cursor.steps, {"plan_alignment": alignment, "planned_received_ml": job.plan.predicted_received_ml})

    def _plan_empty(self, job: EmptyJob, at: ArmAt, cursor: _Cursor) -> Plan:
        src, dst, home_location = self._take_open_source(cursor, job.source, job.receiver, at)
        assert src.container is not None
        start = pose_to_se3(self.cell.pour_start_tcp(src, dst))
        tilt0 = src.container.pour_start_tilt_rad
        axis = self.cell.pour_axis(dst)
        # Rotate about the exit point, about the pour axis (the container's tilt axis).
        cont0 = start * pin.SE3(R_TOOL_CONTAINER.T, self.cell.grasp_point(src.container_name)).inverse()
        exit_w = cont0.act(src.container.liquid_exit_point(tilt0))
        sweep = max(math.radians(job.angle_deg) - tilt0, 0.0)
        steps = max(1, int(sweep / EMPTY_TILT_SPEED_RAD_S / CONTROL_PERIOD_S))
        samples: list[list[float]] = []
        for i in range(steps + 1):
            rot = pin.SE3(pin.exp3(axis * (sweep * i / steps)), np.zeros(3))
            about = pin.SE3(np.eye(3), exit_w) * rot * pin.SE3(np.eye(3), -exit_w)
            samples.append(se3_to_pose(about * start))
        inner = _Cursor(cursor.q)
        self._transit(inner, self._first_set_point(inner, samples[0]))
        tilt = self.servo_path(samples, inner.q)
        back = self.servo_path(samples[::-1], tilt.set_points[-1])
        cursor.steps.append(Pour(src.name, dst.name, [*inner.steps, tilt, HoldWhileFlowing(), back], kind="empty"))
        cursor.q = back.set_points[-1]
        if home_location is not None:
            self._place(cursor, src, home_location)
        return Plan(cursor.steps)

    # ---- pours -------------------------------------------------------------------------------------------
    def pour_tcp_poses(self, job: PourJob, src: CellObject) -> tuple[list[list[float]], dict[str, float]]:
        """The planned container motion, sampled at 500 Hz, as TCP poses for the cell's grasp; and how far the
        plan's pour was moved to the cell's (``plan_alignment``).

        The plan's tool path is a rigid motion ΔT(t) = P(t)·P(0)⁻¹ (a rotation about the exit point);
        the planner carries it over to the cell (exit point where the landing rule puts it, the receiver's
        opening centre the source's landing offset beyond it and ``Cell.pour_clearance_m`` below; axis along the
        receiver location's approach), applies it to the container placed there at the catalogue start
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
        # The plan's pour happens where the planner assumed the receiver to be; the cell gets the same
        # motion carried over to the receiver's real opening (A maps the plan's exit point and axis onto the cell's).
        align_rot = pin.Quaternion.FromTwoVectors(plan_axis, cell_axis).matrix()
        align = pin.SE3(align_rot, cell_exit - align_rot @ plan_exit)
        align_inv = align.inverse()
        alignment = {
            "exit_point_offset_mm": round(float(np.linalg.norm(cell_exit - plan_exit)) * 1000, 3),
            "axis_angle_deg": round(math.degrees(math.acos(max(-1.0, min(1.0, float(plan_axis @ cell_axis))))), 3),
        }
        axis = cell_axis
        tilt0 = src.container.pour_start_tilt_rad
        # Container frame at the start: y along the rotation axis, z up before tilting.
        z0 = UP - axis * float(UP @ axis)
        z0 /= np.linalg.norm(z0)
        x0 = np.cross(axis, z0)
        rot0 = np.column_stack([x0, axis, z0]) @ pin.exp3(np.array([0.0, tilt0, 0.0]))
        origin0 = cell_exit - rot0 @ src.container.liquid_exit_point(tilt0)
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
            out.append(se3_to_pose(delta * container0 * container_to_tcp))
        return out, alignment

    def servo_path(self, path: list[list[float]], q_start: np.ndarray) -> ServoPath:
        """A TCP path sampled every controller period as joint set points at 50 Hz (and its last sample)."""
        q = np.asarray(q_start, dtype=float)
        indices = list(range(0, len(path), SET_POINT_EVERY))
        if indices[-1] != len(path) - 1:
            indices.append(len(path) - 1)
        set_points: list[np.ndarray] = []
        for i in indices:
            res = self.kin.inverse(path[i], q, seeds=0 if i else 8, max_iter=40)
            if res.q is None:
                raise MotionError(f"pour path sample {i} is not reachable")
            if i and np.abs(res.q - q).max() > SERVO_JUMP_RAD:
                raise MotionError(f"pour path jumps between arm configurations at sample {i}")
            set_points.append(res.q)
            q = res.q
        steps = [0] + [b - a for a, b in itertools.pairwise(indices)]
        return ServoPath(set_points, steps)
