"""The twin's UR controller: joint state stepped at 500 Hz, safety limits, I/O and the gripper.

Motions are computed as whole joint paths first and checked (limits, workspace, collisions)
before the arm moves; while they run, each 2 ms step is checked again (joint limits and
speeds every step, workspace and collisions every few steps). A violation is a protective stop:
the program is aborted, the arm stops and the reason is kept until ``unlock``.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import TypedDict

import numpy as np
from numpy.typing import NDArray

from labpour.gateway.kinematics import JOINT_LOWER, JOINT_SPEED_LIMIT, JOINT_UPPER, UR5eKinematics, se3_to_pose
from labpour.gateway.motion import CONTROL_PERIOD_S, MotionError, movej_path, movel_path

HOME_Q = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)


class ProgramAborted(Exception):
    """The running program was stopped (new program, stop command, protective stop)."""


class ProtectiveStop(Exception):
    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass
class Workspace:
    """Box the TCP and flange must stay in (base frame, m)."""

    lower: tuple[float, float, float] = (-0.95, -0.95, -0.02)
    upper: tuple[float, float, float] = (0.95, 0.95, 1.10)

    def violation(self, point: np.ndarray, what: str) -> str | None:
        for i, axis in enumerate("xyz"):
            if not self.lower[i] <= point[i] <= self.upper[i]:
                return f"{what} leaves the workspace box ({axis} = {point[i]:.3f} m)"
        return None


@dataclass
class Gripper:
    """Robotiq Hand-E: 0–50 mm opening; rq_* positions are 0 (open) … 255 (closed)."""

    activated: bool = False
    opening_mm: float = 50.0
    speed: int = 255
    force: int = 255
    object_detected: bool = False

    def speed_mm_s(self) -> float:
        return 20.0 + (150.0 - 20.0) * self.speed / 255.0


@dataclass
class PaceClock:
    """Ties simulated time to wall time by ``speed_factor`` (None: as fast as possible)."""

    speed_factor: float | None
    _anchor_wall: float = field(default_factory=time.perf_counter)
    _anchor_sim: float = 0.0

    def anchor(self, sim_t: float) -> None:
        self._anchor_wall, self._anchor_sim = time.perf_counter(), sim_t

    def wait(self, sim_t: float) -> None:
        if self.speed_factor is None:
            return
        due = self._anchor_wall + (sim_t - self._anchor_sim) / self.speed_factor
        delay = due - time.perf_counter()
        if delay > 0.0005:
            time.sleep(delay)

    def owed_sim_s(self, sim_t: float) -> float:
        """Simulated seconds the twin is behind the wall clock at ``sim_t`` (0 when on time or unpaced): a host
        that starved the twin's thread leaves it this far behind, and it runs unpaced until it has caught up."""
        if self.speed_factor is None:
            return 0.0
        return max(0.0, (time.perf_counter() - self._anchor_wall) * self.speed_factor - (sim_t - self._anchor_sim))


CollisionCheck = Callable[[np.ndarray], "str | None"]
RegisterValue = int | float | bool


class RobotSnapshot(TypedDict):
    """The arm's state at one instant (``Robot.snapshot``): joints as arrays, the rest as plain values."""

    time: float
    q: NDArray[np.float64]
    qd: NDArray[np.float64]
    q_target: NDArray[np.float64]
    qd_target: NDArray[np.float64]
    tcp_pose: list[float]
    tcp_speed: list[float]
    target_tcp_pose: list[float]
    elbow: list[float]
    tcp_offset: list[float]
    robot_mode: str
    safety_mode: str
    digital_out: list[bool]
    digital_in: list[bool]
    tool_out: list[bool]
    gripper_mm: float
    analog_out: list[float]
    analog_in: list[float]


