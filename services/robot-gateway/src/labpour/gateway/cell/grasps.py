"""Grasps: where the tool takes a container, and collision-free joint plans to pick or place it at a location."""

from __future__ import annotations

import math
import zlib

import numpy as np
import pinocchio as pin

from labpour.core.containers import get_container
from labpour.gateway.cell.collisions import CellCollisions
from labpour.gateway.cell.objects import (
    R_TOOL_CONTAINER,
    UP,
    CellError,
    CellObject,
    GraspPlan,
)
from labpour.gateway.kinematics import se3_to_pose


class CellGrasps(CellCollisions):
    """Grasp poses and collision-free grasp plans."""

    def grasp_tcp(self, obj: CellObject, container_pose: pin.SE3) -> pin.SE3:
        assert obj.container is not None
        grasp = self.grasp_point(obj.container_name)
        rot_tool = container_pose.rotation @ R_TOOL_CONTAINER.T
        return pin.SE3(rot_tool, container_pose.act(grasp))

    def grasp_point(self, container: str) -> np.ndarray:
        override = self.data.get("grasp_points", {}).get(container)
        return np.array(override, dtype=float) if override else get_container(container).default_grasp_point

    def grasp_poses(self, obj: CellObject, location: str) -> dict[str, list[float]]:
        """TCP poses for picking/placing ``obj`` at ``location``: pre, grasp, lifted, retreat."""
        loc = self.locations[location]
        grasp = self.grasp_tcp(obj, self.upright_pose(obj, loc))
        d = loc.approach
        lifted = pin.SE3(grasp.rotation, grasp.translation + UP * self.lift_m)
        pre = pin.SE3(grasp.rotation, grasp.translation - d * self.pre_grasp_m + UP * self.lift_m)
        pre_low = pin.SE3(grasp.rotation, grasp.translation - d * self.pre_grasp_m)
        # Inside the incubator the arm enters and leaves straight through the door ("in front of the incubator").
        back = self.pre_grasp_m + (0.10 if loc.inside else 0.0)
        far = pin.SE3(grasp.rotation, grasp.translation - d * back + UP * self.lift_m)
        return {
            "grasp": se3_to_pose(grasp),
            "lifted": se3_to_pose(lifted),
            "pre": se3_to_pose(pre),
            "pre_low": se3_to_pose(pre_low),
            "far": se3_to_pose(far),
        }

    def reference_q(self, position: np.ndarray) -> np.ndarray:
        """An elbow-up arm configuration facing ``position`` (the seed grasps are solved near)."""
        pan = math.atan2(position[1], position[0]) + math.pi
        pan = (pan + math.pi) % (2 * math.pi) - math.pi
        return np.array([pan, -1.9, 1.9, -1.5707963, -1.5707963, 0.0])

    def plan_grasp(self, obj: CellObject, location: str) -> GraspPlan:
        """Joint configurations for pre, pre_low, grasp and lifted at ``location``, collision-free.

        Tries the IK solutions of the grasp pose nearest an elbow-up reference first, and keeps the
        first from which every other pose solves nearby without a collision. Raises CellError.
        """
        with self.lock:
            return self._plan_grasp(obj, location)

    def _plan_grasp(self, obj: CellObject, location: str) -> GraspPlan:
        key = (obj.container_name, location, self.door_open)
        if key in self._grasp_cache:
            return self._grasp_cache[key]
        poses = self.grasp_poses(obj, location)
        ref = self.reference_q(np.array(poses["grasp"][:3]))
        candidates: list[np.ndarray] = []
        # The IK starts are drawn from the key, not from the cell's generator: a grasp is the same whatever the
        # twin's seed and whatever was planned before (from the cell's generator, seed 1's history left the
        # decapper with an elbow-down grasp, from which the pour's approach swept the upper arm through the table).
        starts = np.random.default_rng(zlib.crc32(repr(key).encode()))
        seeds = [ref] + [ref + starts.normal(0, 0.6, 6) for _ in range(24)]
        seeds += [starts.uniform(-math.pi, math.pi, 6) for _ in range(24)]
        for seed in seeds:
            res = self.kin.inverse(poses["grasp"], seed, seeds=0, max_iter=60)
            if res.q is not None and all(np.abs(res.q - c).max() > 1e-3 for c in candidates):
                candidates.append(res.q)
        candidates.sort(key=lambda q: float(np.linalg.norm(q - ref)))
        held_before = self.held
        self.held = None  # the object is not yet in the gripper while approaching
        reason = "no inverse kinematics solution"
        try:
            for q_grasp in candidates:
                plan = {"grasp": q_grasp}
                ok = True
                for name in ("pre_low", "pre", "lifted", "far"):
                    res = self.kin.inverse(poses[name], q_grasp, seeds=0, max_iter=60)
                    if res.q is None or np.abs(res.q - q_grasp).max() > 1.0:
                        ok, reason = False, f"{name} pose not reachable from the grasp configuration"
                        break
                    plan[name] = res.q
                if not ok:
                    continue
                for name, q in plan.items():
                    why = self._collision_reason(q)
                    if why:
                        ok, reason = False, f"{name}: {why}"
                        break
                if ok:
                    self._grasp_cache[key] = plan
                    return plan
        finally:
            self.held = held_before
            self.set_arm(self.robot.q)
            self._sync_held()
        raise CellError(f"cannot reach {location} for {obj.container_name}: {reason}", "body.job", 422)

    @staticmethod
    def _quat(rot: np.ndarray) -> tuple[float, float, float, float]:
        q = pin.Quaternion(rot)
        return (q.x, q.y, q.z, q.w)
