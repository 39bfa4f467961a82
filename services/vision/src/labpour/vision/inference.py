"""The two-step volume estimator behind ``POST /estimate-volume`` (ONNX Runtime; torch as fallback).

1. The image is warped to the training camera: the models were trained on a D415-like camera
   (focal length 304.1 px at 320×240), so an image with other intrinsics is rescaled about its
   principal point to that focal length and cropped/padded to 320×240.
2. SDE → three masks (argmax) and three depths (exp of the log-depth heads).
3. LVE on the segmented vessel and liquid depths (with the vessel volume when it is known).

The uncertainty interval comes from the held-out test split: the exported manifest stores the 5th
and 95th percentiles of true/predicted volume for each LVE variant; the interval is the prediction
times those two ratios (a 90 % interval, as calibrated on synthetic data).
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from labpour.render.camera import D415_INTRINSICS_640x480, Intrinsics

MODELS_DIR = Path(__file__).parent / "models"
MIN_VESSEL_FRACTION = 0.002  # of the image's pixels
MIN_VESSEL_CONFIDENCE = 0.6
MIN_IMAGE_STRUCTURE = 1.0  # standard deviation of the Laplacian of the grey image


@dataclass
class Estimate:
    volume_ml: float
    interval_ml: tuple[float, float]
    variant: str
    vessel_found: bool
    vessel_confidence: float
    vessel_pixel_fraction: float
    masks: dict[str, np.ndarray] = field(default_factory=dict)
    depths: dict[str, np.ndarray] = field(default_factory=dict)  # masked by the predicted masks
    log_depths: np.ndarray | None = None  # 3×H×W, the depth heads' raw output
    timings_ms: dict[str, float] = field(default_factory=dict)


@dataclass
class Segmentation:
    masks: np.ndarray  # 3×H×W bool: vessel, liquid, opening, in the training view
    probabilities: np.ndarray  # 3×H×W float32: the same masks before the threshold
    log_depths: np.ndarray  # 3×H×W
    found: bool
    confidence: float
    fraction: float
    view_intrinsics: Intrinsics  # of the training view the masks are in (same camera pose as the image)
    timings_ms: dict[str, float]
    started: float


def training_intrinsics(hw: tuple[int, int]) -> tuple[float, float, float]:
    """(focal, cx, cy) of the training camera at ``hw``: the renderer's D415 model, square pixels."""
    h, w = hw
    focal = D415_INTRINSICS_640x480.fx * w / D415_INTRINSICS_640x480.width
    return focal, w / 2.0, h / 2.0


def training_view_matrix(
    image_hw: tuple[int, int], hw: tuple[int, int], intrinsics: tuple[float, float, float, float] | None
) -> tuple[np.ndarray, float] | None:
    """The 2×3 affine that takes an image of ``image_hw`` with ``intrinsics`` (fx, fy, cx, cy; None: the D415
    model at the image's own size) to the training camera at ``hw``, and its smallest scale; None when the image
    already is that camera's, up to a plain resize."""
    h, w = hw
    height, width = image_hw
    if intrinsics is None:
        default = D415_INTRINSICS_640x480.scaled(width, height)
        fx, fy, cx, cy = default.fx, default.fx, width / 2.0, height / 2.0
    else:
        fx, fy, cx, cy = intrinsics
    focal, tcx, tcy = training_intrinsics(hw)
    sx, sy = focal / fx, focal / fy
    if abs(sx * width - w) < 0.5 and abs(sy * height - h) < 0.5 and abs(cx - width / 2) < 0.5 and abs(cy - height / 2) < 0.5:
        return None
    return np.array([[sx, 0.0, tcx - sx * cx], [0.0, sy, tcy - sy * cy]], dtype=np.float64), min(sx, sy)


