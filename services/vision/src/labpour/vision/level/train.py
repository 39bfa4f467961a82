"""Train, evaluate and export the level reader: ``python -m labpour.vision.level.train --data DIR --out RUN``.

Laid out like torchvision's ``references/``: :func:`train_one_epoch`, :func:`evaluate`, :func:`main`.
The strips of every sample are computed once and cached in the run folder (the training copies with
the assumed camera pose jittered, as a calibration error would: 0.3° and 1 mm); each epoch then
flips columns, permutes colour channels and adds noise. The checkpoint holds the model, the optimiser,
the LR scheduler and the history, so running the same command again resumes. The run folder gets
``history.json``, ``curves.png``, ``metrics.json``, ``results.md`` and ``scatter.png``; ``--export``
writes ``level.onnx`` and its entry in the package's ``manifest.json`` (with the interval calibration).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from labpour.render.camera import CameraPose, Intrinsics
from labpour.vision.level import data, strips
from labpour.vision.level.model import LevelEnsemble, LevelNet, LevelOptions
from labpour.vision.level.reading import IntervalCalibration, read_rows, volume_and_interval

STRIP_VERSION = 4
TARGET_SIGMA_ROWS = 1.0
ELEVATION_BANDS = ((30, 40), (40, 50), (50, 60), (60, 70))


def jittered_pose(pose: CameraPose, rng: np.random.Generator, rotation_deg: float, translation_m: float) -> CameraPose:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = math.radians(rng.normal(0.0, rotation_deg))
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rotation = np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k
    matrix = pose.camera_to_container.copy()
    matrix[:3, :3] = matrix[:3, :3] @ rotation
    matrix[:3, 3] += rng.normal(0.0, translation_m, 3)
    return CameraPose(matrix)


def build_strips(folder: Path, split: str, cache: Path, copies: int, seed: int) -> dict[str, Any]:
    """Strips, true rows and metadata of a split (cached: recomputed only when the samples change)."""
    from labpour.core.containers import get_container
    from labpour.vision.inference import VolumeEstimator, read_manifest

    stems = data.complete_stems(folder, split)
    rendered_with = data.folder_settings(folder)  # a folder rendered again another way must not reuse the strips
    sde_hash = read_manifest()["sha256"]["sde"]  # the strips carry its liquid probability: another SDE, other strips
    key = hashlib.sha1(
        json.dumps([STRIP_VERSION, folder.name, split, copies, seed, rendered_with, sde_hash, [s.name for s in stems]]).encode()
    ).hexdigest()[:12]
    path = cache / f"strips-{folder.name}-{split}-{key}.npz"  # two folders of as many samples must not share one
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            return {"x": z["x"], "row": z["row"], "metas": json.loads(str(z["metas"]))}
    rng = np.random.default_rng(seed)
    xs, rows, metas = [], [], []
    from tqdm import tqdm

    sde = VolumeEstimator()  # loaded only when the strips are not cached yet
    for stem in tqdm(stems, desc=f"strips {split}", unit="sample"):
        rgb, meta = data.read_sample(stem)
        container = get_container(meta["vessel"])
        pose = CameraPose(np.array(meta["camera_to_container"]))
        intrinsics = Intrinsics(**meta["intrinsics"])
        segmentation = sde.segment(rgb, (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy))
        for copy in range(copies):
            assumed = pose if copy == 0 else jittered_pose(pose, rng, 0.3, 0.001)
            strip = strips.extract_strip(
                rgb, container, assumed, intrinsics, segmentation.probabilities[1], segmentation.view_intrinsics
            )
            xs.append(strip.values)
            rows.append(float(strips.height_to_row(container, meta["fill_height_m"])))
            metas.append(
                {k: meta[k] for k in ("index", "vessel", "volume_ml", "fill_height_m", "elevation_deg", "distance_m")}
                | {"row_spacing_px": strip.row_spacing_px}
            )
    x, row = np.stack(xs).astype(np.float16), np.array(rows, np.float32)
    cache.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(f".{os.getpid()}.partial.npz")  # renamed whole: a reader never sees half a cache
    np.savez(partial, x=x, row=row, metas=json.dumps(metas))
    os.replace(partial, path)
    return {"x": x, "row": row, "metas": metas}


def soft_targets(rows: torch.Tensor) -> torch.Tensor:
    grid = torch.arange(strips.ROWS, dtype=torch.float32)[None, :]
    weights = torch.exp(-0.5 * ((grid - rows[:, None]) / TARGET_SIGMA_ROWS) ** 2)
    return weights / weights.sum(dim=1, keepdim=True)


def level_loss(logits: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    log_p = torch.log_softmax(logits, dim=1)
    cross_entropy = -(soft_targets(rows) * log_p).sum(dim=1).mean()
    expected = (log_p.exp() * torch.arange(strips.ROWS, dtype=torch.float32)[None, :]).sum(dim=1)
    return cross_entropy + 0.05 * (expected - rows).abs().mean()


def augment(x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    n = x.shape[0]
    flip = torch.rand(n, generator=generator) < 0.5
    x = torch.where(flip[:, None, None, None], x.flip(3), x)
    perm = torch.randperm(3, generator=generator)
    x = torch.cat([x[:, perm], x[:, 3:]], dim=1)
    noise = torch.randn(x[:, :3].shape, generator=generator) * 0.15 * torch.rand(n, 1, 1, 1, generator=generator)
    return torch.cat([x[:, :3] + noise * x[:, 3:4], x[:, 3:]], dim=1)  # the probability is left as the SDE gave it


def train_one_epoch(
    model: nn.Module,
    x: np.ndarray,
    rows: np.ndarray,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    batch_size: int,
    generator: torch.Generator,
) -> float:
    model.train()
    order = torch.randperm(len(x), generator=generator)
    total, count = 0.0, 0
    for start in range(0, len(x), batch_size):
        idx = order[start : start + batch_size].numpy()
        batch = augment(torch.from_numpy(x[idx].astype(np.float32)), generator)
        target = torch.from_numpy(rows[idx])
        loss = level_loss(model(batch), target)
        optimizer.zero_grad(set_to_none=True)
        torch.autograd.backward(loss)
        optimizer.step()
        scheduler.step()
        total += float(loss.detach()) * len(idx)
        count += len(idx)
    return total / count


@torch.no_grad()
def predict_logits(model: nn.Module, x: np.ndarray, batch_size: int = 256) -> np.ndarray:
    model.eval()
    out = []
    for i in range(0, len(x), batch_size):
        batch = torch.from_numpy(x[i : i + batch_size].astype(np.float32))
        out.append(((model(batch) + model(batch.flip(3))) / 2).numpy())  # as served: the strip and its mirror
    return np.concatenate(out)


def evaluate(
    logits: np.ndarray, rows: np.ndarray, metas: list[dict[str, Any]], calibration: IntervalCalibration | None = None
) -> dict[str, Any]:
    """Height and volume errors on a split; with ``calibration``, the interval's coverage too."""
    from labpour.core.containers import get_container

    if calibration is None:
        calibration = IntervalCalibration.fit(logits[0::2], rows[0::2])
    readings = [read_rows(v, calibration.temperature) for v in logits]
    records = []
    for reading, true_row, meta in zip(readings, rows, metas, strict=True):
        container = get_container(meta["vessel"])
        height, volume, low, high = volume_and_interval(container, reading)
        records.append(
            {
                **meta,
                "row_error": reading.row - float(true_row),
                "height_error_mm": (height - meta["fill_height_m"]) * 1e3,
                "predicted_ml": volume,
                "low_ml": low,
                "high_ml": high,
                "ape": abs(volume - meta["volume_ml"]) / meta["volume_ml"] * 100.0,
                "covered": low <= meta["volume_ml"] <= high,
                "ambiguous": reading.ambiguous,
            }
        )

    def summary(subset: list[dict[str, Any]]) -> dict[str, Any]:
        if not subset:
            return {"n": 0}
        ape = np.array([r["ape"] for r in subset])
        err = np.array([r["height_error_mm"] for r in subset])
        sharp = [r for r in subset if not r["ambiguous"]]
        return {
            "n": len(subset),
            "mape_pct": float(ape.mean()),
            "median_ape_pct": float(np.median(ape)),
            "height_mae_mm": float(np.abs(err).mean()),
            "height_bias_mm": float(err.mean()),
            "coverage_90": float(np.mean([r["covered"] for r in subset])),
            "not_flagged": len(sharp) / len(subset),
            "mape_not_flagged_pct": float(np.mean([r["ape"] for r in sharp])) if sharp else None,
        }

    result: dict[str, Any] = {
        "all": summary(records),
        "coverage_check_half": summary(records[1::2])["coverage_90"],
        "calibration": {"temperature": calibration.temperature},
    }
    result["by_vessel"] = {
        name: summary([r for r in records if r["vessel"] == name]) for name in sorted({r["vessel"] for r in records})
    }
    result["by_elevation"] = {
        f"{lo}-{hi}": summary([r for r in records if lo <= r["elevation_deg"] < hi]) for lo, hi in ELEVATION_BANDS
    }
    result["records"] = records
    return result


