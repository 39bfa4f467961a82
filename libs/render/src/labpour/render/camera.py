"""The camera model: the RealSense D415 colour sensor as the robot cell uses it (640×480)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from labpour.core.transforms import rigid_transform_problem


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels for an image of ``width`` × ``height``."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def scaled(self, width: int, height: int) -> Intrinsics:
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, width, height)

    @property
    def horizontal_fov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.width / (2.0 * self.fx)))

    def ray_norms(self) -> np.ndarray:
        """Length of the ray direction with unit z for every pixel centre: range = z × norm."""
        u = (np.arange(self.width) + 0.5 - self.width / 2.0) / self.fx
        v = (np.arange(self.height) + 0.5 - self.height / 2.0) / self.fy
        return np.sqrt(1.0 + u[None, :] ** 2 + v[:, None] ** 2).astype(np.float32)


def _d415_640x480() -> Intrinsics:
    # Published D415 colour intrinsics at 1280×720; the 640×480 mode is the central 960×720
    # (4:3) crop scaled by 2/3.
    fx, fy, cx, cy = 912.3776, 911.2468, 637.6239, 359.3947
    s = 2.0 / 3.0
    return Intrinsics(fx * s, fy * s, (cx - 160.0) * s, cy * s, 640, 480)


D415_INTRINSICS_640x480 = _d415_640x480()


# Mitsuba's camera looks along +z with +x to the image's left and +y up; OpenCV's (and a calibration's)
# has +x right and +y down. The two differ by a half turn about the optical axis.
_MITSUBA_TO_OPENCV = np.diag([-1.0, -1.0, 1.0, 1.0])


@dataclass(frozen=True)
class CameraPose:
    """Where the camera is, as the 4×4 rigid transform from camera to container coordinates.

    The camera frame is OpenCV's (x right, y down, z along the optical axis); the container frame is
    the catalogue's (``labpour.core.containers``: z up along the container's axis). A point ``p_cam``
    seen by the camera is at ``camera_to_container @ [p_cam, 1]`` in the container.
    """

    camera_to_container: np.ndarray

    def __post_init__(self) -> None:
        problem = rigid_transform_problem(self.camera_to_container)
        if problem:
            raise ValueError(problem)

    @staticmethod
    def from_mitsuba(camera_to_world: np.ndarray, container_to_world: np.ndarray) -> CameraPose:
        world_to_container = np.linalg.inv(np.asarray(container_to_world, dtype=np.float64))
        return CameraPose(world_to_container @ np.asarray(camera_to_world, dtype=np.float64) @ _MITSUBA_TO_OPENCV)

    @property
    def container_to_camera(self) -> np.ndarray:
        rotation, translation = self.camera_to_container[:3, :3], self.camera_to_container[:3, 3]
        inverse = np.eye(4)
        inverse[:3, :3] = rotation.T
        inverse[:3, 3] = -rotation.T @ translation
        return inverse

    @property
    def position_m(self) -> np.ndarray:
        """The camera's centre in the container frame."""
        return self.camera_to_container[:3, 3].copy()

    def elevation_deg(self, target: np.ndarray) -> float:
        """Angle of the line from ``target`` (container frame) to the camera above the container's horizontal plane."""
        ray = self.position_m - np.asarray(target, dtype=np.float64)
        return math.degrees(math.atan2(ray[2], math.hypot(ray[0], ray[1])))

    def project(self, points: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N×2, continuous: pixel i spans [i, i+1)) and z-depths (N) of container-frame points."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        to_camera = self.container_to_camera
        cam = points @ to_camera[:3, :3].T + to_camera[:3, 3]
        z = cam[:, 2]
        safe = np.where(z > 1e-9, z, np.nan)
        uv = np.stack([intrinsics.fx * cam[:, 0] / safe + intrinsics.cx, intrinsics.fy * cam[:, 1] / safe + intrinsics.cy], 1)
        return uv, z

    def to_list(self) -> list[list[float]]:
        return [[float(v) for v in row] for row in self.camera_to_container]
