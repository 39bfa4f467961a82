"""Training CLI (torchvision-references style): ``python -m labpour.vision.train {sde,process,lve} ...``.

* ``sde``: trains the segmentation-and-depth network on LabLiquidVolume-format folders (GT masks and
  depths), TransProteus and LabPics (masks only) together; cross-entropy per mask head inside the
  ROI, Eigen's scale-invariant log loss ×5 inside each GT mask for each depth head.
* ``process``: runs a trained SDE over LabLiquidVolume folders and writes the processed files
  (segmented depths and masks) the LVE trains on, as the paper's pipeline does.
* ``lve``: trains one LVE variant (``depth``, ``depth_volume``, ``masks``) on processed (default)
  or ground-truth maps; MSE loss, Adam.

Every run writes into ``--out``: ``checkpoint.pt`` (resumable: model, optimiser, the SDE's learning-rate
scheduler, epoch, position in the epoch, history), ``history.json``, ``metrics.json``, curves and result plots as PNG, the
per-container table as Markdown and PNG, and ``MODEL_CARD.md``. ``--max-minutes`` stops cleanly
with a checkpoint; running the same command again resumes.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TypeAlias

import numpy as np
import torch
from numpy.typing import NDArray
from torch.nn import functional as F
from torch.optim.lr_scheduler import LambdaLR, LRScheduler
from torch.utils.data import DataLoader, Subset

from labpour.core.provenance import machine
from labpour.vision.data import lablv
from labpour.vision.inference import MODELS_DIR
from labpour.vision.models import LVE, LVE_INPUT_HW, SDE, liquid_height_log_loss, lve_inputs, scale_invariant_log_loss
from labpour.vision.training import metrics as M
from labpour.vision.training.data import TRAIN_SIZE, SampleTensors, TensorSample, gather_items, split_folders

FOREGROUND_WEIGHT = 5.0
# Eigen's λ: 0.5 (the paper's) forgives half of an image's overall depth-scale error. The LVE needs the
# absolute depth (volume goes with its cube), so retraining may lower it (``--silog-lambda``).
SILOG_LAMBDA = 0.5

SampleSet: TypeAlias = SampleTensors | Subset[TensorSample]  # a dataset of samples with a length


def _save_json(path: Path, data: object) -> None:
    path.write_text(json.dumps(data, indent=1, default=float))


@dataclass
class LoopState:
    """Where a run is: finished epochs, batches done in the current one, the per-epoch records, time spent."""

    epoch: int = 0
    batches_done: int = 0
    history: list[dict[str, float]] = field(default_factory=list)
    train_seconds: float = 0.0


def _checkpoint(
    path: Path,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    state: LoopState,
    args: argparse.Namespace,
    scheduler: LRScheduler | None = None,
) -> None:
    saved: dict[str, object] = {
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "state": asdict(state),
        "args": vars(args),
    }
    if scheduler is not None:
        saved["lr_scheduler"] = scheduler.state_dict()
    tmp = path.with_suffix(".tmp")
    torch.save(saved, tmp)
    tmp.replace(path)


def _resume(
    path: Path,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    restart: bool,
    scheduler: LRScheduler | None = None,
    steps_per_epoch: int = 0,
) -> LoopState:
    """Load model, optimizer, scheduler and loop state from a checkpoint written by ``_checkpoint``; a fresh
    state when there is none. A checkpoint without the scheduler's state (written before it was saved) puts the
    scheduler at the number of steps taken, ``steps_per_epoch`` per finished epoch."""
    if not path.is_file() or restart:
        return LoopState()
    saved = torch.load(path, weights_only=False)
    model.load_state_dict(saved["model"])
    optimizer.load_state_dict(saved["optimizer"])
    state = LoopState(**saved["state"])
    if scheduler is not None:
        if "lr_scheduler" in saved:
            scheduler.load_state_dict(saved["lr_scheduler"])
        else:  # a checkpoint from before the scheduler was saved: its position is the number of steps taken
            scheduler.last_epoch = state.epoch * steps_per_epoch + state.batches_done
        # The next step's rate by this run's schedule, whose length (--epochs) may differ from the saved run's.
        scheduler.last_epoch -= 1
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "step() before optimizer.step()": no step is skipped
            scheduler.step()
    return state


def warmup_cosine(total_steps: int) -> Callable[[int], float]:
    """The learning-rate factor by step (the SDE's, and the LVE's with ``--schedule cosine``): linear warm-up over
    5 % of the steps, then cosine to 5 % of the peak (for :class:`torch.optim.lr_scheduler.LambdaLR`)."""
    total = max(1, total_steps)
    warm = max(1, int(0.05 * total))

    def factor(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        progress = min(1.0, (step - warm) / max(1, total - warm))
        return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * progress))

    return factor


def _threads(n: int) -> None:
    torch.set_num_threads(max(1, n))


# --------------------------------------------------------------------------- SDE


def sde_losses(
    logits: torch.Tensor,
    log_depths: torch.Tensor,
    batch: TensorSample,
    silog_lambda: float = SILOG_LAMBDA,
    liquid_height_weight: float = 0.0,
) -> dict[str, torch.Tensor]:
    roi = batch["roi"]
    ce = logits.new_zeros(())
    # Vessels cover a few per cent of the pixels: plain cross-entropy from random weights sits for
    # epochs at "all background". Foreground pixels weigh more, and a soft Dice term per head
    # rewards overlap directly.
    class_weight = logits.new_tensor([1.0, FOREGROUND_WEIGHT])
    for k in range(3):
        valid = batch["mask_valid"][:, k] > 0
        if valid.any():
            target = batch["masks"][valid, k]
            per_pixel = F.cross_entropy(logits[valid, k], target, weight=class_weight, reduction="none")
            weight = roi[valid]
            ce = ce + (per_pixel * weight).sum() / weight.sum().clamp_min(1)
            prob = torch.softmax(logits[valid, k], dim=1)[:, 1] * weight
            truth = target.float() * weight
            dice = 1 - (2 * (prob * truth).sum() + 1) / (prob.sum() + truth.sum() + 1)
            ce = ce + dice
    depth = logits.new_zeros(())
    for k in range(3):
        valid = batch["depth_valid"][:, k] > 0
        if valid.any():
            inside = (batch["depths"][valid, k] > 0) & (roi[valid] > 0)
            depth = depth + scale_invariant_log_loss(log_depths[valid, k], batch["depths"][valid, k], inside, lam=silog_lambda)
    height = logits.new_zeros(())
    both = (batch["depth_valid"][:, 0] > 0) & (batch["depth_valid"][:, 1] > 0)
    if liquid_height_weight and both.any():
        vessel, liquid = batch["depths"][both, 0], batch["depths"][both, 1]
        inside = (vessel > 0) & (liquid > 0) & (roi[both] > 0)
        height = liquid_height_weight * liquid_height_log_loss(log_depths[both, 0], log_depths[both, 1], vessel, liquid, inside)
    return {"ce": ce, "depth": 5.0 * (depth + height), "total": ce + 5.0 * (depth + height)}


@torch.no_grad()
def recalibrate_batch_norm(model: torch.nn.Module, dataset: SampleSet, samples: int = 160, batch_size: int = 8) -> None:
    """Recompute every batch-norm layer's running statistics as the plain average over ``samples``
    training images (no gradient). torchvision's MobileNetV3 uses momentum 0.01, so after a few
    hundred steps its running statistics are still near their initial values and evaluation would
    see a different network than training did."""
    norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    saved = [m.momentum for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative average
    was_training = model.training
    model.train()
    step = max(1, len(dataset) // samples)
    subset = Subset(dataset, list(range(0, len(dataset), step))[:samples])
    for batch in DataLoader(subset, batch_size=batch_size):
        model(batch["rgb"])
    for m, momentum in zip(norms, saved, strict=True):
        m.momentum = momentum
    model.train(was_training)


@torch.no_grad()
def evaluate_sde(model: SDE, dataset: SampleSet, batch_size: int = 8) -> dict[str, float]:
    model.eval()
    meter = M.SegmentationDepthMeter(("vessel", "liquid", "opening"))
    for batch in DataLoader(dataset, batch_size=batch_size):
        logits, log_depths = model(batch["rgb"])
        meter.add(
            logits.argmax(2).numpy().astype(bool),
            batch["masks"].numpy(),
            batch["mask_valid"].numpy(),
            batch["roi"].numpy(),
            log_depths.numpy(),
            batch["depths"].numpy(),
            batch["depth_valid"].numpy(),
        )
    return meter.result()


def initialise(model: torch.nn.Module, path: Path) -> None:
    """Weights to start from: a state dict (``.pt``) or a shipped ONNX file (the models served today).
    A checkpoint of the run itself, when there is one, still takes precedence (resume)."""
    if path.suffix == ".onnx":
        from labpour.vision.export import load_torch_state

        load_torch_state(path, model)
    else:
        model.load_state_dict(torch.load(path, weights_only=True))


def _by_format(roots: list[Path]) -> tuple[list[Path], list[Path]]:
    """``--data`` roots split into LabLiquidVolume roots and level render folders (which hold ``NNNNNN.json``)."""
    from labpour.vision.level import data as level_data

    level = [Path(root) for root in roots if level_data.complete_stems(Path(root))]
    return [Path(root) for root in roots if Path(root) not in level], level


def train_sde(args: argparse.Namespace) -> dict[str, object]:
    _threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(args.seed)
    lablv_roots, level_roots = _by_format(args.data)
    train_items = gather_items(
        lablv_roots=lablv_roots,
        level_roots=level_roots,
        transproteus_roots=args.transproteus,
        labpics_roots=args.labpics,
        split="train",
    )
    test_items = gather_items(lablv_roots=lablv_roots, level_roots=level_roots, split="test")
    if not train_items:
        raise SystemExit("no training samples found")
    crop = _parse_hw(args.crop) if args.crop else None
    train_set = SampleTensors(train_items, augment=True, seed=args.seed, crop=crop)
    test_set: SampleSet = SampleTensors(test_items)
    calibration_set = SampleTensors(train_items)  # whole training images, no augmentation
    if args.eval_limit and len(test_items) > args.eval_limit:
        step = len(test_items) / args.eval_limit
        test_set = Subset(test_set, [int(i * step) for i in range(args.eval_limit)])
    model = SDE(args.backbone)
    initialisation = "random (no pretrained weights available offline)"
    if args.init:
        initialise(model, Path(args.init))
        initialisation = f"continued from {args.init}"
    optimizer = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    steps_per_epoch = math.ceil(len(train_set) / args.batch_size)

    # The schedule's length comes from this command's --epochs (a resumed run with more epochs stretches it);
    # its position, from the checkpoint.
    scheduler = LambdaLR(optimizer, warmup_cosine(args.epochs * steps_per_epoch))
    ckpt_path = out / "checkpoint.pt"
    state = _resume(ckpt_path, model, optimizer, args.restart, scheduler, steps_per_epoch)
    if state.epoch or state.batches_done:
        print(f"resumed at epoch {state.epoch} batch {state.batches_done}", flush=True)
    from tqdm import tqdm

    started = time.perf_counter()
    budget_s = args.max_minutes * 60 if args.max_minutes else float("inf")
    stopped_early = False
    while state.epoch < args.epochs and not stopped_early:
        epoch = state.epoch
        order = torch.randperm(len(train_set), generator=torch.Generator().manual_seed(args.seed + epoch)).tolist()
        loader = DataLoader(
            Subset(train_set, order[state.batches_done * args.batch_size :]),
            batch_size=args.batch_size,
            num_workers=args.workers,
            drop_last=False,
        )
        model.train()
        sums = {"ce": 0.0, "depth": 0.0, "total": 0.0}
        seen = 0
        bar = tqdm(loader, desc=f"sde epoch {epoch + 1}/{args.epochs}", unit="batch")
        last_ckpt = time.perf_counter()
        for batch in bar:
            logits, log_depths = model(batch["rgb"])
            losses = sde_losses(logits, log_depths, batch, args.silog_lambda, args.liquid_height_weight)
            optimizer.zero_grad(set_to_none=True)
            torch.autograd.backward(losses["total"])
            optimizer.step()
            scheduler.step()
            state.batches_done += 1
            seen += 1
            for key in sums:
                sums[key] += float(losses[key])
            bar.set_postfix(ce=f"{sums['ce'] / seen:.3f}", depth=f"{sums['depth'] / seen:.3f}")
            elapsed = time.perf_counter() - started
            if elapsed > budget_s or time.perf_counter() - last_ckpt > 600:
                state.train_seconds += time.perf_counter() - last_ckpt
                last_ckpt = time.perf_counter()
                _checkpoint(ckpt_path, model, optimizer, state, args, scheduler)
                if elapsed > budget_s:
                    stopped_early = True
                    break
        state.train_seconds += time.perf_counter() - last_ckpt
        if stopped_early:
            print(f"time budget reached at epoch {epoch + 1}, batch {state.batches_done}; checkpoint saved")
        else:
            record: dict[str, float] = {"epoch": epoch + 1, **{f"train_{k}": v / max(seen, 1) for k, v in sums.items()}}
            recalibrate_batch_norm(model, calibration_set)
            record.update(evaluate_sde(model, test_set))
            state.history.append(record)
            state.epoch += 1
            state.batches_done = 0
            print(json.dumps(record), flush=True)
        _checkpoint(ckpt_path, model, optimizer, state, args, scheduler)
    recalibrate_batch_norm(model, calibration_set)
    final = evaluate_sde(model, SampleTensors(test_items) if args.final_eval else test_set)
    torch.save(model.state_dict(), out / "sde.pt")
    _save_json(out / "history.json", state.history)
    summary: dict[str, object] = {
        "model": "SDE",
        "backbone": args.backbone,
        "epochs_done": state.epoch,
        "train_samples": len(train_set),
        "test_samples": len(test_items),
        "train_minutes": state.train_seconds / 60,
        "test_metrics": final,
        "seed": args.seed,
        "lr": args.lr,
        "batch_size": args.batch_size,
        "silog_lambda": args.silog_lambda,
        "liquid_height_weight": args.liquid_height_weight,
        "input_hw": TRAIN_SIZE,
        "train_crop_hw": crop,
        "data": [str(p) for p in args.data],
        "transproteus": [str(p) for p in args.transproteus],
        "labpics": [str(p) for p in args.labpics],
        "machine": machine(threads=torch.get_num_threads()),
        "initialisation": initialisation,
    }
    _save_json(out / "metrics.json", summary)
    if state.history:
        M.save_curves(
            state.history,
            out / "sde_curves.png",
            ["train_total", "mean_iou", "iou_vessel", "iou_liquid", "iou_opening", "mean_silog_rmse"],
            "SDE training",
        )
    write_model_card(out / "MODEL_CARD.md", summary, final)
    if args.export is not None:
        from labpour.vision.export import replace_sde

        print(f"exported {replace_sde(Path(args.export), model, args.backbone, final)}", flush=True)
    return summary


def _parse_hw(text: str) -> tuple[int, int]:
    """``"192x256"`` → (192, 256)."""
    height, width = (int(v) for v in text.split("x"))
    return height, width


# --------------------------------------------------------------------------- process


def load_sde(path: Path, backbone: str) -> SDE:
    model = SDE(backbone)
    model.load_state_dict(torch.load(path, weights_only=True))
    return model.eval()


@torch.no_grad()
def process(args: argparse.Namespace) -> dict[str, int]:
    """Write the SDE's outputs into every sample folder (the processed LabLiquidVolume files)."""
    _threads(args.threads)
    if Path(args.sde).suffix == ".onnx":  # ONNX Runtime: several times faster than torch here
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = args.threads
        session = ort.InferenceSession(str(args.sde), options, providers=["CPUExecutionProvider"])

        def run_onnx(rgb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            logits, log_depths = session.run(None, {"rgb": rgb.numpy()})
            return torch.from_numpy(logits), torch.from_numpy(log_depths)

        model: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]] = run_onnx
    else:
        model = load_sde(Path(args.sde), args.backbone)
    from tqdm import tqdm

    count = 0
    for root in args.data:
        folders = lablv.sample_folders(root)
        for folder in tqdm(folders, desc="process", unit="img"):
            if (folder / lablv.PROCESSED_FILES["liquid_depth"]).is_file() and not args.overwrite:
                continue
            sample = lablv.read_sample(folder)
            from labpour.vision.training.data import sample_to_tensors

            tensors = sample_to_tensors(sample, TRAIN_SIZE)
            logits, log_depths = model(tensors["rgb"][None])
            masks = logits.argmax(2)[0].numpy().astype(bool)
            depths = np.exp(log_depths[0].numpy())
            lablv.write_processed(
                folder, vessel_mask=masks[0], liquid_mask=masks[1], vessel_depth=depths[0], liquid_depth=depths[1]
            )
            count += 1
    return {"processed": count}