def _plots(run: Path, history: list[dict[str, Any]], metrics: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].plot([h["epoch"] for h in history], [h["train_loss"] for h in history])
    ax[0].set(xlabel="epoch", ylabel="training loss")
    ax[1].plot([h["epoch"] for h in history], [h["test_mape_pct"] for h in history])
    ax[1].set(xlabel="epoch", ylabel="held-out MAPE %")
    fig.tight_layout()
    fig.savefig(run / "curves.png", dpi=100)
    plt.close(fig)
    records = metrics["records"]
    fig, ax = plt.subplots(figsize=(5, 5))
    true = np.array([r["volume_ml"] for r in records])
    pred = np.array([r["predicted_ml"] for r in records])
    ax.loglog(true, pred, ".", alpha=0.6)
    ax.loglog([true.min(), true.max()], [true.min(), true.max()], "k--", lw=1)
    ax.set(xlabel="true volume mL", ylabel="estimated mL", title="held-out renders")
    fig.tight_layout()
    fig.savefig(run / "scatter.png", dpi=100)
    plt.close(fig)


def results_markdown(metrics: dict[str, Any], context: dict[str, Any]) -> str:
    lines = [
        "# Level reader: held-out renders",
        "",
        f"{context['date']} · commit {context['commit']} · {context['machine']} · data {context['data']}",
        "",
        "| subset | n | MAPE % | median APE % | height MAE mm | height bias mm | 90 % interval coverage "
        "| not flagged | MAPE of those % |",
        "|---|---|---|---|---|---|---|---|---|",
    ]

    def row(name: str, s: dict[str, Any]) -> str:
        if not s.get("n"):
            return f"| {name} | 0 | | | | | | | |"
        sharp = f"{s['mape_not_flagged_pct']:.2f}" if s["mape_not_flagged_pct"] is not None else "–"
        return (
            f"| {name} | {s['n']} | {s['mape_pct']:.2f} | {s['median_ape_pct']:.2f} | {s['height_mae_mm']:.2f} "
            f"| {s['height_bias_mm']:+.2f} | {s['coverage_90']:.2f} | {s['not_flagged']:.2f} | {sharp} |"
        )

    lines.append(row("all", metrics["all"]))
    lines += [row(f"elevation {k}°", v) for k, v in metrics["by_elevation"].items()]
    lines += [row(k, v) for k, v in metrics["by_vessel"].items()]
    lines += [
        "",
        "Interval: the central 90 % of the model's distribution at a softmax temperature "
        f"({metrics['calibration']['temperature']:.3f}) fitted on the even half of the held-out split; coverage on "
        f"the odd half {metrics['coverage_check_half']:.2f}. Flagged: a 90 % interval wider than a third of the "
        "height (answered with `low_confidence`).",
        "",
    ]
    return "\n".join(lines)


