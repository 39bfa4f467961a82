"""The level reader as served: image + named vessel + camera pose → fill height and volume (ONNX Runtime).

Before reading, the view is checked (each failure is a :class:`ViewProblem`, answered 422):

- the pose must put the whole vessel in front of the camera and inside the image;
- the camera must look at the wall from the side, not from straight above (``MAX_ELEVATION_DEG``):
  from above the liquid line and the floor project to the same pixels;
- the vessel projected from the catalogue must be where the image shows one: its outline on edges of
  the image (:func:`outline_contrast`, at least ``MIN_OUTLINE_CONTRAST``) or its silhouette overlapping
  the SDE's vessel mask (``silhouette_iou``, at least ``MIN_SILHOUETTE_IOU``). A wrong vessel name or
  a wrong pose fails both; each alone refuses a few right views (bench/results/vision_accuracy.md
  counts the refusals).

A reading outside the elevations the model was trained on, or whose distribution is spread over
many rows, is returned flagged ``low_confidence`` with the reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from labpour.render.camera import CameraPose, Intrinsics
from labpour.vision.inference import Segmentation, read_manifest
from labpour.vision.level import strips
from labpour.vision.level.reading import IntervalCalibration, read_rows, volume_and_interval

MAX_ELEVATION_DEG = 75.0
TRAINED_ELEVATION_DEG = (30.0, 70.0)
# Gradient on the projected outline over that in the bands just inside and outside it (chosen on held-out renders of
# right and wrong vessel names; CHANGELOG).
MIN_OUTLINE_CONTRAST = 1.2
MIN_SILHOUETTE_IOU = 0.5  # the SDE's vessel mask against the projected silhouette: at least this confirms the view
OUTLINE_BAND_PX = (3, 7)  # the comparison bands: from 3 to 7 px inside and outside the outline
MIN_IN_VIEW_FRACTION = 0.97
SILHOUETTE_RINGS = 24
SILHOUETTE_ANGLES = 48


class ViewProblem(ValueError):
    """The view cannot be read: ``field`` names the request field at fault, ``kind`` the problem type."""

    def __init__(self, message: str, *, field: str, kind: str, **details: Any) -> None:
        super().__init__(message)
        self.field = field
        self.kind = kind
        self.details = details


@dataclass
class LevelEstimate:
    volume_ml: float
    interval_ml: tuple[float, float]
    fill_height_m: float
    elevation_deg: float
    low_confidence: bool
    warnings: list[str] = field(default_factory=list)
    empty_or_full: bool = False  # the wall shows no line: the interval spans the empty to the full vessel
    silhouette_iou: float | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)


def outer_rings(container: Any) -> np.ndarray:
    """Points on the container's outside, SILHOUETTE_RINGS heights × SILHOUETTE_ANGLES × 3 (container frame)."""
    st = container.outer_stations
    z = np.linspace(st.z_bottom, st.z_top, SILHOUETTE_RINGS)
    cx, a, b, r = st.at(z)
    angle = np.linspace(0.0, 2 * math.pi, SILHOUETTE_ANGLES, endpoint=False)
    radius = strips._boundary_radius(angle[None, :] + 0 * z[:, None], a[:, None], b[:, None], r[:, None])
    return np.stack(
        [cx[:, None] + radius * np.cos(angle), radius * np.sin(angle), np.broadcast_to(z[:, None], radius.shape)], axis=-1
    )


def silhouette(container: Any, pose: CameraPose, intrinsics: Intrinsics) -> tuple[np.ndarray, float]:
    """The projected outside of the container as a mask, and the share of its outline inside the image.

    Each slab between two neighbouring rings is convex, so its image is the convex hull of the two rings'.
    """
    rings = outer_rings(container)
    uv, z = pose.project(rings.reshape(-1, 3), intrinsics)
    if not (z > 1e-3).all():
        return np.zeros((intrinsics.height, intrinsics.width), bool), 0.0
    uv = uv.reshape(SILHOUETTE_RINGS, SILHOUETTE_ANGLES, 2)
    inside = (uv[..., 0] >= 0) & (uv[..., 0] <= intrinsics.width) & (uv[..., 1] >= 0) & (uv[..., 1] <= intrinsics.height)
    mask = np.zeros((intrinsics.height, intrinsics.width), np.uint8)
    for k in range(SILHOUETTE_RINGS - 1):
        slab = np.concatenate([uv[k], uv[k + 1]]) - 0.5
        hull = cv2.convexHull(np.round(slab * 16).astype(np.int32))
        cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool), float(inside.mean())


