"""Torch datasets over the readers: samples as tensors at one training size, with availability flags."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Literal, TypedDict

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from labpour.vision.data import lablv, labpics, level_renders, transproteus
from labpour.vision.data.sample import Sample

TRAIN_SIZE = (240, 320)  # H, W: the synthetic renders' size and the SDE's input size

# What a sample is read from: a LabLiquidVolume or LabPics folder, a level render (its path without suffix),
# or a TransProteus (scene folder, RGB file name).
DatasetItem = tuple[Literal["lablv", "labpics", "level"], Path] | tuple[Literal["transproteus"], tuple[Path, str]]


class TensorSample(TypedDict):
    """One sample as tensors (a batch of them after the data loader's collation: a leading N axis on each).

    Three channels (vessel, liquid, opening) for ``masks``, ``depths`` and their availability flags."""

    rgb: torch.Tensor  # 3×H×W float 0–255
    masks: torch.Tensor  # 3×H×W int64
    depths: torch.Tensor  # 3×H×W float metres, 0 where undefined
    roi: torch.Tensor  # H×W float: 1 where the labels are trustworthy
    mask_valid: torch.Tensor  # 3 flags
    depth_valid: torch.Tensor  # 3 flags
    volume_ml: torch.Tensor  # scalar, NaN when unknown
    vessel_volume_ml: torch.Tensor  # scalar, NaN when unknown


def split_names(root: Path, split: str) -> list[str] | None:
    """Folder names of ``split`` from ``split.json`` (None when the folder has none)."""
    path = Path(root) / "split.json"
    if not path.is_file():
        return None
    return list(json.loads(path.read_text())[split])


class SampleTensors(Dataset[TensorSample]):
    """Any list of (loader, key) pairs → dicts of tensors at ``size``.

    ``mask_valid``/``depth_valid`` (3 flags each: vessel, liquid, opening) say which targets the
    sample has, so one batch can mix datasets with different annotations.
    """

    def __init__(
        self,
        items: list[DatasetItem],
        *,
        size: tuple[int, int] = TRAIN_SIZE,
        augment: bool = False,
        seed: int = 0,
        crop: tuple[int, int] | None = None,
    ) -> None:
        self.items = items
        self.size = size
        self.augment = augment
        self.crop = crop
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return len(self.items)

    def load(self, index: int) -> Sample:
        match self.items[index]:
            case ("lablv", folder):
                return lablv.read_sample(folder)
            case ("labpics", folder):
                return labpics.read_sample(folder)
            case ("level", stem):
                return level_renders.read_sample(stem, self.size)
            case ("transproteus", (scene, name)):
                return transproteus.read_frame(scene, name)
        raise ValueError(self.items[index][0])

    def __getitem__(self, index: int) -> TensorSample:
        tensors = sample_to_tensors(self.load(index), self.size, self.rng if self.augment else None)
        if self.crop is not None:
            # Random crops: the network is fully convolutional, and training on 64 % of the pixels
            # takes well under 64 % of the time on this CPU; evaluation and serving use whole images.
            ch, cw = self.crop
            y0 = int(self.rng.integers(0, self.size[0] - ch + 1))
            x0 = int(self.rng.integers(0, self.size[1] - cw + 1))
            tensors["rgb"] = tensors["rgb"][:, y0 : y0 + ch, x0 : x0 + cw].contiguous()
            tensors["masks"] = tensors["masks"][:, y0 : y0 + ch, x0 : x0 + cw].contiguous()
            tensors["depths"] = tensors["depths"][:, y0 : y0 + ch, x0 : x0 + cw].contiguous()
            tensors["roi"] = tensors["roi"][y0 : y0 + ch, x0 : x0 + cw].contiguous()
        return tensors


def _resize(array: np.ndarray, size: tuple[int, int], nearest: bool) -> np.ndarray:
    h, w = size
    if array.shape[:2] == (h, w):
        return array
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
    return cv2.resize(array, (w, h), interpolation=interp)


def sample_to_tensors(sample: Sample, size: tuple[int, int], rng: np.random.Generator | None = None) -> TensorSample:
    h, w = size
    rgb = _resize(sample.rgb, size, nearest=False).astype(np.float32)
    masks = np.zeros((3, h, w), np.int64)
    depths = np.zeros((3, h, w), np.float32)
    mask_valid = np.zeros(3, np.float32)
    depth_valid = np.zeros(3, np.float32)
    for i, (mask, depth) in enumerate(
        [
            (sample.vessel_mask, sample.vessel_depth),
            (sample.liquid_mask, sample.liquid_depth),
            (sample.opening_mask, sample.opening_depth),
        ]
    ):
        if mask is not None:
            masks[i] = _resize(mask.astype(np.uint8), size, nearest=True)
            mask_valid[i] = 1
        if depth is not None:
            depths[i] = _resize(depth.astype(np.float32), size, nearest=True)
            depth_valid[i] = 1
    roi = np.ones((h, w), np.float32) if sample.roi is None else _resize(sample.roi.astype(np.uint8), size, True)
    if rng is not None:
        if rng.random() < 0.5:  # mirror: every target mirrors with the image
            rgb, masks, depths, roi = rgb[:, ::-1], masks[:, :, ::-1], depths[:, :, ::-1], roi[:, ::-1]
        rgb = rgb * rng.uniform(0.7, 1.25) + rng.uniform(-20, 20)
        if rng.random() < 0.3:
            grey = rgb.mean(axis=2, keepdims=True)
            mix = rng.uniform(0, 1)
            rgb = rgb * mix + grey * (1 - mix)
        if rng.random() < 0.2:
            rgb = np.asarray(cv2.GaussianBlur(np.ascontiguousarray(rgb), (5, 5), 0), dtype=np.float32)
        rgb = np.clip(rgb + rng.normal(0, rng.uniform(0, 6), rgb.shape), 0, 255)
    return TensorSample(
        rgb=torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1), dtype=np.float32)),
        masks=torch.from_numpy(np.ascontiguousarray(masks)),
        depths=torch.from_numpy(np.ascontiguousarray(depths)),
        roi=torch.from_numpy(np.ascontiguousarray(roi, dtype=np.float32)),
        mask_valid=torch.from_numpy(mask_valid),
        depth_valid=torch.from_numpy(depth_valid),
        volume_ml=torch.tensor(sample.volume_ml if sample.volume_ml is not None else float("nan")),
        vessel_volume_ml=torch.tensor(sample.vessel_volume_ml if sample.vessel_volume_ml is not None else float("nan")),
    )


def meta_split(folder: Path) -> str | None:
    """The split our generator recorded in a sample's ``meta.json`` (None for other LabLiquidVolume data)."""
    meta = Path(folder) / "meta.json"
    if not meta.is_file():
        return None
    split = json.loads(meta.read_text()).get("split")
    return None if split is None else str(split)


def split_folders(root: Path, split: str | None) -> list[Path]:
    """LabLiquidVolume sample folders of ``split`` (all when None): as ``split.json`` lists them, or, without one
    (a generator still running), as each sample's own ``meta.json`` records; other samples count as in every split."""
    folders = lablv.sample_folders(root)
    if not split:
        return folders
    listed = split_names(root, split)
    if listed is not None:
        names = set(listed)
        return [f for f in folders if f.name in names]
    return [f for f in folders if meta_split(f) in (None, split)]


def gather_items(
    *,
    lablv_roots: Sequence[Path] = (),
    transproteus_roots: Sequence[Path] = (),
    labpics_roots: Sequence[Path] = (),
    level_roots: Sequence[Path] = (),
    split: str | None = None,
) -> list[DatasetItem]:
    """Items of every given dataset; LabLiquidVolume roots with a ``split.json`` and level render folders
    are filtered by ``split``."""
    from labpour.vision.level import data as level_data

    items: list[DatasetItem] = []
    for root in lablv_roots:
        items += [("lablv", folder) for folder in split_folders(root, split)]
    for root in transproteus_roots:
        items += [("transproteus", entry) for entry in transproteus.frame_entries(root)]
    for root in labpics_roots:
        items += [("labpics", folder) for folder in labpics.sample_folders(root)]
    for root in level_roots:
        items += [("level", stem) for stem in level_data.complete_stems(root, split)]
    return items
