"""ONNX export of trained models: ``python -m labpour.vision.export --sde RUN/sde.pt --lve-depth ... --out DIR``.

Weights are stored as float16 initializers, each followed by a ``Cast`` to float32: the files are
half the size (the repository's budget for shipped weights is 50 MB) while ONNX Runtime folds the
casts once at load and computes in float32. The same files are the torch fallback's weights
(:func:`load_torch_state` rebuilds a state dict from them), so one copy of the weights is shipped.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import onnx
    import torch

    from labpour.vision.models import LVEVariant

FP16_SUFFIX = "::fp16"
SDE_FILE, MANIFEST_FILE = "sde.onnx", "manifest.json"
LVE_FILES: dict[LVEVariant, str] = {"depth": "lve_depth.onnx", "depth_volume": "lve_depth_volume.onnx", "masks": "lve_masks.onnx"}


def _to_fp16_weights(model_proto: onnx.ModelProto) -> onnx.ModelProto:
    """The same model with float16 initializers, each followed by a Cast to float32."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    graph = model_proto.graph
    casts = []
    for init in list(graph.initializer):
        if init.data_type != TensorProto.FLOAT:
            continue
        array = numpy_helper.to_array(init)
        if array.size < 256:
            continue  # small tensors stay float32: no gain, and BN statistics keep their precision
        if np.abs(array).max(initial=0) > 65000:
            continue
        half = numpy_helper.from_array(array.astype(np.float16), init.name + FP16_SUFFIX)
        graph.initializer.remove(init)
        graph.initializer.append(half)
        casts.append(
            helper.make_node("Cast", [init.name + FP16_SUFFIX], [init.name], to=TensorProto.FLOAT, name=f"cast_{init.name}")
        )
    for node in reversed(casts):
        graph.node.insert(0, node)
    onnx.checker.check_model(model_proto)
    return model_proto


def export_model(
    model: torch.nn.Module,
    args: tuple[torch.Tensor, ...],
    path: Path,
    input_names: list[str],
    output_names: list[str],
    dynamic_axes: dict[str, dict[int, str]],
) -> None:
    import onnx
    import torch

    model.eval()
    tmp = path.with_suffix(".fp32.onnx")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model,
            args,
            str(tmp),
            input_names=input_names,
            output_names=output_names,
            dynamic_axes=dynamic_axes,
            opset_version=17,
            dynamo=False,
            do_constant_folding=False,
        )
    proto = _to_fp16_weights(onnx.load(str(tmp)))
    onnx.save(proto, str(path))
    tmp.unlink()


def load_torch_state(path: Path, model: torch.nn.Module) -> None:
    """Load ``model``'s parameters and buffers from an exported ONNX file (the torch fallback)."""
    import onnx
    import torch
    from onnx import numpy_helper

    proto = onnx.load(str(path))
    values = {init.name: numpy_helper.to_array(init) for init in proto.graph.initializer}
    for node in proto.graph.node:  # resolve the exporter's Identity aliases and our float16 casts
        if node.op_type in {"Identity", "Cast"} and node.input and node.input[0] in values:
            values[node.output[0]] = values[node.input[0]].astype(np.float32)
        elif node.op_type == "Constant":
            for attr in node.attribute:
                if attr.name == "value":
                    values[node.output[0]] = numpy_helper.to_array(attr.t)
    state = model.state_dict()
    missing = []
    for key, tensor in state.items():
        if key.endswith("num_batches_tracked"):
            continue
        if key not in values:
            missing.append(key)
            continue
        state[key] = torch.from_numpy(np.asarray(values[key], dtype=np.float32).reshape(tensor.shape).copy())
    if missing:
        raise ValueError(f"{path}: weights missing for {missing[:5]}…")
    model.load_state_dict(state)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def export_lve(lve: torch.nn.Module, variant: LVEVariant, path: Path) -> None:
    """One LVE variant as ONNX: inputs ``maps`` (and ``vessel_volume_ml`` for ``depth_volume``), output ``volume_ml``."""
    import torch

    from labpour.vision.models import LVE_INPUT_HW

    maps = torch.rand(2, 2, *LVE_INPUT_HW)
    inputs: tuple[torch.Tensor, ...] = (maps, torch.rand(2) * 500) if variant == "depth_volume" else (maps,)
    names = ["maps", "vessel_volume_ml"] if variant == "depth_volume" else ["maps"]
    export_model(lve, inputs, path, names, ["volume_ml"], {**{n: {0: "batch"} for n in names}, "volume_ml": {0: "batch"}})