def outline_contrast(rgb: np.ndarray, mask: np.ndarray) -> float:
    """How strongly the image has an edge along the boundary of ``mask`` (H×W bool, the projected vessel):
    the mean gradient magnitude on the boundary over the mean in the bands just inside and outside it."""
    grey = cv2.cvtColor(cv2.medianBlur(np.ascontiguousarray(rgb), 3), cv2.COLOR_RGB2GRAY).astype(np.float32)
    grey = np.asarray(cv2.GaussianBlur(grey, (0, 0), 1.5), dtype=np.float32)
    magnitude = np.hypot(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1))
    m = mask.astype(np.uint8)

    def grown(px: int) -> np.ndarray:
        return cv2.dilate(m, np.ones((2 * px + 1, 2 * px + 1), np.uint8)).astype(bool)

    def shrunk(px: int) -> np.ndarray:
        return cv2.erode(m, np.ones((2 * px + 1, 2 * px + 1), np.uint8)).astype(bool)

    near, far = OUTLINE_BAND_PX
    boundary = grown(1) & ~shrunk(1)
    bands = (grown(far) & ~grown(near)) | (shrunk(near) & ~shrunk(far))
    if not boundary.any() or not bands.any():
        return 0.0
    return float(magnitude[boundary].mean() / (magnitude[bands].mean() + 1e-3))


