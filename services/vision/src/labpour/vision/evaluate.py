"""Evaluate the exported (served) models on the held-out test split: ``python -m labpour.vision.evaluate``.

Runs the same :class:`~labpour.vision.inference.VolumeEstimator` the service runs (ONNX Runtime,
float16-stored weights) on every test sample of a LabLiquidVolume-format folder with ground truth
and writes into ``--out``: ``evaluation.json``, ``evaluation.md`` (per-class IoU, scale-invariant log
RMSE, volume RMSE/MAPE/R² overall and per container for each LVE variant), scatter plots and table
PNGs. ``--calibrate`` also stores the 90 % interval's ratio quantiles in the models' manifest:
they are fitted on the even-numbered test samples and their coverage is reported on the odd ones.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypedDict

import numpy as np

from labpour.vision.data import lablv
from labpour.vision.inference import MODELS_DIR, VolumeEstimator
from labpour.vision.training import metrics as M
from labpour.vision.training.data import split_names


class VariantReport(TypedDict):
    overall: dict[str, float]
    per_container: dict[str, dict[str, float]]
    vessel_found_rate: float | None


class IntervalCalibration(TypedDict):
    """The 90 % interval's ratio quantiles (true / predicted), as the served estimator reads them from the manifest."""

    ratio_quantiles_5_95: list[float]
    coverage_on_other_half: float | None
    rmse_ml: float
    mape_pct: float


class EvaluationReport(TypedDict):
    """``evaluation.json``."""

    models: object  # the manifest's version
    samples: int
    segmentation_depth: dict[str, float]
    median_sde_ms: float | None
    depth: VariantReport
    depth_volume: VariantReport
    interval_calibration: dict[str, IntervalCalibration]


@dataclass
class VariantRows:
    """One LVE variant's per-sample results."""

    true: list[float | None] = field(default_factory=list)
    pred: list[float] = field(default_factory=list)
    vessel: list[str] = field(default_factory=list)
    found: list[bool] = field(default_factory=list)


def evaluate(data: Path, out: Path, models_dir: Path, *, limit: int | None, calibrate: bool) -> EvaluationReport:
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    estimator = VolumeEstimator(models_dir)
    names = split_names(data, "test")
    folders = [f for f in lablv.sample_folders(data) if names is None or f.name in set(names)]
    if limit:
        folders = folders[:limit]
    meter = M.SegmentationDepthMeter(("vessel", "liquid", "opening"))
    rows = {variant: VariantRows() for variant in ("depth", "depth_volume")}
    sde_ms: list[float] = []
    for folder in tqdm(folders, desc="evaluate", unit="img"):
        sample = lablv.read_sample(folder)
        for variant, vessel_volume in (("depth", None), ("depth_volume", sample.vessel_volume_ml)):
            est = estimator.estimate(sample.rgb, vessel_volume_ml=vessel_volume, keep_maps=(variant == "depth"))
            rows[variant].true.append(sample.volume_ml)
            rows[variant].pred.append(est.volume_ml)
            rows[variant].vessel.append(sample.vessel or "?")
            rows[variant].found.append(est.vessel_found)
            if variant == "depth":
                sde_ms.append(est.timings_ms["sde_ms"])
                masks = [m for m in (sample.vessel_mask, sample.liquid_mask, sample.opening_mask) if m is not None]
                depths = [d for d in (sample.vessel_depth, sample.liquid_depth, sample.opening_depth) if d is not None]
                if len(masks) != 3 or len(depths) != 3 or est.log_depths is None:
                    raise SystemExit(f"{folder}: evaluation needs samples with every mask and depth")
                pred_masks = np.stack([est.masks[k] for k in ("vessel", "liquid", "opening")])[None]
                pred_depths = est.log_depths[None]  # scored inside the true masks, as in training
                true_masks = np.stack(masks)[None]
                true_depths = np.stack(depths)[None]
                if true_masks.shape[-2:] != pred_masks.shape[-2:]:
                    raise SystemExit("evaluation expects samples at the models' input size")
                meter.add(
                    pred_masks,
                    true_masks,
                    np.ones((1, 3)),
                    np.ones((1, *true_masks.shape[-2:])),
                    pred_depths,
                    true_depths,
                    np.ones((1, 3)),
                )
    segmentation_depth = meter.result()
    md = [f"## Held-out test split ({len(folders)} samples of {data})", "", "| metric | value |", "|---|---|"]
    md += [f"| {k} | {v:.4f} |" for k, v in segmentation_depth.items()]
    md.append("")
    calibration: dict[str, IntervalCalibration] = {}
    variants: dict[str, VariantReport] = {}
    for variant, r in rows.items():
        true, pred = np.asarray(r.true, float), np.asarray(r.pred, float)
        overall = M.volume_metrics(true, pred)
        by = M.per_container(true, pred, r.vessel)
        variants[variant] = VariantReport(
            overall=overall, per_container=by, vessel_found_rate=float(np.mean(r.found)) if r.found else None
        )
        title = f"LVE {variant} (end to end: SDE → LVE)"
        table = M.markdown_table(overall, by, title)
        md.append(table)
        if len(true):
            M.save_scatter(true, pred, r.vessel, out / f"scatter_{variant}.png", title)
            M.save_table_png(table, out / f"table_{variant}.png")
            q, coverage = M.ratio_interval(true, pred)
            calibration[variant] = IntervalCalibration(
                ratio_quantiles_5_95=q, coverage_on_other_half=coverage, rmse_ml=overall["rmse_ml"], mape_pct=overall["mape_pct"]
            )
            md.append(
                f"90 % interval (ratio quantiles {q[0]:.3f}–{q[1]:.3f}, fitted on half the test split): "
                f"coverage on the other half {coverage:.2f}\n"
                if coverage is not None
                else ""
            )
    report = EvaluationReport(
        models=estimator.manifest.get("version"),
        samples=len(folders),
        segmentation_depth=segmentation_depth,
        median_sde_ms=float(np.median(sde_ms)) if sde_ms else None,
        depth=variants["depth"],
        depth_volume=variants["depth_volume"],
        interval_calibration=calibration,
    )
    (out / "evaluation.json").write_text(json.dumps(report, indent=1, default=float))
    (out / "evaluation.md").write_text("\n".join(md) + "\n")
    if calibrate:
        manifest_path = Path(models_dir) / "manifest.json"
        manifest = json.loads(manifest_path.read_text())
        manifest.setdefault("metrics", {}).update(calibration)
        manifest["metrics"]["segmentation_depth"] = report["segmentation_depth"]
        manifest_path.write_text(json.dumps(manifest, indent=1))
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=Path("var/vision/data/synthetic"))
    parser.add_argument("--out", type=Path, default=Path("var/vision/eval"))
    parser.add_argument("--models", type=Path, default=MODELS_DIR)
    parser.add_argument("--limit", type=int, default=None)
    parser.add_argument("--calibrate", action="store_true")
    args = parser.parse_args(argv)
    report = evaluate(args.data, args.out, args.models, limit=args.limit, calibrate=args.calibrate)
    print(json.dumps({"samples": report["samples"], "segmentation_depth": report["segmentation_depth"]}, default=float))
    print("depth", json.dumps(report["depth"]["overall"], default=float))
    print("depth_volume", json.dumps(report["depth_volume"]["overall"], default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