def replace_lve(models_dir: Path, lve: torch.nn.Module, variant: LVEVariant, metrics: dict[str, object]) -> Path:
    """Write one retrained LVE variant into a models folder beside the others, update its manifest entry (file,
    hash, held-out metrics and interval calibration) and give the folder a new version (answers name it); the SDE
    and the other variants stay as they are."""
    path = models_dir / LVE_FILES[variant]
    export_lve(lve, variant, path)
    manifest_path = models_dir / MANIFEST_FILE
    manifest = json.loads(manifest_path.read_text())
    manifest["version"] = time.strftime("%Y%m%d-%H%M")
    key = f"lve_{variant}"
    manifest["files"][key] = path.name
    manifest["sha256"][key] = _sha256(path)
    manifest.setdefault("metrics", {})[variant] = metrics
    manifest_path.write_text(json.dumps(manifest, indent=1))
    return path


def export_sde(sde: torch.nn.Module, path: Path) -> None:
    """The SDE as ONNX: input ``rgb`` (N×3×H×W, 0–255, at the training size), outputs ``mask_logits`` and ``log_depths``."""
    import torch

    from labpour.vision.training.data import TRAIN_SIZE

    h, w = TRAIN_SIZE
    export_model(
        sde,
        (torch.rand(1, 3, h, w) * 255,),
        path,
        ["rgb"],
        ["mask_logits", "log_depths"],
        {"rgb": {0: "batch"}, "mask_logits": {0: "batch"}, "log_depths": {0: "batch"}},
    )


def replace_sde(models_dir: Path, sde: torch.nn.Module, backbone: str, metrics: dict[str, float]) -> Path:
    """Write a retrained SDE into a models folder and give the folder a new version. The LVE variants there were
    trained on the old SDE's maps: their entries stay until each is retrained (``train lve --export``)."""
    path = models_dir / SDE_FILE
    export_sde(sde, path)
    manifest_path = models_dir / MANIFEST_FILE
    manifest = json.loads(manifest_path.read_text())
    manifest["version"] = time.strftime("%Y%m%d-%H%M")
    manifest["backbone"] = backbone
    manifest["sha256"]["sde"] = _sha256(path)
    manifest.setdefault("metrics", {})["segmentation_depth"] = metrics
    manifest_path.write_text(json.dumps(manifest, indent=1))
    return path


def main(argv: list[str] | None = None) -> int:
    import torch

    from labpour.vision.models import LVE, LVE_INPUT_HW, SDE
    from labpour.vision.training.data import TRAIN_SIZE

    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--sde", type=Path, required=True)
    parser.add_argument("--backbone", default="mobilenet_v3_large")
    for variant in LVE_FILES:
        parser.add_argument(f"--lve-{variant.replace('_', '-')}", type=Path, default=None)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "models")
    parser.add_argument("--version", default=time.strftime("%Y%m%d-%H%M"))
    parser.add_argument(
        "--metrics", type=Path, default=None, help="JSON of held-out metrics and residual quantiles to put in the manifest"
    )
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    sde = SDE(args.backbone)
    sde.load_state_dict(torch.load(args.sde, weights_only=True))
    export_sde(sde, args.out / SDE_FILE)
    files: dict[str, str] = {"sde": SDE_FILE}
    for variant, filename in LVE_FILES.items():
        weights = getattr(args, f"lve_{variant}")
        if weights is None:
            continue
        lve = LVE(variant)
        lve.load_state_dict(torch.load(weights, weights_only=True))
        export_lve(lve, variant, args.out / filename)
        files[f"lve_{variant}"] = filename
    manifest = {
        "version": args.version,
        "backbone": args.backbone,
        "input_hw": list(TRAIN_SIZE),
        "lve_input_hw": list(LVE_INPUT_HW),
        "files": files,
        "sha256": {k: _sha256(args.out / v) for k, v in files.items()},
        "metrics": json.loads(args.metrics.read_text()) if args.metrics else {},
    }
    (args.out / MANIFEST_FILE).write_text(json.dumps(manifest, indent=1))
    sizes = {k: round((args.out / v).stat().st_size / 1e6, 2) for k, v in files.items()}
    print(json.dumps({"out": str(args.out), "sizes_mb": sizes, "total_mb": round(sum(sizes.values()), 2)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