# --------------------------------------------------------------------------- LVE


@dataclass
class LVEArrays:
    """One split's LVE inputs and targets: N×2×160×214 maps, volumes (mL), vessel volumes (mL), vessel names."""

    maps: NDArray[np.float32]
    volume: NDArray[np.float32]
    vessel_volume: NDArray[np.float32]
    vessels: list[str]


def _concatenate(parts: list[LVEArrays]) -> LVEArrays:
    if len(parts) == 1:
        return parts[0]
    return LVEArrays(
        np.concatenate([p.maps for p in parts]),
        np.concatenate([p.volume for p in parts]),
        np.concatenate([p.vessel_volume for p in parts]),
        [v for p in parts for v in p.vessels],
    )


def _level_lve_arrays(root: Path, split: str, source: str, variant: str, cache: Path, models_dir: Path) -> LVEArrays:
    """LVE inputs of a level sample folder (``python -m labpour.vision.level.data``), in the training view the SDE
    reads: ``processed``, the SDE's masks and depths of each image as served (``VolumeEstimator.lve_planes``;
    the SDE of ``models_dir``); ``gt``, the ground truth's. Cached per folder, split and source (and SDE)."""
    import hashlib

    from labpour.core.containers import get_container
    from labpour.vision.data import level_renders
    from labpour.vision.generate import vessel_volume_ml
    from labpour.vision.inference import VolumeEstimator, lve_planes_of, read_manifest
    from labpour.vision.level import data as level_data

    manifest = read_manifest(models_dir)
    maker = manifest["sha256"]["sde"] if source == "processed" else "ground-truth"
    stems = level_data.complete_stems(root, split)
    key = hashlib.sha1(json.dumps([maker, root.name, split, [s.name for s in stems]]).encode()).hexdigest()[:12]
    path = cache / f"lve-maps-{root.name}-{split}-{source}-{key}.npz"
    if not path.is_file():
        from tqdm import tqdm

        sde = VolumeEstimator(models_dir) if source == "processed" else None  # loaded only when not cached yet
        planes, volumes, vessel_volumes, vessels = [], [], [], []
        for stem in tqdm(stems, desc=f"{source} maps {root.name} {split}", unit="sample"):
            if sde is not None:
                rgb, meta = level_data.read_sample(stem)
                k = meta["intrinsics"]
                planes.append(sde.lve_planes(sde.segment(rgb, (k["fx"], k["fy"], k["cx"], k["cy"]))))
            else:  # the ground truth alone: no image to read or warp
                masks, depths, _roi, meta = level_renders.read_ground_truth(stem, TRAIN_SIZE)
                pair = ("vessel", "liquid")
                planes.append(
                    lve_planes_of(
                        np.stack([masks[k] for k in pair]), np.stack([depths[k] for k in pair]), manifest["lve_input_hw"]
                    )
                )
            volumes.append(meta["volume_ml"])
            vessel_volumes.append(vessel_volume_ml(get_container(meta["vessel"])))
            vessels.append(meta["vessel"])
        cache.mkdir(parents=True, exist_ok=True)
        np.savez(
            path,
            planes=np.stack(planes).astype(np.float16),
            volume=np.asarray(volumes, np.float32),
            vessel_volume=np.asarray(vessel_volumes, np.float32),
            vessels=np.asarray(vessels),
        )
    with np.load(path, allow_pickle=False) as z:
        planes = z["planes"].astype(np.float32)
        maps = planes[:, :2] if variant == "masks" else planes[:, 2:]
        return LVEArrays(np.ascontiguousarray(maps), z["volume"], z["vessel_volume"], [str(v) for v in z["vessels"]])


