"""The vision service in process, and tiny datasets written in the real TransProteus, Vector-LabPics and
LabLiquidVolume formats."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from labpour.vision.app import create_app
from labpour.vision.data.exr import write_exr
from labpour.vision.settings import VisionSettings

H, W = 48, 64


@pytest.fixture(scope="module")
def client(tmp_path_factory) -> Iterator[TestClient]:
    """The vision service with its shipped models, one per test module (they take seconds to load)."""
    settings = VisionSettings(state_dir=tmp_path_factory.mktemp("vision"), port=0)
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        yield c


def _disk(cx: int, cy: int, r: int) -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W]
    return (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r


@pytest.fixture(scope="session")
def transproteus_root(tmp_path_factory) -> Path:
    """One scene folder with one content frame; background depth 1e10 as the dataset stores it."""
    root = tmp_path_factory.mktemp("TransProteus")
    scene = root / "Scene_0001"
    scene.mkdir()
    vessel = _disk(32, 24, 16)
    liquid = _disk(32, 28, 10)
    opening = _disk(32, 14, 8)
    far = np.float32(1e10)
    rng = np.random.default_rng(0)
    cv2.imwrite(str(scene / "VesselMask.png"), vessel.astype(np.uint8) * 255)
    write_exr(scene / "VesselOpening_Depth.exr", np.where(opening, 0.8, far).astype(np.float32)[..., None].repeat(3, 2))
    write_exr(scene / "EmptyVessel_Frame_0_Depth.exr", np.where(vessel, 0.9, far).astype(np.float32)[..., None].repeat(3, 2))
    write_exr(scene / "EmptyVessel_Frame_0_Normal.exr", np.zeros((H, W, 3), np.float32))
    cv2.imwrite(str(scene / "EmptyVessel_Frame_0_RGB.jpg"), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
    rgb_bgr = np.zeros((H, W, 3), np.uint8)
    rgb_bgr[..., 2] = 200  # red in BGR order
    cv2.imwrite(str(scene / "VesselWithContent_Frame_0_RGB.jpg"), rgb_bgr)
    write_exr(scene / "VesselWithContent_Frame_0_Depth.exr", np.full((H, W, 3), 0.9, np.float32))
    write_exr(scene / "VesselWithContent_Frame_0_Normal.exr", np.zeros((H, W, 3), np.float32))
    write_exr(scene / "Content_Frame_0_Depth.exr", np.where(liquid, 1.0, far).astype(np.float32)[..., None].repeat(3, 2))
    cv2.imwrite(str(scene / "Content_Frame_0_RGB.jpg"), rgb_bgr)
    mask = np.zeros((H, W, 3), np.uint8)  # BGR: 0 = seen through the floor, 1 = through the opening, 2 = undistorted
    mask[liquid, 1] = 255
    mask[40:44, 0:6, 2] = 255  # content leaking outside the walls: ignored
    cv2.imwrite(str(scene / "Content_Frame_0_Mask.png"), mask)
    for name in ("ContentMaterial.json", "VesselMaterial.json", "CameraParameters.json"):
        (scene / name).write_text(json.dumps({"Name": name}))
    return root


@pytest.fixture(scope="session")
def labpics_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("LabPics")
    sample = root / "Sample_0001"
    semantic = sample / "SemanticMaps" / "FullImage"
    semantic.mkdir(parents=True)
    cv2.imwrite(str(sample / "Image.jpg"), np.full((H, W, 3), 120, np.uint8))
    vessel = _disk(32, 24, 16)
    filled = _disk(32, 30, 8)
    # The dataset's masks are colour PNGs; the reader follows its authors' channel use (BGR index 0).
    transparent = np.zeros((H, W, 3), np.uint8)
    transparent[vessel, 0] = 255
    cv2.imwrite(str(semantic / "Transparent.png"), transparent)
    filled_png = np.zeros((H, W, 3), np.uint8)
    filled_png[filled, 0] = 255
    filled_png[0:3, 0:3, 0] = 255  # outside the vessel: not liquid
    cv2.imwrite(str(semantic / "Filled.png"), filled_png)
    ignore = np.zeros((H, W), np.uint8)
    ignore[:, :4] = 255
    cv2.imwrite(str(sample / "Ignore.png"), ignore)
    return root