def to_training_view(rgb: np.ndarray, hw: tuple[int, int], intrinsics: tuple[float, float, float, float] | None) -> np.ndarray:
    """Warp an RGB image so it looks as if the training camera had taken it (see the module docstring)."""
    h, w = hw
    warp = training_view_matrix(rgb.shape[:2], hw, intrinsics)
    if warp is None:
        return cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
    matrix, scale = warp
    if scale < 1:  # shrink: blur first so the warp does not alias
        sigma = max(0.5 / scale - 0.5, 0.0)
        if sigma > 0.3:
            rgb = cv2.GaussianBlur(rgb, (0, 0), sigma)
    return cv2.warpAffine(rgb, matrix, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _softmax_foreground(logits: np.ndarray) -> np.ndarray:
    """P(class 1) from 2-class logits along axis -3."""
    diff = logits[..., 1, :, :] - logits[..., 0, :, :]
    probability: np.ndarray = 1.0 / (1.0 + np.exp(-np.clip(diff, -50, 50)))
    return probability


def lve_planes_of(masks: np.ndarray, depths: np.ndarray, lve_hw: tuple[int, ...]) -> np.ndarray:
    """The LVE's four input planes from vessel and liquid masks (2×H×W bool) and depths (2×H×W metres) in the
    training view, 4×h×w float32 at ``lve_hw``: the two masks, then each depth zero outside its mask."""
    planes = [masks[0], masks[1], depths[0] * masks[0], depths[1] * masks[1]]
    size = (int(lve_hw[1]), int(lve_hw[0]))
    return np.stack([cv2.resize(p.astype(np.float32), size, interpolation=cv2.INTER_LINEAR) for p in planes])


def read_manifest(models_dir: Path = MODELS_DIR) -> dict[str, Any]:
    """A models folder's ``manifest.json`` (files, hashes, version, held-out metrics), without loading a model."""
    manifest_path = Path(models_dir) / "manifest.json"
    if not manifest_path.is_file():
        raise FileNotFoundError(f"no exported models in {models_dir} (manifest.json missing)")
    manifest: dict[str, Any] = json.loads(manifest_path.read_text())
    return manifest


class VolumeEstimator:
    """Loads the exported models once; ``estimate`` is thread-safe (ONNX Runtime sessions are)."""

    def __init__(self, models_dir: Path = MODELS_DIR, backend: str = "onnx", threads: int = 2) -> None:
        self.models_dir = Path(models_dir)
        self.manifest: dict[str, Any] = read_manifest(self.models_dir)
        self.version = str(self.manifest["version"])
        self.input_hw = tuple(self.manifest["input_hw"])
        self.variants = [k.removeprefix("lve_") for k in self.manifest["files"] if k.startswith("lve_")]
        self.backend = backend
        self._lock = threading.Lock()
        if backend == "onnx":
            try:
                import onnxruntime as ort
            except ImportError:  # the fallback: serve with torch from the same files
                backend = "torch"
            else:
                options = ort.SessionOptions()
                options.intra_op_num_threads = threads
                options.inter_op_num_threads = 1
                self._sessions = {
                    key: ort.InferenceSession(str(self.models_dir / name), options, providers=["CPUExecutionProvider"])
                    for key, name in self.manifest["files"].items()
                }
        if backend == "torch":
            self._load_torch()
        self.backend = backend

    def _load_torch(self) -> None:
        import torch

        from labpour.vision.export import load_torch_state
        from labpour.vision.models import LVE, SDE

        torch.set_num_threads(2)
        self._torch_models: dict[str, Any] = {}
        for key, name in self.manifest["files"].items():
            model = SDE(self.manifest["backbone"]) if key == "sde" else LVE(key.removeprefix("lve_"))
            load_torch_state(self.models_dir / name, model)
            self._torch_models[key] = model.eval()

    def _run(self, key: str, inputs: dict[str, np.ndarray]) -> list[np.ndarray]:
        if self.backend == "onnx":
            outputs: list[np.ndarray] = self._sessions[key].run(None, inputs)
            return outputs
        import torch

        with torch.no_grad():
            tensors = [torch.from_numpy(v) for v in inputs.values()]
            out = self._torch_models[key](*tensors)
        return [o.numpy() for o in (out if isinstance(out, tuple) else (out,))]

    def interval(self, variant: str, volume_ml: float) -> tuple[float, float]:
        quantiles = self.manifest.get("metrics", {}).get(variant, {}).get("ratio_quantiles_5_95")
        if not quantiles:
            return (volume_ml, volume_ml)
        return (max(0.0, volume_ml * quantiles[0]), volume_ml * quantiles[1])

    def segment(self, rgb: np.ndarray, intrinsics: tuple[float, float, float, float] | None = None) -> Segmentation:
        """The SDE on the image warped to the training camera: masks, depths and whether a vessel is there."""
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        view = to_training_view(rgb, self.input_hw, intrinsics)
        timings["preprocess_ms"] = (time.perf_counter() - t0) * 1000
        t1 = time.perf_counter()
        logits, log_depths = self._run("sde", {"rgb": view.transpose(2, 0, 1)[None].astype(np.float32)})
        timings["sde_ms"] = (time.perf_counter() - t1) * 1000
        probs = _softmax_foreground(logits[0])  # 3×H×W
        masks = probs > 0.5
        vessel = masks[0]
        fraction = float(vessel.mean())
        confidence = float(probs[0][vessel].mean()) if vessel.any() else float(probs[0].max())
        # An image without structure (a blank wall, a lens cap) holds no vessel whatever the SDE says:
        # the SDE trained here over-segments such images (measured: a uniform grey image gives a
        # 43 % vessel mask at confidence 0.80), so they are rejected before its masks are trusted.
        structured = float(cv2.Laplacian(cv2.cvtColor(view, cv2.COLOR_RGB2GRAY), cv2.CV_32F).std()) >= MIN_IMAGE_STRUCTURE
        found = structured and fraction >= MIN_VESSEL_FRACTION and confidence >= MIN_VESSEL_CONFIDENCE
        focal, cx, cy = training_intrinsics(self.input_hw)
        view_intrinsics = Intrinsics(focal, focal, cx, cy, self.input_hw[1], self.input_hw[0])
        return Segmentation(
            masks=masks,
            probabilities=probs.astype(np.float32),
            log_depths=log_depths[0],
            found=found,
            confidence=confidence,
            fraction=fraction,
            view_intrinsics=view_intrinsics,
            timings_ms=timings,
            started=t0,
        )

    def lve_planes(self, seg: Segmentation) -> np.ndarray:
        """The LVE's four input planes of a segmentation, 4×h×w float32 at ``lve_input_hw``: vessel mask, liquid
        mask, vessel depth and liquid depth (each depth zero outside its mask). The depth variants read the last
        two, the masks variant the first two; training on level renders uses the same planes."""
        depths = np.exp(seg.log_depths[:2]).astype(np.float32)
        return lve_planes_of(seg.masks[:2], depths, tuple(self.manifest["lve_input_hw"]))

    def lve_volume(self, variant: str, planes: np.ndarray, vessel_volume_ml: float | None = None) -> float:
        """One LVE variant's volume (mL, not negative) from :meth:`lve_planes`; depth_volume needs the vessel's."""
        inputs = {"maps": np.ascontiguousarray((planes[:2] if variant == "masks" else planes[2:])[None], dtype=np.float32)}
        if variant == "depth_volume":
            if vessel_volume_ml is None:
                raise ValueError("the depth_volume variant needs the vessel's volume")
            inputs["vessel_volume_ml"] = np.array([vessel_volume_ml], np.float32)
        return max(float(self._run(f"lve_{variant}", inputs)[0].reshape(-1)[0]), 0.0)

    def estimate(
        self,
        rgb: np.ndarray,
        *,
        vessel_volume_ml: float | None = None,
        intrinsics: tuple[float, float, float, float] | None = None,
        keep_maps: bool = False,
    ) -> Estimate:
        seg = self.segment(rgb, intrinsics)
        timings = seg.timings_ms
        masks = seg.masks
        variant = "depth_volume" if vessel_volume_ml is not None and "depth_volume" in self.variants else "depth"
        t2 = time.perf_counter()
        volume = self.lve_volume(variant, self.lve_planes(seg), vessel_volume_ml)
        timings["lve_ms"] = (time.perf_counter() - t2) * 1000
        timings["total_ms"] = (time.perf_counter() - seg.started) * 1000
        return Estimate(
            volume_ml=volume,
            interval_ml=self.interval(variant, volume),
            variant=variant,
            vessel_found=seg.found,
            vessel_confidence=seg.confidence,
            vessel_pixel_fraction=seg.fraction,
            masks=dict(zip(("vessel", "liquid", "opening"), masks, strict=True)) if keep_maps else {},
            depths=dict(zip(("vessel", "liquid", "opening"), np.exp(seg.log_depths).astype(np.float32) * masks, strict=True))
            if keep_maps
            else {},
            log_depths=seg.log_depths if keep_maps else None,
            timings_ms=timings,
        )