def _lve_arrays(root: Path, split: str, source: str, variant: str, cache: Path, models_dir: Path) -> LVEArrays:
    from labpour.vision.level import data as level_data

    if level_data.complete_stems(root):
        return _level_lve_arrays(root, split, source, variant, cache, models_dir)
    folders = split_folders(root, split)
    maps: list[NDArray[np.float32]] = []
    volumes: list[float] = []
    vessel_volumes: list[float] = []
    vessels: list[str] = []
    for folder in folders:
        sample = lablv.read_sample(folder, processed=(source == "processed"))
        if sample.vessel_mask is None or sample.liquid_mask is None or sample.vessel_depth is None or sample.liquid_depth is None:
            continue
        t = lve_inputs(
            variant,
            torch.from_numpy(sample.vessel_mask)[None],
            torch.from_numpy(sample.liquid_mask)[None],
            torch.from_numpy(sample.vessel_depth)[None],
            torch.from_numpy(sample.liquid_depth)[None],
        )
        maps.append(F.interpolate(t, size=LVE_INPUT_HW, mode="bilinear", align_corners=False)[0].numpy())
        volumes.append(math.nan if sample.volume_ml is None else sample.volume_ml)
        vessel_volumes.append(math.nan if sample.vessel_volume_ml is None else sample.vessel_volume_ml)
        vessels.append(sample.vessel or "?")
    if not maps:
        return LVEArrays(np.zeros((0, 2, *LVE_INPUT_HW), np.float32), np.zeros(0, np.float32), np.zeros(0, np.float32), [])
    return LVEArrays(
        np.stack(maps).astype(np.float32), np.asarray(volumes, np.float32), np.asarray(vessel_volumes, np.float32), vessels
    )


