"""Retrain and re-ship the vision models end to end: ``python -m labpour.vision.retrain``.

Steps (each resumable; finished steps are skipped when their outputs exist, unless ``--force``):

1. ``generate``: synthetic LabLiquidVolume data (``--count`` samples; skip with ``--skip-generate``);
2. ``sde``: train the SDE (``--sde-epochs``, at most ``--sde-minutes``);
3. ``process``: write the SDE's outputs into every sample folder;
4. ``lve``: train the three LVE variants on those outputs (``--lve-epochs``, ``--lve-minutes`` each);
5. ``export``: ONNX files with float16 weights into the service's models folder;
6. ``evaluate``: the served models on the held-out test split, interval calibration into the
   manifest, and ``MODEL_CARD.md`` beside the weights.

Long: run it in the background with ``nice``; progress goes to the terminal and to each run folder.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from labpour.vision import evaluate as evaluate_cli
from labpour.vision import export as export_cli
from labpour.vision import generate as generate_cli
from labpour.vision import train as train_cli
from labpour.vision.inference import MODELS_DIR, read_manifest
from labpour.vision.training.data import TRAIN_SIZE

VARIANTS = ("depth", "depth_volume", "masks")


def write_shipped_card(models_dir: Path, runs: Path, evaluation: Path, data: Path) -> None:
    """``MODEL_CARD.md`` beside the shipped weights: data, seeds, training time, held-out metrics."""
    manifest = read_manifest(models_dir)
    lines = [
        "# Model card: LabPour vision models",
        "",
        f"Version `{manifest['version']}`; files: " + ", ".join(f"`{v}`" for v in manifest["files"].values()) + ".",
        "Weights are stored as float16 inside the ONNX files and computed in float32 by ONNX Runtime.",
        "",
        "## Training data",
        "",
    ]
    summary_path = data / "generate_summary.json"
    split_path = data / "split.json"
    if split_path.is_file():
        split = json.loads(split_path.read_text())
        lines.append(
            f"Synthetic LabLiquidVolume-format renders (`python -m labpour.vision.generate`, base seed 1000): "
            f"{len(split['train'])} training and {len(split['test'])} held-out test images "
            "(test = every tenth block of twelve, one per container; never trained on)."
        )
    if summary_path.is_file():
        lines.append(f"Last generation run: `{summary_path.read_text().strip()}`.")
    lines += ["", "## Training runs (this machine's CPU)", ""]
    for name in ["sde", *[f"lve_{v}" for v in VARIANTS]]:
        path = runs / name / "metrics.json"
        if path.is_file():
            m = json.loads(path.read_text())
            lines.append(
                f"- **{m['model']}**: {m['epochs_done']} epochs, {m['train_minutes']:.1f} min, "
                f"{m['train_samples']} training samples, seed {m['seed']}, lr {m['lr']}, batch {m['batch_size']}, "
                f"initialisation {m['initialisation']}; test metrics in training: "
                f"{json.dumps({k: round(v, 4) for k, v in m['test_metrics'].items() if isinstance(v, float)})}"
            )
    if (evaluation / "evaluation.md").is_file():
        lines += [
            "",
            "## Served models on the held-out test split (`python -m labpour.vision.evaluate`)",
            "",
            (evaluation / "evaluation.md").read_text(),
        ]
    lines += [
        "",
        "## Limits",
        "",
        "Trained only on our synthetic renders: accuracy on real camera images is not measured here.",
        "The SDE started from random weights (no ImageNet weights can be downloaded on this machine).",
    ]
    (models_dir / "MODEL_CARD.md").write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=Path("var/vision/data/synthetic"))
    parser.add_argument("--runs", type=Path, default=Path("var/vision/runs"))
    parser.add_argument("--models", type=Path, default=MODELS_DIR)
    parser.add_argument("--count", type=int, default=5451)
    parser.add_argument("--spp", type=int, default=8)
    parser.add_argument("--skip-generate", action="store_true")
    parser.add_argument("--sde-epochs", type=int, default=8)
    parser.add_argument("--sde-minutes", type=float, default=None)
    parser.add_argument(
        "--sde-init",
        type=Path,
        default=None,
        help="start the SDE from these weights (e.g. the shipped sde.onnx) instead of random ones",
    )
    parser.add_argument(
        "--sde-silog-lambda",
        type=float,
        default=None,
        help="Eigen's λ for the SDE's depth loss (train's default: the paper's 0.5)",
    )
    parser.add_argument("--lve-epochs", type=int, default=30)
    parser.add_argument("--lve-minutes", type=float, default=None)
    parser.add_argument("--lve-variants", default=",".join(VARIANTS))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--force", action="store_true", help="redo steps whose outputs exist")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    t = ["--threads", str(args.threads)]
    if not args.skip_generate:
        generate_cli.main(["--out", str(args.data), "--count", str(args.count), "--spp", str(args.spp)])
    sde_dir = args.runs / "sde"
    if args.force or not (sde_dir / "sde.pt").is_file():
        extra = ["--max-minutes", str(args.sde_minutes)] if args.sde_minutes else []
        if args.sde_init:
            extra += ["--init", str(args.sde_init)]
        if args.sde_silog_lambda is not None:
            extra += ["--silog-lambda", str(args.sde_silog_lambda)]
        train_cli.main(["sde", "--data", str(args.data), "--out", str(sde_dir), "--epochs", str(args.sde_epochs), *extra, *t])
    from labpour.vision.models import SDE

    sde = SDE()
    sde.load_state_dict(torch.load(sde_dir / "sde.pt", weights_only=True))
    h, w = TRAIN_SIZE
    export_cli.export_model(
        sde, (torch.rand(1, 3, h, w) * 255,), sde_dir / "sde.onnx", ["rgb"], ["mask_logits", "log_depths"], {"rgb": {0: "batch"}}
    )
    train_cli.main(
        ["process", "--data", str(args.data), "--sde", str(sde_dir / "sde.onnx"), *t, *(["--overwrite"] if args.force else [])]
    )
    lve_weights: dict[str, Path] = {}
    for variant in args.lve_variants.split(","):
        out = args.runs / f"lve_{variant}"
        weights = out / f"lve_{variant}.pt"
        if args.force or not weights.is_file():
            extra = ["--max-minutes", str(args.lve_minutes)] if args.lve_minutes else []
            train_cli.main(
                [
                    "lve",
                    "--data",
                    str(args.data),
                    "--variant",
                    variant,
                    "--out",
                    str(out),
                    "--epochs",
                    str(args.lve_epochs),
                    *extra,
                    *t,
                ]
            )
        lve_weights[variant] = weights
    export_args = ["--sde", str(sde_dir / "sde.pt"), "--out", str(args.models)]
    for variant, weights in lve_weights.items():
        export_args += [f"--lve-{variant.replace('_', '-')}", str(weights)]
    export_cli.main(export_args)
    evaluation = args.runs / "eval"
    evaluate_cli.main(["--data", str(args.data), "--out", str(evaluation), "--models", str(args.models), "--calibrate"])
    write_shipped_card(args.models, args.runs, evaluation, args.data)
    print(f"retrain done in {(time.perf_counter() - started) / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