class LevelEstimator:
    """Loads ``level.onnx`` and its calibration from the models folder's manifest; thread-safe (an ONNX Runtime
    session is)."""

    def __init__(self, models_dir: Path, threads: int = 2) -> None:
        import onnxruntime as ort

        manifest = read_manifest(models_dir)
        entry = manifest.get("level")
        if not entry:
            raise FileNotFoundError(f"no level model in {models_dir}/manifest.json")
        if entry["rows"] != strips.ROWS or entry["columns"] != strips.COLUMNS:
            raise ValueError(
                f"level model expects {entry['rows']}×{entry['columns']} strips, the code makes {strips.ROWS}×{strips.COLUMNS}"
            )
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        self._session = ort.InferenceSession(str(Path(models_dir) / entry["file"]), options, providers=["CPUExecutionProvider"])
        self.calibration = IntervalCalibration(temperature=float(entry["interval_calibration"]["temperature"]))
        self.manifest_entry = entry
        self.version = str(entry.get("date", "unknown"))

    def check_view(
        self,
        container: Any,
        pose: CameraPose,
        intrinsics: Intrinsics,
        rgb: np.ndarray | None = None,
        vessel_mask: np.ndarray | None = None,
        mask_intrinsics: Intrinsics | None = None,
    ) -> tuple[float, float | None]:
        """(elevation in degrees, silhouette IoU with ``vessel_mask`` or None); raises ViewProblem.

        ``rgb`` is the image taken with ``intrinsics`` (its edges check the outline); ``mask_intrinsics`` are those
        of the view the mask was segmented in (the same camera pose)."""
        mask, in_view = silhouette(container, pose, intrinsics)
        if in_view < MIN_IN_VIEW_FRACTION:
            where = "behind the camera" if in_view == 0 else "partly outside the image"
            raise ViewProblem(
                f"the pose puts {container.name} {where} ({in_view * 100:.0f} % of its outline in view)",
                field="body.camera_pose",
                kind="vessel-out-of-view",
                in_view_fraction=in_view,
            )
        middle = np.array([0.0, 0.0, 0.5 * float(container.fill_line_height_m)])
        elevation = pose.elevation_deg(middle)
        if elevation > MAX_ELEVATION_DEG:
            raise ViewProblem(
                f"the camera looks at {container.name} from {elevation:.0f}° above the horizontal; from above "
                f"{MAX_ELEVATION_DEG:.0f}° the liquid line cannot be told from the floor",
                field="body.camera_pose",
                kind="level-not-visible",
                elevation_deg=elevation,
            )
        iou = None
        if vessel_mask is not None:
            segmented = vessel_mask.astype(bool)
            in_mask_view = silhouette(container, pose, mask_intrinsics)[0] if mask_intrinsics is not None else mask
            union = (segmented | in_mask_view).sum()
            iou = float((segmented & in_mask_view).sum() / union) if union else 0.0
        # Refused only when neither cue confirms the vessel: each alone refuses a few right views (the mask
        # over-segments on even surfaces, the outline fades against a busy background). The outline is only
        # looked at when the mask does not already confirm it.
        if rgb is not None and (iou is None or iou < MIN_SILHOUETTE_IOU):
            contrast = outline_contrast(rgb, mask)
            if contrast < MIN_OUTLINE_CONTRAST:
                raise ViewProblem(
                    f"the image does not show {container.name} where the camera pose puts it (the image's edges "
                    f"along the projected catalogue outline are {contrast:.2f} × those beside it, at least "
                    f"{MIN_OUTLINE_CONTRAST} expected): a wrong vessel name or camera pose",
                    field="body.vessel",
                    kind="vessel-mismatch",
                    outline_contrast=contrast,
                    silhouette_iou=iou,
                )
        return elevation, iou

    def estimate(
        self, rgb: np.ndarray, container: Any, pose: CameraPose, intrinsics: Intrinsics, segmentation: Segmentation
    ) -> LevelEstimate:
        """Read the level; ``segmentation`` is the SDE's of the same image (its vessel mask checks the view, its
        liquid probability is read along the wall)."""
        import time

        t0 = time.perf_counter()
        elevation, iou = self.check_view(container, pose, intrinsics, rgb, segmentation.masks[0], segmentation.view_intrinsics)
        t1 = time.perf_counter()
        strip = strips.extract_strip(
            rgb, container, pose, intrinsics, segmentation.probabilities[1], segmentation.view_intrinsics
        )
        t2 = time.perf_counter()
        # The strip and its mirror image (the wall read right to left) are both read; their logits are averaged.
        batch = np.ascontiguousarray(np.stack([strip.values, strip.values[:, :, ::-1]]))
        logits = self._session.run(None, {"strips": batch})[0].mean(axis=0)
        t3 = time.perf_counter()
        reading = read_rows(logits, self.calibration.temperature)
        height, volume, low, high = volume_and_interval(container, reading)
        warnings = []
        if not TRAINED_ELEVATION_DEG[0] <= elevation <= TRAINED_ELEVATION_DEG[1]:
            warnings.append(
                f"camera elevation {elevation:.0f}° is outside the {TRAINED_ELEVATION_DEG[0]:.0f}–"
                f"{TRAINED_ELEVATION_DEG[1]:.0f}° the level reader was trained on"
            )
        if reading.ambiguous:
            warnings.append(f"the liquid line is ambiguous: its 90 % interval spans {low:.0f}–{high:.0f} mL")
        if reading.empty_or_full:
            low, high = 0.0, float(container.interior_volume_ml(container.fill_line_height_m))
            warnings.append(
                f"the wall shows no clear liquid line: read near the floor ({volume:.0f} mL), but the vessel may be "
                f"full ({reading.near_top_mass * 100:.1f} % of the reader's probability on its top rows): the interval "
                "spans the empty to the full vessel"
            )
        elif reading.near_floor:
            low = 0.0
            warnings.append(
                f"the liquid line is read near the floor ({volume:.0f} mL), where the level reader reads low fills too "
                "high: the interval reaches down to the empty vessel"
            )
        return LevelEstimate(
            volume_ml=volume,
            interval_ml=(low, high),
            fill_height_m=height,
            elevation_deg=elevation,
            low_confidence=bool(warnings),
            warnings=warnings,
            empty_or_full=reading.empty_or_full,
            silhouette_iou=iou,
            timings_ms={
                "check_ms": (t1 - t0) * 1e3,
                "strip_ms": (t2 - t1) * 1e3,
                "model_ms": (t3 - t2) * 1e3,
                "total_ms": (time.perf_counter() - t0) * 1e3,
            },
        )