# Floor (mL) of the relative loss's denominator: a 3 mL sample 2 mL off weighs like a 0.8 % error at
# 500 mL, not a 67 % one, so the tubes' smallest fills do not drown the rest.
RELATIVE_LOSS_FLOOR_ML = 20.0

# After each epoch the training figures come from an even subset of this many samples: scoring every one cost a
# third of an epoch on the ground-truth sets.
TRAIN_SCORED_SAMPLES = 512


def lve_loss(pred_ml: torch.Tensor, true_ml: torch.Tensor, kind: str) -> torch.Tensor:
    """``mse``: the paper's MSE (on volume / 100 mL). ``relative``: the MSE of the error relative to the
    true volume (floored), which is what MAPE scores; MSE lets a 10 mL error on a 15 mL tube count
    for nothing beside the large bottles."""
    if kind == "mse":
        return F.mse_loss(pred_ml / 100.0, true_ml / 100.0)
    if kind == "relative":
        return torch.mean(((pred_ml - true_ml) / (true_ml + RELATIVE_LOSS_FLOOR_ML)) ** 2)
    raise ValueError(f"unknown LVE loss {kind!r}")


@torch.no_grad()
def predict_lve(
    model: LVE, maps: NDArray[np.float32], vessel_volume: NDArray[np.float32], batch: int = 64
) -> NDArray[np.float32]:
    model.eval()
    preds: list[NDArray[np.float32]] = []
    for i in range(0, len(maps), batch):
        v = torch.from_numpy(vessel_volume[i : i + batch]) if model.variant == "depth_volume" else None
        preds.append(model(torch.from_numpy(maps[i : i + batch]), v).numpy())
    return np.concatenate(preds) if preds else np.zeros(0, np.float32)


