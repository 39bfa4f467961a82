"""Reader of the level renders (``python -m labpour.vision.level.data``) as the SDE sees them.

A level render is taken with its own intrinsics (a crop of the cell's D415); served images are warped to the
training camera before the SDE reads them (:func:`labpour.vision.inference.to_training_view`), so a training
sample is the same warp of the image, with its ground-truth masks and depths carried along by the same affine
(nearest neighbour: no mixed labels or depths at edges). ``roi`` is False where the warp reaches past the
rendered crop: the image there is the border's replicate, and nothing is known of the scene.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from labpour.vision.data.sample import Sample


def _warp_labels(array: np.ndarray, warp: tuple[np.ndarray, float] | None, hw: tuple[int, int]) -> np.ndarray:
    h, w = hw
    if warp is None:
        return np.asarray(cv2.resize(array, (w, h), interpolation=cv2.INTER_NEAREST))
    return np.asarray(
        cv2.warpAffine(array, warp[0], (w, h), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    )


def _intrinsics(meta: dict[str, Any]) -> tuple[float, float, float, float]:
    k = meta["intrinsics"]
    return float(k["fx"]), float(k["fy"]), float(k["cx"]), float(k["cy"])


def read_ground_truth(
    stem: Path, hw: tuple[int, int]
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], np.ndarray, dict[str, Any]]:
    """Level render ``stem``'s ground truth in the training camera's view at ``hw`` (H, W), without its image:
    masks (bool) and depths (metres) by name, the ROI, and the sample's metadata."""
    from labpour.vision.inference import training_view_matrix
    from labpour.vision.level import data as level_data

    meta = level_data.read_meta(stem)
    masks, depths = level_data.read_ground_truth(stem)
    image_hw = masks["vessel"].shape
    warp = training_view_matrix(image_hw, hw, _intrinsics(meta))
    labels = {name: _warp_labels(masks[name].astype(np.uint8), warp, hw).astype(bool) for name in masks}
    metres = {name: _warp_labels(depths[name], warp, hw).astype(np.float32) for name in depths}
    roi = _warp_labels(np.ones(image_hw, np.uint8), warp, hw).astype(bool)
    return labels, metres, roi, meta


def read_sample(stem: Path, hw: tuple[int, int]) -> Sample:
    """Level render ``stem`` (its path without suffix) in the training camera's view at ``hw`` (H, W)."""
    from labpour.core.containers import get_container
    from labpour.vision.generate import vessel_volume_ml
    from labpour.vision.inference import to_training_view
    from labpour.vision.level import data as level_data

    labels, metres, roi, meta = read_ground_truth(stem, hw)
    rgb, _ = level_data.read_sample(stem)
    return Sample(
        name=stem.name,
        rgb=to_training_view(rgb, hw, _intrinsics(meta)),
        vessel_mask=labels["vessel"],
        liquid_mask=labels["liquid"],
        opening_mask=labels["opening"],
        vessel_depth=metres["vessel"],
        liquid_depth=metres["liquid"],
        opening_depth=metres["opening"],
        roi=roi,
        volume_ml=float(meta["volume_ml"]),
        vessel=str(meta["vessel"]),
        vessel_volume_ml=vessel_volume_ml(get_container(meta["vessel"])),
        meta=meta,
    )
