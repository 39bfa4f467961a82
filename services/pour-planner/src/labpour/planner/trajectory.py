"""Pouring about the liquid exit point: the centre-of-rotation formulas and the time-parametrised tool path.

Pouring plane coordinates are ``(u, w)``: ``u`` horizontal towards the pour direction, ``w`` up. The liquid
exit point (the lip the liquid leaves over) is the centre of rotation (CoR); the tool centre point (TCP)
starts at distance ``l`` from it, at the angle ``alpha_start`` below the CoR's horizontal, on the side away
from the pour. Rotating the container by θ tips its opening towards +u while the exit point stays put.

The paper writes the motion with x pointing away from the pour (x = -u) and y up, in two branches:

- θ ≤ α_start:  x = x_s - l cos α + l cos(α - θ),   y = y_s + l sin α - l sin(α - θ)
- θ > α_start:  x = x_s - l cos α + l cos(θ - α),   y = y_s + l sin α + l sin(θ - α)

``paper_tcp_offset`` implements these literally; ``tcp_offset`` is the same motion written as a rotation
about the exit point, used everywhere else. The tests check that both agree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from labpour.core.contracts.planner import UR_CONTROLLER_RATE_HZ as CONTROLLER_RATE_HZ
from labpour.core.contracts.planner import PourProfile

FloatArray = NDArray[np.float64]
__all__ = ["CONTROLLER_RATE_HZ", "PourProfile"]  # re-exported: the planner's modules import them from here


@dataclass(frozen=True)
class GripGeometry:
    """Where the gripper holds a container relative to its liquid exit point, in the pouring plane."""

    lever_m: float  # l = |TCP_start - CoR|
    alpha_start_rad: float  # angle between the TCP→CoR line and the horizontal at the start

    @property
    def cor_from_tcp(self) -> FloatArray:
        """Exit point minus TCP at the start, (u, w) in metres."""
        return np.array([self.lever_m * math.cos(self.alpha_start_rad), self.lever_m * math.sin(self.alpha_start_rad)])


def paper_tcp_offset(theta: FloatArray | float, lever_m: float, alpha_start_rad: float) -> FloatArray:
    """TCP displacement from its start in the paper's frame (x away from the pour, y up), both branches.

    Returns an array of shape (..., 2)."""
    th = np.asarray(theta, dtype=np.float64)
    lc, ls = lever_m * math.cos(alpha_start_rad), lever_m * math.sin(alpha_start_rad)
    small = th <= alpha_start_rad
    dx = np.where(small, -lc + lever_m * np.cos(alpha_start_rad - th), -lc + lever_m * np.cos(th - alpha_start_rad))
    dy = np.where(small, ls - lever_m * np.sin(alpha_start_rad - th), ls + lever_m * np.sin(th - alpha_start_rad))
    return np.stack([dx, dy], axis=-1)


def tcp_offset(theta: FloatArray | float, grip: GripGeometry) -> FloatArray:
    """TCP displacement from its start in the pouring plane (u, w) after rotating by θ about the exit point."""
    th = np.asarray(theta, dtype=np.float64)
    cor = grip.cor_from_tcp
    start = -cor  # TCP relative to the CoR
    c, s = np.cos(th), np.sin(th)
    # Rotating the container's opening towards +u is a clockwise turn seen with u right and w up.
    u = c * start[0] + s * start[1]
    w = -s * start[0] + c * start[1]
    return np.stack([u + cor[0], w + cor[1]], axis=-1)


@dataclass(frozen=True)
class BasePath:
    """A pour in the robot's base frame."""

    t_s: FloatArray  # (n,)
    angle_rad: FloatArray  # (n,)
    tcp_poses: FloatArray  # (n, 6) x y z rx ry rz
    exit_point: FloatArray  # (3,)
    rotation_axis: FloatArray  # (3,)