def run_context(data_dir: Path) -> dict[str, Any]:
    """When, by which commit of this code (not of the directory it was started from) and where; and the data."""
    from labpour.core.provenance import provenance

    return {**provenance(Path(__file__).parent, threads=torch.get_num_threads()), "data": str(data_dir)}


def export_onnx(model: nn.Module, path: Path) -> None:
    model.eval()
    example = torch.zeros(1, strips.CHANNELS, strips.ROWS, strips.COLUMNS)
    torch.onnx.export(
        model,
        (example,),
        str(path),
        input_names=["strips"],
        output_names=["row_logits"],
        dynamic_axes={"strips": {0: "batch"}, "row_logits": {0: "batch"}},
        opset_version=17,
        dynamo=False,
    )


def model_options(args: argparse.Namespace) -> LevelOptions:
    return LevelOptions(liquid_probability=not args.no_liquid_probability, column_stem=args.column_stem)


def train_member(
    args: argparse.Namespace, member: int, folder: Path, train_set: dict[str, Any], test_set: dict[str, Any]
) -> tuple[nn.Module, list[dict[str, Any]]]:
    """One ensemble member, seeded ``args.seed + member``; its checkpoint in ``folder`` makes it resumable."""
    seed = args.seed + member
    torch.manual_seed(seed)
    folder.mkdir(parents=True, exist_ok=True)
    model = LevelNet(options=model_options(args))
    optimizer = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    steps_per_epoch = math.ceil(len(train_set["x"]) / args.batch_size)
    scheduler = torch.optim.lr_scheduler.OneCycleLR(
        optimizer, max_lr=args.lr, total_steps=args.epochs * steps_per_epoch, pct_start=0.15
    )
    generator = torch.Generator().manual_seed(seed)
    history: list[dict[str, Any]] = []
    start_epoch = 0
    checkpoint_path = folder / "checkpoint.pt"
    if checkpoint_path.is_file():
        state = torch.load(checkpoint_path, weights_only=False)
        trained_as = LevelOptions(**state["options"]) if "options" in state else None
        if trained_as != model.options:
            raise SystemExit(f"{checkpoint_path} was trained as {trained_as}, not {model.options}: use another --out")
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        generator.set_state(state["generator"])
        history, start_epoch = state["history"], state["epoch"]
        print(f"member {member}: resumed after epoch {start_epoch}", flush=True)

    for epoch in range(start_epoch, args.epochs):
        started = time.perf_counter()
        loss = train_one_epoch(model, train_set["x"], train_set["row"], optimizer, scheduler, args.batch_size, generator)
        metrics = evaluate(predict_logits(model, test_set["x"]), test_set["row"], test_set["metas"])
        history.append(
            {
                "epoch": epoch + 1,
                "train_loss": loss,
                "test_mape_pct": metrics["all"]["mape_pct"],
                "test_height_mae_mm": metrics["all"]["height_mae_mm"],
                "seconds": time.perf_counter() - started,
            }
        )
        print(json.dumps({"member": member, **history[-1]}), flush=True)
        torch.save(
            {
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "generator": generator.get_state(),
                "history": history,
                "epoch": epoch + 1,
                "options": model.options.to_dict(),
                "args": vars(args),
            },
            checkpoint_path,
        )
    return model, history


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--data",
        type=Path,
        nargs="+",
        default=[Path("var/vision/level"), Path("var/vision/level-cell"), Path("var/vision/level-twin")],
        help="sample folders (python -m labpour.vision.level.data); every folder's held-out split is reported, "
        "one's calibrates the interval (--calibrate-on)",
    )
    parser.add_argument("--out", type=Path, default=Path("var/vision/runs/level"))
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--weight-decay", type=float, default=1e-3)
    parser.add_argument("--copies", type=int, default=3, help="strips per training sample (the first unjittered)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--members", type=int, default=3, help="ensemble members, seeded --seed, --seed + 1, ...")
    parser.add_argument(
        "--member",
        type=int,
        default=None,
        help="train only this member and stop (one process per member runs them side by side; a run without "
        "--member then finds them trained, and reports and exports the ensemble)",
    )
    parser.add_argument(
        "--prepare-only",
        action="store_true",
        help="build and cache the strips, then stop (before --member processes that would each build them)",
    )
    parser.add_argument(
        "--no-liquid-probability", action="store_true", help="the model does not read the SDE's liquid probability"
    )
    parser.add_argument(
        "--column-stem", action="store_true", help="a 2-D convolution over rows and columns before the row summary"
    )
    parser.add_argument(
        "--calibrate-on",
        default=None,
        help="name of the --data folder whose held-out split fits the interval's temperature (default: the first); "
        "the views of the camera the reader serves",
    )
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--export", type=Path, default=None, help="models folder to write level.onnx and manifest into")
    args = parser.parse_args(argv)
    if args.member is not None and not 0 <= args.member < args.members:
        parser.error(f"--member must be 0 to {args.members - 1} (--members {args.members})")
    if args.threads:
        torch.set_num_threads(args.threads)

    torch.manual_seed(args.seed)
    run: Path = args.out
    run.mkdir(parents=True, exist_ok=True)
    folders = [folder for folder in args.data if data.complete_stems(folder)]
    parts = [build_strips(folder, "train", run, args.copies, args.seed) for folder in folders]
    train_set = {"x": np.concatenate([p["x"] for p in parts]), "row": np.concatenate([p["row"] for p in parts])}
    tests = {folder.name: build_strips(folder, "test", run, 1, args.seed) for folder in folders}
    test_set = tests[folders[0].name]  # followed epoch by epoch
    calibrate_on = args.calibrate_on or folders[0].name
    if calibrate_on not in tests:
        parser.error(f"--calibrate-on {calibrate_on!r} is not one of the --data folders ({', '.join(tests)})")
    held_out = ", ".join(f"{name} {len(part['x'])}" for name, part in tests.items())
    print(f"train strips {len(train_set['x'])}, held-out {held_out}", flush=True)

    if args.prepare_only:
        return 0
    if args.member is not None:
        train_member(args, args.member, run / f"member-{args.member}", train_set, test_set)
        return 0
    members: list[nn.Module] = []
    history: list[dict[str, Any]] = []
    for member in range(args.members):
        model, member_history = train_member(args, member, run / f"member-{member}", train_set, test_set)
        members.append(model)
        history += [{"member": member, **record} for record in member_history]
    (run / "history.json").write_text(json.dumps(history, indent=1))
    model = LevelEnsemble(members)
    calibration_set = tests[calibrate_on]
    metrics = evaluate(predict_logits(model, calibration_set["x"]), calibration_set["row"], calibration_set["metas"])
    calibration = IntervalCalibration(metrics["calibration"]["temperature"])
    context = run_context(next(folder for folder in folders if folder.name == calibrate_on))
    report = results_markdown(metrics, context)
    others = {}
    for name, part in tests.items():
        if name == calibrate_on:
            continue
        others[name] = evaluate(predict_logits(model, part["x"]), part["row"], part["metas"], calibration)
        report += "\n" + results_markdown(others[name], run_context(Path(name))).replace(
            "# Level reader: held-out renders", f"## Held-out views of `{name}` (the interval as calibrated above)"
        )
    (run / "metrics.json").write_text(
        json.dumps(
            {k: v for k, v in metrics.items() if k != "records"}
            | context
            | {"others": {k: {m: v for m, v in o.items() if m != "records"} for k, o in others.items()}},
            indent=1,
        )
    )
    (run / "results.md").write_text(report)
    _plots(run, history, metrics)
    print(report)
    if args.export is not None:
        export_onnx(model, args.export / "level.onnx")
        manifest_path = args.export / "manifest.json"
        manifest = json.loads(manifest_path.read_text()) if manifest_path.is_file() else {}
        manifest["level"] = {
            "file": "level.onnx",
            "rows": strips.ROWS,
            "columns": strips.COLUMNS,
            "strip_version": STRIP_VERSION,
            "members": args.members,
            "model": model_options(args).to_dict(),
            "interval_calibration": metrics["calibration"],
            "held_out": {k: metrics["all"][k] for k in ("n", "mape_pct", "median_ape_pct", "height_mae_mm", "coverage_90")},
            "coverage_check_half": metrics["coverage_check_half"],
            **context,
        }
        manifest_path.write_text(json.dumps(manifest, indent=1))
        (args.export / "level_results.md").write_text(report)
        print(f"exported {args.export / 'level.onnx'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