class Robot:
    """Controller state and motion; every method is thread-safe through ``lock``."""

    def __init__(
        self,
        kinematics: UR5eKinematics | None = None,
        *,
        speed_factor: float | None = 1.0,
        workspace: Workspace | None = None,
        collision_every: int = 5,
    ) -> None:
        self.kin = kinematics or UR5eKinematics()
        self.lock = threading.RLock()
        self.q = np.array(HOME_Q)
        self.qd = np.zeros(6)
        self.q_target = self.q.copy()
        self.qd_target = np.zeros(6)
        self.sim_time = 0.0
        self.robot_mode = "RUNNING"
        self.safety_mode = "NORMAL"
        self.stop_reason: str | None = None
        self.digital_out = [False] * 8
        self.digital_in = [False] * 8
        self.tool_out = [False] * 2
        self.analog_out = [0.0, 0.0]  # standard analog outputs (V)
        self.analog_in = [0.0, 0.0]  # standard analog inputs (V): nothing in the cell drives them
        self.payload_kg = 0.0
        self.payload_cog = [0.0, 0.0, 0.0]
        self.teach_mode = False  # freedrive: the twin has no hand to guide it, the arm holds still
        self.input_written_at: dict[str, float] = {}  # RTDE input name → wall time of its last data package
        self.gripper = Gripper()
        self.workspace = workspace or Workspace()
        self.collision_check: CollisionCheck | None = None
        self.collision_every = collision_every
        self.clock = PaceClock(speed_factor)
        self.abort = threading.Event()
        self.listeners: list[Callable[[Robot], None]] = []  # called after every step (cell sync)
        # Long idles skip the listeners between their ends (nothing moves) unless this says a step matters
        # (liquid pouring from a held container keeps flowing while the arm stands still).
        self.listen_while_idle: Callable[[], bool] | None = None
        self.registers: dict[str, dict[int, RegisterValue]] = {
            k: {} for k in ("input_int", "input_double", "input_bit", "output_int", "output_double", "output_bit")
        }
        self.paused = False
        self._pending: list[np.ndarray] = []  # rest of a move with a blend radius, finished or blended next
        self.busy = False  # a program runs: controller time then advances only by its steps
        self._last_step_wall = time.perf_counter()
        self._step_count = 0
        self._wall_started = time.perf_counter()
        self.gripper_hook: Callable[[Robot, bool], float] | None = None  # returns object width (mm) or 0
        self._cart: dict[str, list[float]] = {}
        self._state_kin = UR5eKinematics(tcp_offset=self.kin.tcp_offset)
        self._cart_dirty = True

    # ---- state ----------------------------------------------------------------------------
    @property
    def speed_factor(self) -> float | None:
        return self.clock.speed_factor

    def refresh(self) -> None:
        """Mark the Cartesian state stale; it is computed when read (a separate model, under the lock)."""
        self._cart_dirty = True

    def _cart_state(self) -> dict[str, list[float]]:
        with self.lock:
            if self._cart_dirty:
                kin = self._state_kin
                pose = kin.forward(self.q)
                elbow = [float(x) for x in kin.data.oMi[3].translation]
                speed = [float(x) for x in kin.jacobian(self.q) @ self.qd] if np.any(self.qd) else [0.0] * 6
                target = pose if np.array_equal(self.q_target, self.q) else kin.forward(self.q_target)
                self._cart = {"tcp_pose": pose, "tcp_speed": speed, "target_tcp_pose": target, "elbow": elbow}
                self._cart_dirty = False
            return self._cart

    def tcp_pose(self) -> list[float]:
        return list(self._cart_state()["tcp_pose"])

    def tcp_speed(self) -> list[float]:
        return list(self._cart_state()["tcp_speed"])

    def set_tcp(self, offset: list[float]) -> None:
        with self.lock:
            self.kin.set_tcp(offset)
            self._state_kin.set_tcp(offset)
            self.refresh()

    def _catch_up(self) -> None:
        """While no program runs, controller time follows the wall clock (as a real controller's does)."""
        now = time.perf_counter()
        if not self.busy:
            self.sim_time += max(0.0, now - self._last_step_wall)
        self._last_step_wall = now

    def controller_time(self) -> float:
        with self.lock:
            if self.busy:
                return self.sim_time
            return self.sim_time + max(0.0, time.perf_counter() - self._last_step_wall)

    def snapshot(self) -> RobotSnapshot:
        with self.lock:
            cart = self._cart_state()
            return {
                "time": self.controller_time(),
                "q": self.q.copy(),
                "qd": self.qd.copy(),
                "q_target": self.q_target.copy(),
                "qd_target": self.qd_target.copy(),
                "tcp_pose": list(cart["tcp_pose"]),
                "tcp_speed": list(cart["tcp_speed"]),
                "target_tcp_pose": list(cart["target_tcp_pose"]),
                "elbow": list(cart["elbow"]),
                "tcp_offset": list(self.kin.tcp_offset),
                "robot_mode": self.robot_mode,
                "safety_mode": self.safety_mode,
                "digital_out": list(self.digital_out),
                "digital_in": list(self.digital_in),
                "tool_out": list(self.tool_out),
                "gripper_mm": self.gripper.opening_mm,
                "analog_out": list(self.analog_out),
                "analog_in": list(self.analog_in),
            }

    # ---- safety ---------------------------------------------------------------------------
    def ensure_can_move(self) -> None:
        if self.abort.is_set():
            raise ProgramAborted("program stopped")
        if self.safety_mode != "NORMAL":
            raise ProtectiveStop(self.stop_reason or "protective stop: unlock it before moving")
        if self.robot_mode != "RUNNING":
            raise ProtectiveStop(f"robot is not running (mode {self.robot_mode}): power on and release the brakes")

    def violation(self, q: np.ndarray, q_prev: np.ndarray | None, check_collision: bool) -> str | None:
        for i in range(6):
            if not JOINT_LOWER[i] - 1e-9 <= q[i] <= JOINT_UPPER[i] + 1e-9:
                return f"joint {i} position limit ({math.degrees(q[i]):.1f}°)"
        if q_prev is not None:
            speed = np.abs(q - q_prev) / CONTROL_PERIOD_S
            worst = int(np.argmax(speed))
            if speed[worst] > JOINT_SPEED_LIMIT * 1.0001:
                return f"joint {worst} speed limit ({math.degrees(speed[worst]):.0f}°/s > 180°/s)"
        if check_collision:
            flange = self.kin.flange_se3(q)
            tcp = flange * self.kin._tcp
            for point, what in ((flange.translation, "flange"), (tcp.translation, "TCP")):
                reason = self.workspace.violation(point, what)
                if reason:
                    return reason
            if self.collision_check is not None:
                return self.collision_check(q)
        return None

    def protective_stop(self, reason: str) -> None:
        with self.lock:
            self.safety_mode = "PROTECTIVE_STOP"
            self.stop_reason = f"protective stop: {reason}"
            self.qd = np.zeros(6)
            self.qd_target = np.zeros(6)
            self.abort.set()

    def unlock(self) -> bool:
        with self.lock:
            if self.safety_mode != "PROTECTIVE_STOP":
                return False
            self.safety_mode = "NORMAL"
            self.stop_reason = None
            self.abort.clear()
            return True

    COLLISION_CHECK_TRAVEL_RAD = 0.01  # joint travel between collision checks along a planned path

    def validate_path(self, path: list[np.ndarray], every: int = 50) -> None:
        """Check a planned path before any motion (MotionError): limits and speeds at every step;
        workspace and collisions after every 0.01 rad of joint travel, at most ``every`` steps apart."""
        prev = self.q
        travel = 0.0
        since = 0
        last = len(path) - 1
        for i, q in enumerate(path):
            travel += float(np.max(np.abs(q - prev)))
            since += 1
            check = travel >= self.COLLISION_CHECK_TRAVEL_RAD or since >= every or i == last
            reason = self.violation(q, prev, check)
            if reason:
                raise MotionError(f"planned motion violates a safety limit: {reason}")
            if check:
                travel, since = 0.0, 0
            prev = q

    # ---- stepping -------------------------------------------------------------------------
    def step_to(self, q: np.ndarray, validated: bool = False) -> None:
        """One 2 ms controller step to joint position q (checked; collisions only if not ``validated``)."""
        while self.paused and not self.abort.is_set():
            time.sleep(0.01)
        if self.abort.is_set():
            raise ProgramAborted(self.stop_reason or "program stopped")
        self._step_count += 1
        if not validated:  # a validated path was checked step by step before it started
            reason = self.violation(q, self.q, self._step_count % self.collision_every == 0)
            if reason:
                self.protective_stop(reason)
                raise ProtectiveStop(self.stop_reason or reason)
        with self.lock:
            self.qd = (q - self.q) / CONTROL_PERIOD_S
            self.q_target = q.copy()
            self.qd_target = self.qd.copy()
            self.q = q.copy()
            self._catch_up()
            self.sim_time += CONTROL_PERIOD_S
        self.refresh()
        for listener in self.listeners:
            listener(self)
        self.clock.wait(self.sim_time)

    def idle(self, seconds: float) -> None:
        """Let controller time pass with the arm still (sleep, gripper travel)."""
        steps = max(0, round(seconds / CONTROL_PERIOD_S))
        with self.lock:
            self.qd = np.zeros(6)
            self.qd_target = np.zeros(6)
        self.refresh()
        every_step = steps < 50 or (self.listen_while_idle is not None and self.listen_while_idle())
        for _ in range(steps):
            if self.abort.is_set():
                raise ProgramAborted(self.stop_reason or "program stopped")
            with self.lock:
                self._catch_up()
                self.sim_time += CONTROL_PERIOD_S
            if self.listeners and every_step:
                for listener in self.listeners:
                    listener(self)
            self.clock.wait(self.sim_time)
        for listener in self.listeners:
            listener(self)

    def run_path(self, path: list[np.ndarray], blend_radius_m: float = 0.0) -> None:
        """Check the whole path against the cell first, then move (limits still checked every step).

        With a blend radius the move is left unfinished where the TCP comes within the radius of its
        target; the next move starts from that target and the two are blended over that last stretch
        (a smooth joint-space cross-fade), so the arm rounds the corner without stopping. Anything but
        another move finishes the pending one first (``flush``).
        """
        for _ in self.path_steps(path, blend_radius_m):
            pass

    def path_steps(self, path: list[np.ndarray], blend_radius_m: float = 0.0) -> Iterator[None]:
        """``run_path`` one 2 ms step per iteration (for a controller loop that does more between steps)."""
        self.ensure_can_move()
        if self._pending:
            path = self._blend(self._pending, path)
            self._pending = []
        keep = self._blend_steps(path, blend_radius_m) if blend_radius_m > 0 else 0
        self.validate_path(path)
        for q in path[: len(path) - keep]:
            self.step_to(q, validated=True)
            yield
        if keep:
            self._pending = path[len(path) - keep :]
            return
        self.come_to_rest()

    def come_to_rest(self) -> None:
        with self.lock:
            self.qd = np.zeros(6)
            self.qd_target = np.zeros(6)
        self.refresh()

    def _blend_steps(self, path: list[np.ndarray], radius: float) -> int:
        """Trailing steps of ``path`` whose TCP lies within ``radius`` of the path's end (at most half of it)."""
        end = self.kin.forward(path[-1])[:3]
        count = 0
        for k in range(len(path) - 1, len(path) // 2, -5):
            here = self.kin.forward(path[k])[:3]
            if math.dist(here, end) >= radius:
                break
            count = len(path) - k
        return count

    @staticmethod
    def _blend(rest: list[np.ndarray], new: list[np.ndarray]) -> list[np.ndarray]:
        n = len(rest)
        out = []
        for k in range(n):
            w = 0.5 - 0.5 * math.cos(math.pi * (k + 1) / n)
            nxt = new[min(k, len(new) - 1)] if new else rest[-1]
            out.append(rest[k] * (1 - w) + nxt * w)
        return out + list(new[n:])

    def flush(self) -> None:
        """Finish a move left pending for blending."""
        for _ in self.flush_steps():
            pass

    def flush_steps(self) -> Iterator[None]:
        if self._pending:
            rest, self._pending = self._pending, []
            for q in rest:
                self.step_to(q, validated=True)
                yield
            self.come_to_rest()

    @property
    def plan_start(self) -> np.ndarray:
        """Where the next move starts: the pending move's target, or the present joints."""
        return self._pending[-1].copy() if self._pending else self.q.copy()

    # ---- UR motion commands ---------------------------------------------------------------
    def ik(self, pose: list[float], q_near: np.ndarray | None = None) -> np.ndarray:
        result = self.kin.inverse(pose, self.q if q_near is None else q_near)
        if result.q is None:
            raise MotionError(
                f"pose {[round(x, 4) for x in pose]} is not reachable "
                f"(closest solution {result.position_error_m * 1000:.1f} mm away)"
            )
        return result.q

    def _ik_step(self, pose: list[float], q_near: np.ndarray) -> np.ndarray | None:
        result = self.kin.inverse(pose, q_near, seeds=0, max_iter=30, tol=1e-10)
        return result.q

    def movej_path(self, target_q: np.ndarray, a: float = 1.4, v: float = 1.05, t: float = 0.0) -> list[np.ndarray]:
        return movej_path(self.plan_start, np.asarray(target_q, dtype=float), max(a, 1e-6), max(v, 1e-6), t)

    def movel_path(
        self, pose: list[float], a: float = 1.2, v: float = 0.25, t: float = 0.0, start_q: np.ndarray | None = None
    ) -> list[np.ndarray]:
        q0 = self.plan_start if start_q is None else start_q
        return movel_path(q0, pose, max(a, 1e-6), max(v, 1e-6), t, self.kin.forward(q0), self._ik_step)

    def movej(self, target_q: np.ndarray, a: float = 1.4, v: float = 1.05, t: float = 0.0, r: float = 0.0) -> None:
        self.ensure_can_move()
        self.run_path(self.movej_path(target_q, a, v, t), r)

    def movel(self, pose: list[float], a: float = 1.2, v: float = 0.25, t: float = 0.0, r: float = 0.0) -> None:
        self.ensure_can_move()
        self.run_path(self.movel_path(pose, a, v, t), r)

    def servoj(self, q: np.ndarray, t: float = CONTROL_PERIOD_S) -> None:
        """Move to q over t seconds (linear in joint space), as servoj does between set points."""
        self.ensure_can_move()
        steps = max(1, round(t / CONTROL_PERIOD_S))
        q0 = self.q.copy()
        target = np.asarray(q, dtype=float)
        for i in range(1, steps + 1):
            self.step_to(q0 + (target - q0) * (i / steps))

    def speedj(self, qd: np.ndarray, a: float, t: float) -> None:
        self.ensure_can_move()
        qd_target = np.asarray(qd, dtype=float)
        current = self.qd.copy()
        for _ in range(max(1, round(t / CONTROL_PERIOD_S))):
            diff = qd_target - current
            limit = a * CONTROL_PERIOD_S
            current = current + np.clip(diff, -limit, limit)
            self.step_to(self.q + current * CONTROL_PERIOD_S)

    def speedl(self, xd: list[float], a: float, t: float) -> None:
        """Tool velocity [vx, vy, vz, wx, wy, wz] in the base frame, reached with acceleration a."""
        self.ensure_can_move()
        target = np.asarray(xd, dtype=float)
        current = np.asarray(self.tcp_speed())
        for _ in range(max(1, round(t / CONTROL_PERIOD_S))):
            diff = target - current
            limit = a * CONTROL_PERIOD_S
            current = current + np.clip(diff, -limit, limit)
            qd = np.linalg.lstsq(self.kin.jacobian(self.q), current, rcond=1e-6)[0]
            self.step_to(self.q + qd * CONTROL_PERIOD_S)

    def stop_motion(self, a: float) -> None:
        """stopj/stopl: decelerate the joints from their present speed to rest."""
        qd = self.qd.copy()
        a = max(a, 1e-6)
        while np.max(np.abs(qd)) > 1e-9:
            dec = a * CONTROL_PERIOD_S
            qd = np.sign(qd) * np.maximum(np.abs(qd) - dec, 0.0)
            self.step_to(self.q + qd * CONTROL_PERIOD_S)
        with self.lock:
            self.qd = np.zeros(6)
            self.qd_target = np.zeros(6)

    # ---- gripper --------------------------------------------------------------------------
    def gripper_move(self, position: int) -> None:
        """Robotiq position 0 (open) … 255 (closed); closing stops on an object between the fingers."""
        if self.abort.is_set():
            raise ProgramAborted(self.stop_reason or "program stopped")
        position = int(min(max(position, 0), 255))
        target_mm = 50.0 * (1.0 - position / 255.0)
        closing = target_mm < self.gripper.opening_mm
        width = 0.0
        if self.gripper_hook is not None:
            width = self.gripper_hook(self, closing) if closing or target_mm > self.gripper.opening_mm else 0.0
        final = max(target_mm, width) if closing and width > 0 else target_mm
        travel = abs(final - self.gripper.opening_mm)
        self.gripper.object_detected = closing and width > 0 and width > target_mm
        self.idle(travel / self.gripper.speed_mm_s())
        with self.lock:
            self.gripper.opening_mm = final

    def flange_pose(self) -> list[float]:
        return se3_to_pose(self.kin.flange_se3(self.q))