def train_lve(args: argparse.Namespace) -> dict[str, object]:
    _threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(args.seed)

    def arrays(root: Path, split: str, source: str) -> LVEArrays:
        return _lve_arrays(Path(root), split, source, args.variant, out, args.models)

    train = _concatenate([arrays(root, "train", args.source) for root in args.data])
    tests = {Path(root).name: arrays(root, "test", args.test_source or args.source) for root in args.data}
    test = _concatenate(list(tests.values()))
    n = len(train.volume)
    if n == 0:
        raise SystemExit("no training samples with maps (run `process` first, or use --source gt)")
    model = LVE(args.variant)
    initialisation = "random"
    if args.init:
        initialise(model, Path(args.init))
        initialisation = f"continued from {args.init}"
    optimizer = torch.optim.Adam(model.parameters(), lr=args.lr)
    steps_per_epoch = math.ceil(n / args.batch_size)
    scheduler = LambdaLR(optimizer, warmup_cosine(args.epochs * steps_per_epoch)) if args.schedule == "cosine" else None
    ckpt_path = out / "checkpoint.pt"
    state = _resume(ckpt_path, model, optimizer, args.restart, scheduler, steps_per_epoch)
    if state.epoch:
        print(f"resumed after epoch {state.epoch}", flush=True)
    from tqdm import tqdm

    started = time.perf_counter()
    budget_s = args.max_minutes * 60 if args.max_minutes else float("inf")
    maps_t, vol_t, vv_t = (torch.from_numpy(a) for a in (train.maps, train.volume, train.vessel_volume))
    mirror_rng = torch.Generator().manual_seed(args.seed + 7919 * (state.epoch + 1))
    scored = np.linspace(0, n - 1, min(n, TRAIN_SCORED_SAMPLES)).round().astype(int)
    while state.epoch < args.epochs:
        t0 = time.perf_counter()
        model.train()
        order = torch.randperm(n, generator=torch.Generator().manual_seed(args.seed + state.epoch))
        total = 0.0
        done = 0
        bar = tqdm(range(0, n, args.batch_size), desc=f"lve-{args.variant} epoch {state.epoch + 1}", unit="batch")
        for i in bar:
            idx = order[i : i + args.batch_size]
            if len(idx) < 2:
                continue  # batch norm needs two samples
            maps = maps_t[idx]
            if args.mirror:  # a mirrored view holds the same volume
                flip = torch.rand(len(idx), generator=mirror_rng) < 0.5
                maps = torch.where(flip[:, None, None, None], maps.flip(-1), maps)
            pred = model(maps, vv_t[idx] if args.variant == "depth_volume" else None)
            loss = lve_loss(pred, vol_t[idx], args.loss)
            optimizer.zero_grad(set_to_none=True)
            torch.autograd.backward(loss)
            optimizer.step()
            if scheduler is not None:
                scheduler.step()
            total += float(loss) * len(idx)
            done += len(idx)
            if time.perf_counter() - started > budget_s:
                break  # the time budget ends the run inside an epoch too
        record: dict[str, float] = {
            "epoch": state.epoch + 1,
            f"train_loss_{args.loss}": total / max(done, 1),
            "samples_this_epoch": done,
            "lr": optimizer.param_groups[0]["lr"],
        }
        pred_train = predict_lve(model, train.maps[scored], train.vessel_volume[scored])
        record.update({f"train_{k}": v for k, v in M.volume_metrics(train.volume[scored], pred_train).items()})
        if len(test.volume):
            pred_test = predict_lve(model, test.maps, test.vessel_volume)
            record.update({f"test_{k}": v for k, v in M.volume_metrics(test.volume, pred_test).items()})
        state.history.append(record)
        state.epoch += 1
        state.train_seconds += time.perf_counter() - t0
        print(json.dumps(record), flush=True)
        _checkpoint(ckpt_path, model, optimizer, state, args, scheduler)
        if time.perf_counter() - started > budget_s:
            print(f"time budget reached after epoch {state.epoch}")
            break
    torch.save(model.state_dict(), out / f"lve_{args.variant}.pt")
    pred_test = predict_lve(model, test.maps, test.vessel_volume)
    overall = M.volume_metrics(test.volume, pred_test)
    by_container = M.per_container(test.volume, pred_test, test.vessels)
    by_folder = {
        name: M.volume_metrics(part.volume, predict_lve(model, part.maps, part.vessel_volume)) for name, part in tests.items()
    }
    title = f"LVE {args.variant} on {args.source} maps, held-out test split"
    table = M.markdown_table(overall, by_container, title)
    (out / "results.md").write_text(table)
    if len(test.volume):
        M.save_scatter(test.volume, pred_test, test.vessels, out / "scatter.png", title)
        M.save_table_png(table, out / "results_table.png")
    M.save_curves(
        state.history, out / "lve_curves.png", ["test_rmse_ml", "train_rmse_ml", "test_mape_pct"], f"LVE {args.variant}"
    )
    _save_json(out / "history.json", state.history)
    summary: dict[str, object] = {
        "model": f"LVE/{args.variant}",
        "source": args.source,
        "test_source": args.test_source or args.source,
        "mirror": args.mirror,
        "loss": args.loss,
        "epochs_done": state.epoch,
        "train_samples": n,
        "test_samples": int(len(test.volume)),
        "train_minutes": state.train_seconds / 60,
        "test_metrics": overall,
        "per_container": by_container,
        "test_by_folder": by_folder,
        "within_container_r": M.within_container_correlation(test.volume, pred_test, test.vessels),
        "seed": args.seed,
        "lr": args.lr,
        "schedule": args.schedule,
        "batch_size": args.batch_size,
        "data": [str(p) for p in args.data],
        "machine": machine(threads=torch.get_num_threads()),
        "initialisation": initialisation,
    }
    _save_json(out / "metrics.json", summary)
    write_model_card(out / "MODEL_CARD.md", summary, overall, by_container)
    if args.export is not None:
        from labpour.vision.export import replace_lve

        quantiles, coverage = M.ratio_interval(test.volume, pred_test)
        shipped = replace_lve(
            Path(args.export),
            model,
            args.variant,
            {
                "ratio_quantiles_5_95": quantiles,
                "coverage_on_other_half": coverage,
                "rmse_ml": overall["rmse_ml"],
                "mape_pct": overall["mape_pct"],
                "within_container_r": summary["within_container_r"],
                "held_out": {name: metrics["mape_pct"] for name, metrics in by_folder.items()},
                "trained_on": [str(p) for p in args.data],
            },
        )
        print(f"exported {shipped}", flush=True)
    return summary


