"""Motion profiles with UR semantics, sampled at the controller's 500 Hz.

``movej``: trapezoidal joint profile; the leading axis (largest move) runs at the given
acceleration and speed, the other joints are scaled to arrive at the same time; a positive
``t`` sets the duration instead. ``movel``/``movep``: a straight tool path (position linear,
orientation by the rotation-vector geodesic) with a trapezoidal speed profile along it.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pinocchio as pin

from labpour.core.contracts.planner import UR_CONTROLLER_RATE_HZ
from labpour.gateway.kinematics import pose_to_se3, se3_to_pose

CONTROL_PERIOD_S = 1.0 / UR_CONTROLLER_RATE_HZ
# Inverse kinematics every 10 controller steps (50 Hz set points): Cartesian paths interpolate joint-linearly
# between them, servo paths (``CellPlanner.servo_path``) let servoj interpolate.
SET_POINT_EVERY = 10


class TwinError(Exception):
    """An expected refusal of the twin (reported to the caller, not logged as a crash)."""


class MotionError(TwinError):
    """A motion that cannot be carried out (unreachable, singular path)."""


class Trapezoid:
    """Speed profile over a distance: accelerate, cruise, decelerate (triangular if short)."""

    def __init__(self, distance: float, a: float, v: float, t: float = 0.0) -> None:
        self.distance = distance
        if distance <= 0:
            self.duration = self.t_acc = self.v_peak = 0.0
        elif t > 0:
            # t given: UR keeps the profile's shape; accelerate a quarter, cruise half, decelerate a quarter.
            self.duration, self.t_acc, self.v_peak = t, t / 4, distance / (0.75 * t)
        elif distance <= v * v / a:
            self.t_acc = math.sqrt(distance / a)
            self.v_peak = a * self.t_acc
            self.duration = 2 * self.t_acc
        else:
            self.t_acc, self.v_peak = v / a, v
            self.duration = distance / v + v / a
        self.acc = self.v_peak / self.t_acc if self.t_acc > 0 else 0.0

    def fraction(self, t: float) -> float:
        if self.distance <= 0 or t >= self.duration:
            return 1.0
        if t < self.t_acc:
            s = 0.5 * self.acc * t * t
        elif t <= self.duration - self.t_acc:
            s = 0.5 * self.acc * self.t_acc**2 + self.v_peak * (t - self.t_acc)
        else:
            rem = self.duration - t
            s = self.distance - 0.5 * self.acc * rem * rem
        return min(max(s / self.distance, 0.0), 1.0)

    def samples(self) -> list[float]:
        n = max(1, math.ceil(self.duration / CONTROL_PERIOD_S - 1e-9))
        return [self.fraction(i * self.duration / n) for i in range(1, n + 1)]


def movej_path(q0: np.ndarray, q1: np.ndarray, a: float, v: float, t: float = 0.0) -> list[np.ndarray]:
    delta = q1 - q0
    lead = float(np.max(np.abs(delta)))
    if lead < 1e-12:
        return [q0.copy() for _ in range(round(t / CONTROL_PERIOD_S))]  # a timed move in place still takes t
    out = [q0 + delta * s for s in Trapezoid(lead, a, v, t).samples()]
    out[-1] = q1.copy()
    return out


def movel_path(
    q0: np.ndarray,
    pose1: list[float],
    a: float,
    v: float,
    t: float,
    start_pose: list[float],
    ik: Callable[[list[float], np.ndarray], np.ndarray | None],
) -> list[np.ndarray]:
    """Joint samples along a straight tool path; ``ik(pose, q_near)`` solves each sample."""
    p0 = pose_to_se3(start_pose)
    p1 = pose_to_se3(pose1)
    dist = float(np.linalg.norm(p1.translation - p0.translation))
    rel = pin.log3(p0.rotation.T @ p1.rotation)
    angle = float(np.linalg.norm(rel))
    # Pure reorientations run with a and v read as rad/s² and rad/s, as the controller does.
    length = dist if dist > 1e-6 else angle
    if length < 1e-12:
        return [q0.copy() for _ in range(round(t / CONTROL_PERIOD_S))]  # a timed move in place still takes t
    fractions = Trapezoid(length, a, v, t).samples()
    # IK at every SET_POINT_EVERY-th sample (and the last); joint-linear in between, which stays on
    # the line to well under a micrometre at these spacings.
    knots = list(range(SET_POINT_EVERY - 1, len(fractions), SET_POINT_EVERY))
    if not knots or knots[-1] != len(fractions) - 1:
        knots.append(len(fractions) - 1)
    out: list[np.ndarray] = []
    q = q0
    prev_index = -1
    for index in knots:
        s = fractions[index]
        pos = p0.translation + (p1.translation - p0.translation) * s
        rot = p0.rotation @ pin.exp3(rel * s)
        q_next = ik(se3_to_pose(pin.SE3(rot, pos)), q)
        if q_next is None:
            raise MotionError(f"tool path leaves the reachable workspace at {100 * s:.0f} % of the move")
        if np.max(np.abs(q_next - q)) > 0.5:
            raise MotionError("tool path passes through a singularity (joint jump)")
        s_prev = fractions[prev_index] if prev_index >= 0 else 0.0
        for k in range(prev_index + 1, index + 1):
            w = 1.0 if s == s_prev else (fractions[k] - s_prev) / (s - s_prev)
            out.append(q + (q_next - q) * w)
        q = q_next
        prev_index = index
    return out


def interpolate_poses(p0: list[float], p1: list[float], alpha: float) -> list[float]:
    a = pose_to_se3(p0)
    b = pose_to_se3(p1)
    rel = pin.log3(a.rotation.T @ b.rotation)
    pos = a.translation + (b.translation - a.translation) * alpha
    return se3_to_pose(pin.SE3(a.rotation @ pin.exp3(rel * alpha), pos))
