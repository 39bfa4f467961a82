"""The cell's world in PyBullet (DIRECT, headless): table, obstacles, the incubator and its door, the
objects at their locations, and where each object stands."""

from __future__ import annotations

import contextlib
import math
import tempfile
import threading
from pathlib import Path

import numpy as np
import pinocchio as pin
import pybullet as pb

from labpour.core.containers import get_container
from labpour.gateway.cell.objects import (
    CHECKED_LINKS,
    UP,
    ActivePour,
    CellObject,
    GraspPlan,
    Location,
    load_cell_data,
)
from labpour.gateway.kinematics import UR5eKinematics
from labpour.gateway.robot import Robot


class CellWorld:
    """The static cell, its objects and where each stands (no robot coupling)."""

    def __init__(self, robot: Robot, *, seed: int = 0) -> None:
        self.robot = robot
        self.lock = threading.RLock()  # PyBullet and this model's kinematics are used from one thread at a time
        self.kin = UR5eKinematics(tcp_offset=robot.kin.tcp_offset, seed=seed)
        self.data = load_cell_data()
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        self.client = pb.connect(pb.DIRECT)
        # PyBullet reads the file once; the directory goes at once, so a killed process leaves nothing.
        with tempfile.TemporaryDirectory(prefix="labpour-urdf-") as urdf_dir:
            urdf_path = Path(urdf_dir) / "ur5e.urdf"
            urdf_path.write_text(robot.kin.urdf)
            self.robot_body = pb.loadURDF(str(urdf_path), useFixedBase=True, physicsClientId=self.client)
        self.link_index: dict[str, int] = {}
        self.arm_joints: list[int] = []
        for j in range(pb.getNumJoints(self.robot_body, physicsClientId=self.client)):
            info = pb.getJointInfo(self.robot_body, j, physicsClientId=self.client)
            self.link_index[info[12].decode()] = j
            if info[2] == pb.JOINT_REVOLUTE:
                self.arm_joints.append(j)
        self.checked_links = {self.link_index[n] for n in CHECKED_LINKS}
        robot_cfg = self.data["robot"]
        self.pre_grasp_m = float(robot_cfg["pre_grasp_distance_m"])
        self.lift_m = float(robot_cfg["lift_m"])
        self.locations: dict[str, Location] = {}
        for name, spec in self.data["locations"].items():
            pos = np.array(spec["position"], dtype=float)
            approach = np.array(spec.get("approach", [pos[0], pos[1], 0.0]), dtype=float)
            approach[2] = 0.0
            approach /= np.linalg.norm(approach)
            self.locations[name] = Location(name, pos, approach, bool(spec.get("fixed", False)), spec.get("inside"))
        self.obstacles: dict[str, int] = {}
        self._build_static()
        self._obstacle_names = {body: name for name, body in self.obstacles.items()}
        self.objects: dict[str, CellObject] = {}
        self.held: str | None = None
        self.held_offset: pin.SE3 | None = None  # object frame in the flange frame
        self.flange = self.kin.flange_se3(robot.q)
        self.held_constraint: int | None = None
        self.support_of_held: int | None = None
        self.pour: ActivePour | None = None
        self.ambient_received_ml = 0.0  # liquid moved outside pour jobs (a held open container tilted)
        self.ambient_spilled_ml = 0.0
        self.door_open = False
        self._grasp_cache: dict[tuple[str, str, bool], GraspPlan] = {}
        self.reset_objects()

    def _box(self, centre: list[float], size: list[float], yaw: float = 0.0, name: str = "") -> int:
        shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[s / 2 for s in size], physicsClientId=self.client)
        body = int(
            pb.createMultiBody(
                0, shape, basePosition=centre, baseOrientation=pb.getQuaternionFromEuler([0, 0, yaw]), physicsClientId=self.client
            )
        )
        if name:
            self.obstacles[name] = body
        return body

    def _build_static(self) -> None:
        self.table = self._box([0.0, 0.0, -0.01], [2.0, 2.0, 0.02], name="table")
        for name, spec in self.data["obstacles"].items():
            self._box(spec["centre"], spec["size"], float(spec.get("yaw", 0.0)), name)
        inc = self.data["incubator"]
        shelf_locs = [loc for loc in self.locations.values() if loc.inside == "incubator"]
        d = shelf_locs[0].approach
        yaw = math.atan2(d[1], d[0])
        side = np.array([-d[1], d[0], 0.0])
        front, depth, width, height = inc["front_distance_m"], inc["depth_m"], inc["width_m"], inc["height_m"]
        mid = d * (front + depth / 2)
        t = 0.01
        self._box(list(mid + side * (width / 2 + t / 2) + UP * height / 2), [depth, t, height], yaw, "incubator_wall_left")
        self._box(list(mid - side * (width / 2 + t / 2) + UP * height / 2), [depth, t, height], yaw, "incubator_wall_right")
        self._box(list(d * (front + depth + t / 2) + UP * height / 2), [t, width, height], yaw, "incubator_back")
        self._box(list(mid + UP * (height + t / 2)), [depth, width, t], yaw, "incubator_top")
        for loc in shelf_locs:
            if loc.position[2] > 0.0:
                self._box(
                    list(mid + UP * (loc.position[2] - inc["shelf_thickness_m"] / 2)),
                    [depth, width, inc["shelf_thickness_m"]],
                    yaw,
                    f"shelf_{loc.name}",
                )
        self.door_pose = (list(d * (front - t / 2) + UP * height / 2), pb.getQuaternionFromEuler([0, 0, yaw]))
        self.door = self._box(self.door_pose[0], [t, width, height], yaw, "incubator_door")
        jug = self.data["waste_jug"]
        pos = self.locations["waste"].position
        shape = pb.createCollisionShape(
            pb.GEOM_CYLINDER, radius=jug["radius_m"], height=jug["height_m"], physicsClientId=self.client
        )
        self.obstacles["waste_jug"] = pb.createMultiBody(
            0, shape, basePosition=[pos[0], pos[1], jug["height_m"] / 2], physicsClientId=self.client
        )

    def set_door(self, open_: bool) -> None:
        with self.lock:
            self._set_door(open_)

    def _set_door(self, open_: bool) -> None:
        self.door_open = open_
        position = [0.0, 0.0, -5.0] if open_ else self.door_pose[0]  # an open door swings out of the workspace
        pb.resetBasePositionAndOrientation(self.door, position, self.door_pose[1], physicsClientId=self.client)

    def reset_objects(self) -> None:
        if self.held_constraint is not None:
            pb.removeConstraint(self.held_constraint, physicsClientId=self.client)
        for obj in self.objects.values():
            if obj.body >= 0:
                pb.removeBody(obj.body, physicsClientId=self.client)
        self.objects = {}
        self.held = None
        self.held_offset = None
        self.held_constraint = None
        self.pour = None
        self.set_door(False)
        for spec in self.data["objects"]:
            container = get_container(spec["container"])
            obj = CellObject(
                spec["name"],
                spec["container"],
                container,
                spec["location"],
                float(spec.get("liquid_ml", 0.0)),
                spec.get("liquid", ""),
                confluence=spec.get("confluence"),
            )
            verts, _ = container.outer_mesh()
            shape = pb.createCollisionShape(pb.GEOM_MESH, vertices=verts.tolist(), physicsClientId=self.client)
            obj.body = pb.createMultiBody(0.3, shape, physicsClientId=self.client)
            self.objects[obj.name] = obj
            self.place_object_at(obj, spec["location"])
        jug = self.data["waste_jug"]
        self.objects["waste"] = CellObject("waste", "waste_jug", None, "waste", 0.0, "waste", capped=False)
        self.waste_capacity_ml = float(jug["capacity_ml"])
        self.waste_opening = (self.locations["waste"].position + UP * jug["height_m"], float(jug["funnel_radius_m"]))

    def container_origin_lift(self, obj: CellObject) -> float:
        assert obj.container is not None
        verts, _ = obj.container.outer_mesh()
        return -float(verts[:, 2].min())

    def object_pose(self, obj: CellObject) -> pin.SE3:
        """Container frame in the base frame."""
        if obj.location == "gripper" and self.held_offset is not None:
            return self.flange * self.held_offset
        loc = self.locations[obj.location]
        return self.upright_pose(obj, loc)

    def upright_pose(self, obj: CellObject, loc: Location) -> pin.SE3:
        y = loc.approach
        x = np.cross(y, UP)
        rot = np.column_stack([x, y, UP])
        return pin.SE3(rot, loc.position + UP * self.container_origin_lift(obj))

    def location_occupant(self, location: str) -> str | None:
        for obj in self.objects.values():
            if obj.location == location and obj.name != "waste":
                return obj.name
        return None

    def place_object_at(self, obj: CellObject, location: str) -> None:
        obj.location = location
        pose = self.upright_pose(obj, self.locations[location])
        quat = pin.Quaternion(pose.rotation)
        pb.resetBasePositionAndOrientation(
            obj.body, list(pose.translation), [quat.x, quat.y, quat.z, quat.w], physicsClientId=self.client
        )

    def close(self) -> None:
        with contextlib.suppress(pb.error):
            pb.disconnect(physicsClientId=self.client)