def pouring_frame(pour_direction_base: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Unit vectors (u, w, axis) in the base frame; the base z axis is up."""
    d = np.asarray(pour_direction_base, dtype=np.float64)
    u = np.array([d[0], d[1], 0.0])
    norm = np.linalg.norm(u)
    if norm < 1e-9:
        raise ValueError("pour direction must have a horizontal component")
    u /= norm
    w = np.array([0.0, 0.0, 1.0])
    axis = np.cross(w, u)  # right-handed rotation about this axis tips +w towards +u
    return u, w, axis


def exit_point_in_base(start_tcp_pose: FloatArray, grip: GripGeometry, pour_direction_base: FloatArray) -> FloatArray:
    u, w, _ = pouring_frame(pour_direction_base)
    cor = grip.cor_from_tcp
    return np.asarray(np.asarray(start_tcp_pose[:3], dtype=np.float64) + cor[0] * u + cor[1] * w)


def rotvecs_of_quaternions(quaternions: FloatArray) -> FloatArray:
    """(n, 3) rotation vectors of (n, 4) unit quaternions (x y z w), as ``Rotation.as_rotvec`` writes them: the
    quaternion with w ≥ 0, the angle 2 atan2(|xyz|, w) in [0, π], and angle / sin(angle / 2) times xyz, its series
    2 + angle² / 12 + 7 angle⁴ / 2880 below 1e-3."""
    xyz, w = quaternions[:, :3], quaternions[:, 3]
    angle = 2.0 * np.arctan2(np.sqrt(np.einsum("ij,ij->i", xyz, xyz)), np.abs(w))
    square = angle * angle
    series = 2.0 + square / 12.0 + 7.0 * square * square / 2880.0
    scale = np.where(angle <= 1e-3, series, angle / np.sin(np.maximum(angle, 1e-3) / 2.0))
    return np.asarray(np.where(w < 0.0, -scale, scale)[:, None] * xyz)


@dataclass(frozen=True)
class PourFrame:
    """What a pour's tool path takes from its start pose, grip and pour direction alone: the exit point, the
    rotation axis, and the tool's position and orientation as functions of the turn θ. The planner keeps one per
    container and start pose (``PourFrame.of``): a plan only adds the angles over time.

    Turning by θ about the unit axis k through the exit point, the arm v (the tool centre point from the exit
    point) becomes v cos θ + (k × v) sin θ + k (k · v)(1 - cos θ) (Rodrigues), so the position is
    (1, cos θ, sin θ) times ``position_rows``; the orientation is the quaternion product of the turn
    (k sin θ/2, cos θ/2) and the start's (q, w): (q cos θ/2 + (w k + k × q) sin θ/2, w cos θ/2 - (k · q) sin θ/2),
    (cos θ/2, sin θ/2) times ``quaternion_rows``. For the few dozen angles of a plan these take a fraction of what
    scipy's ``Rotation`` took to set up; ``tests/test_trajectory.py`` holds them to it."""

    start_tcp_pose: FloatArray  # (6,)
    exit_point: FloatArray  # (3,)
    rotation_axis: FloatArray  # (3,) unit
    position_rows: FloatArray  # (3, 3): exit point + k (k · v), v - k (k · v), k × v
    quaternion_rows: FloatArray  # (2, 4) x y z w: the start's quaternion, and (w k + k × q, -k · q)

    @classmethod
    def of(cls, start_tcp_pose: FloatArray, grip: GripGeometry, pour_direction_base: FloatArray) -> PourFrame:
        pose = np.asarray(start_tcp_pose, dtype=np.float64)
        _, _, k = pouring_frame(pour_direction_base)
        exit_point = exit_point_in_base(pose, grip, pour_direction_base)
        arm = pose[:3] - exit_point
        along = k * float(k @ arm)
        start = Rotation.from_rotvec(pose[3:6]).as_quat()  # x y z w
        q, w = start[:3], float(start[3])
        return cls(
            pose,
            exit_point,
            k,
            np.array([exit_point + along, arm - along, np.cross(k, arm)]),
            np.array([start, [*(w * k + np.cross(k, q)), -float(k @ q)]]),
        )

    def path(self, profile: PourProfile, times: FloatArray) -> BasePath:
        """Tool poses at ``times``: the start pose rotated by θ(t) about the exit point's horizontal axis."""
        theta = profile.angle(times)
        positions = np.column_stack([np.ones(len(theta)), np.cos(theta), np.sin(theta)]) @ self.position_rows
        quaternions = np.column_stack([np.cos(theta / 2.0), np.sin(theta / 2.0)]) @ self.quaternion_rows
        orientations = rotvecs_of_quaternions(quaternions)
        return BasePath(
            np.asarray(times, dtype=np.float64), theta, np.hstack([positions, orientations]), self.exit_point, self.rotation_axis
        )


def base_path(
    start_tcp_pose: FloatArray,
    grip: GripGeometry,
    profile: PourProfile,
    times: FloatArray,
    pour_direction_base: FloatArray = np.array([1.0, 0.0, 0.0]),
) -> BasePath:
    """Tool poses at ``times``: the start pose rotated by θ(t) about the exit point's horizontal axis."""
    return PourFrame.of(start_tcp_pose, grip, pour_direction_base).path(profile, times)


def exit_point_drift(path: BasePath, start_tcp_pose: FloatArray) -> FloatArray:
    """Distance of the exit point, carried rigidly with the tool, from where it started (metres, per sample)."""
    pose = np.asarray(start_tcp_pose, dtype=np.float64)
    r0 = Rotation.from_rotvec(pose[3:6])
    local = r0.inv().apply(path.exit_point - pose[:3])  # the exit point in the tool frame
    carried = path.tcp_poses[:, :3] + Rotation.from_rotvec(path.tcp_poses[:, 3:6]).apply(local)
    return np.asarray(np.linalg.norm(carried - path.exit_point, axis=1))


def wrist_only_path(
    start_tcp_pose: FloatArray,
    profile: PourProfile,
    times: FloatArray,
    pour_direction_base: FloatArray = np.array([1.0, 0.0, 0.0]),
) -> BasePath:
    """The naive pour for comparison: the tool turns about its own TCP, which stays fixed."""
    pose = np.asarray(start_tcp_pose, dtype=np.float64)
    _, _, axis = pouring_frame(pour_direction_base)
    theta = profile.angle(times)
    turns = Rotation.from_rotvec(theta[:, None] * axis[None, :])
    orientations = (turns * Rotation.from_rotvec(pose[3:6])).as_rotvec()
    positions = np.repeat(pose[None, :3], len(times), axis=0)
    return BasePath(np.asarray(times, dtype=np.float64), theta, np.hstack([positions, orientations]), pose[:3].copy(), axis)


def urscript_program(path: BasePath, name: str = "labpour_pour", acceleration: float = 1.2) -> str:
    """A URScript program that moves through the waypoints, each segment timed (movel t=) at constant ω."""
    lines = [
        f"def {name}():",
        "  # Rotation about the liquid exit point; generated by the LabPour pour planner.",
        '  textmsg("labpour: pour start")',
    ]
    poses, times = path.tcp_poses, path.t_s
    # one %-format per line (the same text as an f-string per value, at a fraction of the cost)
    pose = "p[%.6f, %.6f, %.6f, %.6f, %.6f, %.6f]"
    lines.append(f"  movel({pose}, a={acceleration}, v=0.05)" % tuple(poses[0].tolist()))
    move = f"  movel({pose}, a={acceleration}, v=0.25, t=%.4f, r=0)"
    # np.allclose(poses[k], poses[k - 1], atol=1e-12) for every segment at once
    unmoved = np.all(np.abs(poses[1:] - poses[:-1]) <= 1e-12 + 1e-5 * np.abs(poses[:-1]), axis=1).tolist()
    rows, steps = poses.tolist(), np.diff(times).tolist()
    for k in range(1, len(times)):
        dt = steps[k - 1]
        if dt <= 0:
            continue
        if unmoved[k - 1]:
            lines.append(f"  sleep({dt:.4f})")
            continue
        lines.append(move % (*rows[k], dt))
    lines += ['  textmsg("labpour: pour done")', "end", f"{name}()", ""]
    return "\n".join(lines)
