"""Accuracy of the served models on the held-out level renders: the geometry method beside the paper's.

For every held-out sample of each folder (``make vision-data`` builds them: ``var/vision/level`` for the whole
catalogue from 30–70°, ``level-cell`` for the cell's two containers from its mount, ``level-twin`` from the
twin camera's two sides), the image goes through the shipped models as served, in process (ONNX Runtime):

- **geometry**: the SDE's segmentation, then the level reader with the sample's camera pose and the named
  vessel (``LevelEstimator.estimate``); a view it refuses counts as not answered;
- **the paper's LVE variants**: the same segmentation's masks and depths (``VolumeEstimator.lve_planes``) into
  ``depth_volume`` (with the vessel's volume), ``depth`` and ``masks``, each with its served 90 % interval.

Per folder and method: MAPE, median and worst error, the 90 % interval's coverage and the mean within-container
correlation of estimate and truth (whether the estimate follows the fill). The SDE's masks are compared with the
ground truth warped to the SDE's view as its training reads it (``level_renders.read_ground_truth``: nearest
neighbour, scored inside the rendered part of the view), IoU per class.

``python -m bench.vision.bench_accuracy [--data DIR ...] [--limit N]`` prints the tables and writes
``bench/results/vision_accuracy.{md,json}`` (date, commit, machine). Folders that are missing are skipped, with
the reason printed.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.results import ResultLog
from labpour.core.containers import get_container
from labpour.render.camera import CameraPose, Intrinsics
from labpour.vision.data import level_renders
from labpour.vision.generate import vessel_volume_ml
from labpour.vision.inference import MODELS_DIR, VolumeEstimator
from labpour.vision.level import data as level_data
from labpour.vision.level.estimator import LevelEstimator, ViewProblem
from labpour.vision.training.metrics import within_container_correlation

DEFAULT_FOLDERS = (Path("var/vision/level"), Path("var/vision/level-cell"), Path("var/vision/level-twin"))
MASKS = level_data.MASK_NAMES


def mask_ious(predicted: np.ndarray, truth: dict[str, np.ndarray], roi: np.ndarray) -> list[float]:
    """IoU of the SDE's masks (its view) with the ground truth in that view, per class, inside the rendered
    part of the view (``roi``), as the SDE's training scores it."""
    ious = []
    for i, name in enumerate(MASKS):
        p, t = predicted[i] & roi, truth[name] & roi
        union = (p | t).sum()
        ious.append(float((p & t).sum() / union) if union else 1.0)
    return ious


def read_folder(folder: Path, sde: VolumeEstimator, level: LevelEstimator, limit: int | None) -> list[dict[str, Any]]:
    records = []
    stems = level_data.complete_stems(folder, "test")[:limit]
    for number, stem in enumerate(stems, 1):
        rgb, meta = level_data.read_sample(stem)
        masks, _depths, roi, _meta = level_renders.read_ground_truth(stem, sde.input_hw)
        container = get_container(meta["vessel"])
        intrinsics = Intrinsics(**meta["intrinsics"])
        seg = sde.segment(rgb, (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy))
        record: dict[str, Any] = {
            "sample": stem.name,
            "vessel": meta["vessel"],
            "true_ml": float(meta["volume_ml"]),
            "elevation_deg": float(meta["elevation_deg"]),
            "iou": mask_ious(seg.masks, masks, roi),
            # what the SDE's masks carry of the fill, whatever the LVE makes of them
            "liquid_to_vessel_pixels": float(seg.masks[1].sum() / max(int(seg.masks[0].sum()), 1)),
        }
        try:
            est = level.estimate(rgb, container, CameraPose(np.array(meta["camera_to_container"])), intrinsics, seg)
        except ViewProblem as problem:
            record["geometry"] = {"answered": False, "reason": problem.kind}
        else:
            record["geometry"] = {
                "answered": True,
                "volume_ml": est.volume_ml,
                "interval_ml": list(est.interval_ml),
                "low_confidence": est.low_confidence,
            }
        planes = sde.lve_planes(seg)
        for variant in sde.variants:
            volume = sde.lve_volume(variant, planes, vessel_volume_ml(container) if variant == "depth_volume" else None)
            record[variant] = {"answered": True, "volume_ml": volume, "interval_ml": list(sde.interval(variant, volume))}
        records.append(record)
        if number % 20 == 0 or number == len(stems):
            print(f"  {folder.name}: {number}/{len(stems)}", flush=True)
    return records


def summary(records: list[dict[str, Any]], method: str) -> dict[str, Any]:
    answered = [r for r in records if r[method]["answered"]]
    if not answered:
        return {"n": len(records), "answered": 0}
    true = np.array([r["true_ml"] for r in answered])
    pred = np.array([r[method]["volume_ml"] for r in answered])
    low = np.array([r[method]["interval_ml"][0] for r in answered])
    high = np.array([r[method]["interval_ml"][1] for r in answered])
    ape = np.abs(pred - true) / true * 100
    return {
        "n": len(records),
        "answered": len(answered),
        "mape_pct": float(ape.mean()),
        "median_ape_pct": float(np.median(ape)),
        "worst_error_ml": float(np.abs(pred - true).max()),
        # a variant without a calibrated interval answers it as the point itself
        "coverage_90": float(np.mean((low <= true) & (true <= high))) if (high > low).any() else None,
        "within_container_r": within_container_correlation(true, pred, [r["vessel"] for r in answered]),
        "flagged": sum(bool(r[method].get("low_confidence")) for r in answered),
    }