def write_model_card(
    path: Path,
    summary: dict[str, object],
    test_metrics: dict[str, float],
    per_container: dict[str, dict[str, float]] | None = None,
) -> None:
    """``summary`` as a list; with ``per_container``, the held-out table of ``test_metrics`` and it."""
    lines = [f"# Model card: {summary['model']}", "", "Trained by `python -m labpour.vision.train` on this machine's CPU.", ""]
    for key, value in summary.items():
        if key in {"per_container"}:
            continue
        lines.append(f"- **{key}**: {json.dumps(value, default=float) if isinstance(value, dict | list) else value}")
    if per_container:
        lines += ["", M.markdown_table(test_metrics, per_container, "Held-out test split")]
    path.write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Train the vision models")
    sub = parser.add_subparsers(dest="command", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--data", type=Path, action="append", default=[], help="LabLiquidVolume root or level render folder")
    common.add_argument("--out", type=Path, required=False)
    common.add_argument("--threads", type=int, default=2)
    common.add_argument("--seed", type=int, default=0)
    common.add_argument("--backbone", default="mobilenet_v3_large")
    p = sub.add_parser("sde", parents=[common])
    p.add_argument("--transproteus", type=Path, action="append", default=[])
    p.add_argument("--labpics", type=Path, action="append", default=[])
    p.add_argument("--epochs", type=int, default=8)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--weight-decay", type=float, default=4e-5)
    p.add_argument(
        "--silog-lambda", type=float, default=SILOG_LAMBDA, help="Eigen's λ (1: fully scale-invariant, 0: plain log-depth MSE)"
    )
    p.add_argument(
        "--liquid-height-weight",
        type=float,
        default=0.0,
        help="weight of the liquid-vs-vessel log-depth gap loss (0: the paper's loss alone)",
    )
    p.add_argument("--max-minutes", type=float, default=None)
    p.add_argument("--eval-limit", type=int, default=120, help="test samples scored after each epoch")
    p.add_argument("--final-eval", action="store_true", help="score the whole test split at the end")
    p.add_argument("--workers", type=int, default=0)
    p.add_argument("--crop", default="192x256", help="random training crop HxW ('' for whole images)")
    p.add_argument("--restart", action="store_true", help="ignore an existing checkpoint")
    p.add_argument("--init", type=Path, default=None, help="start from these weights (.pt or a shipped .onnx)")
    p.add_argument(
        "--export", type=Path, default=None, help="models folder: replace its SDE (a new version: retrain its LVEs after)"
    )
    p = sub.add_parser("process", parents=[common])
    p.add_argument("--sde", type=Path, required=True)
    p.add_argument("--overwrite", action="store_true")
    p = sub.add_parser("lve", parents=[common])
    p.add_argument("--variant", choices=["depth", "depth_volume", "masks"], default="depth")
    p.add_argument("--source", choices=["processed", "gt"], default="processed", help="maps trained on")
    p.add_argument("--test-source", choices=["processed", "gt"], default=None, help="maps scored on (default: --source)")
    p.add_argument("--models", type=Path, default=MODELS_DIR, help="models folder whose SDE makes the processed maps")
    p.add_argument("--mirror", action="store_true", help="mirror half of each batch's maps (left-right)")
    p.add_argument("--loss", choices=["mse", "relative"], default="mse", help="mse: the paper's; relative: see lve_loss")
    p.add_argument("--epochs", type=int, default=200)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument(
        "--schedule",
        choices=["constant", "cosine"],
        default="constant",
        help="constant: the paper's; cosine: warm-up, then down to 5 %% of --lr over --epochs (saved in the checkpoint)",
    )
    p.add_argument("--max-minutes", type=float, default=None)
    p.add_argument("--restart", action="store_true")
    p.add_argument("--init", type=Path, default=None, help="start from these weights (.pt or a shipped .onnx)")
    p.add_argument(
        "--export", type=Path, default=None, help="models folder: replace this variant's ONNX and manifest entry there"
    )
    args = parser.parse_args(argv)
    if not args.data:
        parser.error("--data is required")
    result: dict[str, object] | dict[str, int]
    if args.command == "sde":
        args.out = args.out or Path("var/vision/runs/sde")
        result = train_sde(args)
    elif args.command == "process":
        result = process(args)
    else:
        args.out = args.out or Path(f"var/vision/runs/lve_{args.variant}")
        result = train_lve(args)
    print(json.dumps(result, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
