"""The image resampled along a container's projected inner wall: one row per height, near and far wall.

For height ``z_k`` (``ROWS`` heights from the container's inner bottom to its fill line) the inner
cross-section (``Container.inner_stations``) is sampled at ``COLUMNS`` angles facing the camera (the
near wall, seen through the wall itself) and at as many facing away (the far wall, seen across the
container). Each point is projected with the camera pose and intrinsics and the image is read there
(bilinear, after a blur matched to the sample spacing, so a far vessel and a near one give the same
statistics). Below the liquid line the near wall shows the liquid behind it and the far wall is seen
through the liquid's surface; above it both are seen through air: the level is where the rows change.

The strip is what :class:`labpour.vision.level.model.LevelNet` reads; it depends only on the image, the
catalogue geometry and the camera, so a container the model has not seen still gives a sensible strip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from labpour.render.camera import CameraPose, Intrinsics

ROWS = 128
COLUMNS = 24
HALF_SPAN_RAD = math.radians(70.0)  # of the wall seen on either side of the line towards the camera
CHANNELS = 7  # near-wall RGB, far-wall RGB, inside-the-image flag
MAX_BLUR_SIGMA_PX = 4.0


@dataclass(frozen=True)
class Strip:
    values: np.ndarray  # CHANNELS × ROWS × COLUMNS float32, colour channels standardised per sample
    heights_m: np.ndarray  # ROWS, the height of each row in the container frame
    row_spacing_px: float  # median image distance between neighbouring rows on the near wall
    visible_fraction: float  # of the sample points that fall inside the image


def row_heights(container: object) -> np.ndarray:
    """Heights (m, container frame) of the strip's rows: centres of ROWS equal bins, bottom to fill line."""
    bottom = float(container.inner_stations.z_bottom)  # type: ignore[attr-defined]
    top = float(container.fill_line_height_m)  # type: ignore[attr-defined]
    return bottom + (np.arange(ROWS) + 0.5) / ROWS * (top - bottom)


def height_to_row(container: object, height_m: float | np.ndarray) -> float | np.ndarray:
    """Continuous row coordinate (0 = centre of the first row) of a height."""
    bottom = float(container.inner_stations.z_bottom)  # type: ignore[attr-defined]
    top = float(container.fill_line_height_m)  # type: ignore[attr-defined]
    return (np.asarray(height_m) - bottom) / (top - bottom) * ROWS - 0.5


def row_to_height(container: object, row: float | np.ndarray) -> float | np.ndarray:
    bottom = float(container.inner_stations.z_bottom)  # type: ignore[attr-defined]
    top = float(container.fill_line_height_m)  # type: ignore[attr-defined]
    return bottom + (np.asarray(row) + 0.5) / ROWS * (top - bottom)


def _boundary_radius(angle: np.ndarray, a: np.ndarray, b: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Distance from a rounded rectangle's centre to its boundary along ``angle`` (convex: bisection on its SDF)."""
    c, s = np.abs(np.cos(angle)), np.abs(np.sin(angle))
    lo = np.zeros_like(angle)
    hi = np.hypot(a, b) + 1e-6
    for _ in range(32):
        mid = 0.5 * (lo + hi)
        qx, qy = mid * c - (a - r), mid * s - (b - r)
        outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0)) + np.minimum(np.maximum(qx, qy), 0.0) - r > 0
        hi = np.where(outside, mid, hi)
        lo = np.where(outside, lo, mid)
    return 0.5 * (lo + hi)


def wall_points(container: object, pose: CameraPose, heights_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Near-wall and far-wall points, each len(heights) × COLUMNS × 3 in the container frame."""
    cx, a, b, r = container.inner_stations.at(heights_m)  # type: ignore[attr-defined]
    camera = pose.position_m
    towards = np.arctan2(camera[1] - 0.0, camera[0] - cx)  # per row: the horizontal direction to the camera
    offsets = np.linspace(-HALF_SPAN_RAD, HALF_SPAN_RAD, COLUMNS)
    out = []
    for side in (0.0, math.pi):
        angle = towards[:, None] + side + offsets[None, :]
        radius = _boundary_radius(angle, a[:, None], b[:, None], r[:, None])
        points = np.stack([cx[:, None] + radius * np.cos(angle), radius * np.sin(angle),
                           np.broadcast_to(heights_m[:, None], angle.shape)], axis=-1)
        out.append(points)
    return out[0], out[1]


def extract_strip(rgb: np.ndarray, container: object, pose: CameraPose, intrinsics: Intrinsics) -> Strip:
    """The strip of ``rgb`` (H×W×3 uint8, taken with ``intrinsics``) for ``container`` seen from ``pose``."""
    heights = row_heights(container)
    near, far = wall_points(container, pose, heights)
    uv_near, z_near = pose.project(near.reshape(-1, 3), intrinsics)
    uv_far, z_far = pose.project(far.reshape(-1, 3), intrinsics)
    uv_near = uv_near.reshape(ROWS, COLUMNS, 2)
    spacing_rows = np.nanmedian(np.linalg.norm(np.diff(uv_near, axis=0), axis=-1))
    spacing_cols = np.nanmedian(np.linalg.norm(np.diff(uv_near, axis=1), axis=-1))
    spacing = float(np.nan_to_num(min(spacing_rows, spacing_cols), nan=1.0))
    sigma = min(MAX_BLUR_SIGMA_PX, 0.5 * spacing)
    image = rgb.astype(np.float32) / 255.0
    if sigma > 0.5:
        image = cv2.GaussianBlur(image, (0, 0), sigmaX=sigma, sigmaY=sigma)
    height, width = rgb.shape[:2]
    channels = []
    inside_all = []
    for uv, z in ((uv_near.reshape(-1, 2), z_near), (uv_far, z_far)):
        uv = np.nan_to_num(uv, nan=-1e4)
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= width) & (uv[:, 1] >= 0) & (uv[:, 1] <= height)
        # cv2.remap samples at pixel centres; our continuous coordinates put pixel i's centre at i + 0.5.
        map_x = (uv[:, 0] - 0.5).astype(np.float32).reshape(ROWS, COLUMNS)
        map_y = (uv[:, 1] - 0.5).astype(np.float32).reshape(ROWS, COLUMNS)
        sampled = cv2.remap(image, map_x, map_y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        inside = inside.reshape(ROWS, COLUMNS)
        sampled[~inside] = 0.0
        channels.append(sampled.transpose(2, 0, 1))
        inside_all.append(inside)
    values = np.concatenate(channels + [inside_all[0][None].astype(np.float32)], axis=0)
    visible = np.concatenate([m.ravel() for m in inside_all])
    for group in (slice(0, 3), slice(3, 6)):
        block = values[group]
        keep = inside_all[0 if group.start == 0 else 1]
        if keep.any():
            mean = block[:, keep].mean()
            std = block[:, keep].std() + 1e-3
            block[:, keep] = (block[:, keep] - mean) / std
    return Strip(values=values.astype(np.float32), heights_m=heights, row_spacing_px=spacing,
                 visible_fraction=float(visible.mean()))