def summary_cells(s: dict[str, Any], *, with_correlation: bool) -> list[str]:
    """A :func:`summary` as table cells: answered, MAPE, median, worst, coverage, [within-container r,] flagged."""
    if not s["answered"]:
        return [f"0/{s['n']}"] + [""] * (6 if with_correlation else 5)
    coverage = "none" if s["coverage_90"] is None else f"{s['coverage_90']:.2f}"
    correlation = [f"{s['within_container_r']:.2f}"] if with_correlation else []
    return [
        f"{s['answered']}/{s['n']}",
        f"{s['mape_pct']:.1f}",
        f"{s['median_ape_pct']:.1f}",
        f"{s['worst_error_ml']:.1f}",
        coverage,
        *correlation,
        str(s["flagged"]),
    ]


def table_row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


FILL_BANDS = ((0.0, 0.15), (0.15, 0.5), (0.5, 1.01))  # of the vessel's capacity


def by_fill(records: list[dict[str, Any]], method: str) -> dict[str, dict[str, Any]]:
    """The method's summary per band of true fill (fraction of capacity)."""
    bands = {}
    for lo, hi in FILL_BANDS:
        subset = [r for r in records if lo <= r["true_ml"] / get_container(r["vessel"]).capacity_ml < hi]
        bands[f"{lo * 100:.0f}-{min(hi, 1.0) * 100:.0f} %"] = summary(subset, method) if subset else {"n": 0, "answered": 0}
    return bands


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, action="append", help="level sample folder (repeatable)")
    parser.add_argument("--limit", type=int, default=None, help="at most this many held-out samples per folder")
    parser.add_argument("--models", type=Path, default=MODELS_DIR, help="models folder (manifest.json and ONNX files)")
    args = parser.parse_args(argv)
    folders = list(args.data or DEFAULT_FOLDERS)
    sde = VolumeEstimator(args.models)
    level = LevelEstimator(args.models)
    methods = ["geometry", *sde.variants]
    log = ResultLog("vision_accuracy", "Held-out level renders: the geometry method beside the paper's LVE variants")
    started = time.perf_counter()
    results: dict[str, Any] = {"models": {"sde_lve": sde.version, "level": level.version}, "folders": {}}
    for folder in folders:
        if not level_data.complete_stems(folder, "test"):
            print(f"{folder}: no held-out samples (run `make vision-data`); skipped")
            continue
        records = read_folder(folder, sde, level, args.limit)
        ious = np.array([r["iou"] for r in records])
        results["folders"][folder.name] = {
            "methods": {m: summary(records, m) for m in methods},
            "geometry_by_fill": by_fill(records, "geometry"),
            "mask_iou": dict(zip(MASKS, ious.mean(axis=0).tolist(), strict=True)),
            "pixel_ratio_within_container_r": within_container_correlation(
                np.array([r["true_ml"] for r in records]),
                np.array([r["liquid_to_vessel_pixels"] for r in records]),
                [r["vessel"] for r in records],
            ),
            "records": records,
        }
    if not results["folders"]:
        print("no held-out samples in any folder: nothing measured, no result file written")
        return 0
    log.print(f"shipped models: SDE + LVE {sde.version}, level reader {level.version}; {time.perf_counter() - started:.0f} s")
    log.print("")
    log.print(
        "| folder | method | answered | MAPE % | median APE % | worst error mL | 90 % coverage | within-container r | flagged |"
    )
    log.print("|---|---|---|---|---|---|---|---|---|")
    for name, folder_result in results["folders"].items():
        for method, s in folder_result["methods"].items():
            log.print(table_row([name, method, *summary_cells(s, with_correlation=True)]))
    log.print("")
    log.print("The geometry method by true fill (fraction of the vessel's capacity):")
    log.print("")
    log.print("| folder | fill | answered | MAPE % | median APE % | worst error mL | 90 % coverage | flagged |")
    log.print("|---|---|---|---|---|---|---|---|")
    for name, folder_result in results["folders"].items():
        for band, s in folder_result["geometry_by_fill"].items():
            log.print(table_row([name, band, *summary_cells(s, with_correlation=False)]))
    log.print("")
    log.print("SDE masks against the ground truth (IoU in the SDE's view, mean over the held-out images), and the")
    log.print("within-container correlation of the true volume with the liquid mask's pixels over the vessel mask's")
    log.print("(how much of the fill the SDE's masks carry, whatever the LVE reads from them):")
    log.print("")
    log.print("| folder | vessel | liquid | opening | mean | liquid/vessel pixels r |")
    log.print("|---|---|---|---|---|---|")
    for name, folder_result in results["folders"].items():
        iou = folder_result["mask_iou"]
        mean = float(np.mean(list(iou.values())))
        ratio_r = folder_result["pixel_ratio_within_container_r"]
        log.print(f"| {name} | {iou['vessel']:.3f} | {iou['liquid']:.3f} | {iou['opening']:.3f} | {mean:.3f} | {ratio_r:.2f} |")
    log.write()
    log.write_json(results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
