"""The image resampled along a container's projected inner wall: one row per height, near and far wall.

For height ``z_k`` (``ROWS`` heights from the container's inner bottom to its fill line) the inner
cross-section (``Container.inner_stations``) is sampled at ``COLUMNS`` angles on the far wall, the side
facing away from the camera. Each point is projected with the camera pose and intrinsics and the image
is read there (bilinear, after a blur matched to the sample spacing, so a far vessel and a near one give
the same statistics), and so is the SDE's liquid probability. The camera looks down into the container,
so the line of sight to a far-wall point below the liquid line crosses the liquid's surface on its way
(the pixel shows liquid, refracted), and to one above it stays in air: the level is the row where the
strip changes, the liquid line on the far wall that one reads on a glass. (The near wall is no help: its
line of sight meets the surface behind the wall up to D·tan(elevation) above the level, D the depth of
the container along the view, so its change lies above the level by an amount that varies with the view.)

The strip is what :class:`labpour.vision.level.model.LevelNet` reads; it depends only on the image, the
catalogue geometry and the camera, so a container the model has not seen still gives a sensible strip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from labpour.core.containers import Container
from labpour.render.camera import CameraPose, Intrinsics

ROWS = 128
COLUMNS = 24
HALF_SPAN_RAD = math.radians(70.0)  # of the wall seen on either side of the line towards the camera
CHANNELS = 5  # far-wall RGB, inside-the-image flag, the SDE's liquid probability
MAX_BLUR_SIGMA_PX = 4.0


@dataclass(frozen=True)
class Strip:
    values: np.ndarray  # CHANNELS × ROWS × COLUMNS float32, colour channels standardised per sample
    heights_m: np.ndarray  # ROWS, the height of each row in the container frame
    row_spacing_px: float  # median image distance between neighbouring rows on the near wall
    visible_fraction: float  # of the sample points that fall inside the image


def row_heights(container: Container) -> np.ndarray:
    """Heights (m, container frame) of the strip's rows: centres of ROWS equal bins, bottom to fill line."""
    bottom = float(container.inner_stations.z_bottom)
    top = float(container.fill_line_height_m)
    heights: np.ndarray = bottom + (np.arange(ROWS) + 0.5) / ROWS * (top - bottom)
    return heights


def height_to_row(container: Container, height_m: float | np.ndarray) -> float | np.ndarray:
    """Continuous row coordinate (0 = centre of the first row) of a height."""
    bottom = float(container.inner_stations.z_bottom)
    top = float(container.fill_line_height_m)
    row: float | np.ndarray = (np.asarray(height_m) - bottom) / (top - bottom) * ROWS - 0.5
    return row


def row_to_height(container: Container, row: float | np.ndarray) -> float | np.ndarray:
    bottom = float(container.inner_stations.z_bottom)
    top = float(container.fill_line_height_m)
    height: float | np.ndarray = bottom + (np.asarray(row) + 0.5) / ROWS * (top - bottom)
    return height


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
    radius: np.ndarray = 0.5 * (lo + hi)
    return radius


def far_wall_points(container: Container, pose: CameraPose, heights_m: np.ndarray) -> np.ndarray:
    """Points of the inner wall facing away from the camera, len(heights) × COLUMNS × 3 in the container frame."""
    cx, a, b, r = container.inner_stations.at(heights_m)
    camera = pose.position_m
    away = np.arctan2(-camera[1], cx - camera[0])  # per row: the horizontal direction from the camera, past the axis
    angle = away[:, None] + np.linspace(-HALF_SPAN_RAD, HALF_SPAN_RAD, COLUMNS)[None, :]
    radius = _boundary_radius(angle, a[:, None], b[:, None], r[:, None])
    return np.stack(
        [cx[:, None] + radius * np.cos(angle), radius * np.sin(angle), np.broadcast_to(heights_m[:, None], angle.shape)], axis=-1
    )


def extract_strip(
    rgb: np.ndarray,
    container: Container,
    pose: CameraPose,
    intrinsics: Intrinsics,
    liquid_probability: np.ndarray,
    probability_intrinsics: Intrinsics,
) -> Strip:
    """The strip of ``rgb`` (H×W×3 uint8, taken with ``intrinsics``) for ``container`` seen from ``pose``.

    ``liquid_probability`` is the SDE's liquid map of the same view, warped to ``probability_intrinsics``
    (:meth:`labpour.vision.inference.VolumeEstimator.segment`): it is read at the same wall points.
    """
    heights = row_heights(container)
    far = far_wall_points(container, pose, heights)
    uv, z = pose.project(far.reshape(-1, 3), intrinsics)
    grid = uv.reshape(ROWS, COLUMNS, 2)
    spacing_rows = np.nanmedian(np.linalg.norm(np.diff(grid, axis=0), axis=-1))
    spacing_cols = np.nanmedian(np.linalg.norm(np.diff(grid, axis=1), axis=-1))
    spacing = float(np.nan_to_num(min(spacing_rows, spacing_cols), nan=1.0))
    sigma = min(MAX_BLUR_SIGMA_PX, 0.5 * spacing)
    # A 3×3 median first: a path-traced (or a noisy sensor's) image has isolated bright and dark pixels that a
    # blur would smear into the rows.
    image = np.asarray(cv2.medianBlur(np.ascontiguousarray(rgb), 3), dtype=np.float32) / 255.0
    if sigma > 0.5:
        image = np.asarray(cv2.GaussianBlur(image, (0, 0), sigmaX=sigma, sigmaY=sigma), dtype=np.float32)
    height, width = rgb.shape[:2]
    uv = np.nan_to_num(uv, nan=-1e4)
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= width) & (uv[:, 1] >= 0) & (uv[:, 1] <= height)
    inside = inside.reshape(ROWS, COLUMNS)
    # cv2.remap samples at pixel centres; our continuous coordinates put pixel i's centre at i + 0.5.
    map_x = (uv[:, 0] - 0.5).astype(np.float32).reshape(ROWS, COLUMNS)
    map_y = (uv[:, 1] - 0.5).astype(np.float32).reshape(ROWS, COLUMNS)
    colour = cv2.remap(image, map_x, map_y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    colour[~inside] = 0.0
    colour = colour.transpose(2, 0, 1)
    if inside.any():
        mean, std = colour[:, inside].mean(), colour[:, inside].std() + 1e-3
        colour[:, inside] = (colour[:, inside] - mean) / std
    puv, _ = pose.project(far.reshape(-1, 3), probability_intrinsics)
    puv = np.nan_to_num(puv, nan=-1e4).astype(np.float32) - 0.5
    probability = cv2.remap(
        liquid_probability.astype(np.float32),
        puv[:, 0].reshape(ROWS, COLUMNS),
        puv[:, 1].reshape(ROWS, COLUMNS),
        interpolation=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0.0,
    )
    values = np.concatenate([colour, inside[None].astype(np.float32), probability[None]], axis=0)
    return Strip(
        values=values.astype(np.float32), heights_m=heights, row_spacing_px=spacing, visible_fraction=float(inside.mean())
    )
