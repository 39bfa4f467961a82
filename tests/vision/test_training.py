"""Training CLI, export and the served estimator, end to end on a tiny synthetic set."""

from __future__ import annotations

import itertools
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from labpour.vision.export import export_model, load_torch_state
from labpour.vision.inference import MODELS_DIR, VolumeEstimator
from labpour.vision.models import LVE


def test_lve_is_deterministic_in_eval_and_has_the_papers_shape():
    torch.manual_seed(0)
    model = LVE("depth_volume")
    maps, volume = torch.rand(4, 2, 160, 214), torch.full((4,), 300.0)
    model.eval()
    with torch.no_grad():
        first, second = model(maps, volume), model(maps, volume)
    assert torch.equal(first, second)  # dropout is off at inference
    assert model.fc1.in_features == 1920 and model.fc3.in_features == 512 + 256
    model.train()
    with torch.no_grad():
        assert not torch.equal(model(maps, volume), model(maps, volume))  # and on in training


def test_float16_onnx_export_matches_torch_and_feeds_the_torch_fallback(tmp_path):
    torch.manual_seed(1)
    lve = LVE("depth").eval()
    export_model(
        lve,
        (torch.rand(2, 2, 160, 214),),
        tmp_path / "lve.onnx",
        ["maps"],
        ["volume_ml"],
        {"maps": {0: "batch"}, "volume_ml": {0: "batch"}},
    )
    import onnxruntime as ort

    maps = np.random.default_rng(0).random((3, 2, 160, 214), dtype=np.float32)
    onnx_out = ort.InferenceSession(str(tmp_path / "lve.onnx")).run(None, {"maps": maps})[0]
    with torch.no_grad():
        torch_out = lve(torch.from_numpy(maps)).numpy()
    assert np.allclose(onnx_out, torch_out, rtol=0.02, atol=0.5)  # float16-stored weights
    restored = LVE("depth")
    load_torch_state(tmp_path / "lve.onnx", restored)
    with torch.no_grad():
        assert np.allclose(restored.eval()(torch.from_numpy(maps)).numpy(), onnx_out, rtol=1e-3, atol=1e-2)


@pytest.mark.slow
def test_retrain_pipeline_trains_exports_and_serves(tmp_path):
    data, runs, models = tmp_path / "data", tmp_path / "runs", tmp_path / "models"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "labpour.vision.generate",
            "--out",
            str(data),
            "--count",
            "30",
            "--method",
            "raster",
            "--spp",
            "1",
            "--no-progress",
        ],
        check=True,
        capture_output=True,
    )
    subprocess.run(
        [
            sys.executable,
            "-m",
            "labpour.vision.retrain",
            "--data",
            str(data),
            "--runs",
            str(runs),
            "--models",
            str(models),
            "--skip-generate",
            "--sde-epochs",
            "1",
            "--lve-epochs",
            "1",
            "--threads",
            "1",
        ],
        check=True,
        capture_output=True,
    )
    manifest = json.loads((models / "manifest.json").read_text())
    assert set(manifest["files"]) == {"sde", "lve_depth", "lve_depth_volume", "lve_masks"}
    assert "ratio_quantiles_5_95" in manifest["metrics"]["depth"]
    for run in ("sde", "lve_depth", "lve_depth_volume", "lve_masks"):
        assert (runs / run / "checkpoint.pt").is_file() and (runs / run / "MODEL_CARD.md").is_file()
    assert (runs / "lve_depth" / "scatter.png").is_file() and (runs / "lve_depth" / "results.md").is_file()
    assert (models / "MODEL_CARD.md").is_file()
    # Resume: the same SDE command with more epochs continues from the checkpoint.
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "labpour.vision.train",
            "sde",
            "--data",
            str(data),
            "--out",
            str(runs / "sde"),
            "--epochs",
            "2",
            "--threads",
            "1",
        ],
        check=True,
        capture_output=True,
        text=True,
    )
    assert "resumed at epoch 1" in out.stdout
    rgb = np.zeros((240, 320, 3), np.uint8)
    onnx_est, torch_est = VolumeEstimator(models, "onnx"), VolumeEstimator(models, "torch")
    a, b = onnx_est.estimate(rgb, vessel_volume_ml=300.0), torch_est.estimate(rgb, vessel_volume_ml=300.0)
    assert a.variant == b.variant == "depth_volume"
    assert abs(a.volume_ml - b.volume_ml) < 0.02 * max(1.0, abs(a.volume_ml)) + 0.5


def test_depth_metrics_report_the_scale_error_the_scale_invariant_one_forgives():
    """A depth map right in shape but 20 % too deep: the si-log RMSE is 0, the absolute log RMSE is not."""
    from labpour.vision.training.metrics import SegmentationDepthMeter

    true = np.full((1, 3, 8, 8), 0.4, np.float32)
    true[:, :, 2:6, 2:6] = 0.3
    pred_log = np.log(true * 1.2 + 1e-4)
    masks = np.ones((1, 3, 8, 8), bool)
    meter = SegmentationDepthMeter(("vessel", "liquid", "opening"))
    meter.add(masks, masks, np.ones((1, 3)), np.ones((1, 8, 8)), pred_log, true, np.ones((1, 3)))
    result = meter.result()
    assert result["mean_silog_rmse"] < 1e-3
    assert result["mean_log_rmse"] == pytest.approx(np.log(1.2), abs=1e-3)


def test_silog_lambda_sets_how_much_of_a_scale_error_the_depth_loss_forgives():
    from labpour.vision.models import scale_invariant_log_loss

    target = torch.full((2, 6, 6), 0.35)
    inside = torch.ones((2, 6, 6), dtype=torch.bool)
    shifted = torch.log(target + 1e-4) + 0.2  # every depth 22 % too deep
    assert float(scale_invariant_log_loss(shifted, target, inside, lam=1.0)) == pytest.approx(0.0, abs=1e-6)
    assert float(scale_invariant_log_loss(shifted, target, inside, lam=0.5)) == pytest.approx(0.5 * 0.04, rel=1e-3)
    assert float(scale_invariant_log_loss(shifted, target, inside, lam=0.0)) == pytest.approx(0.04, rel=1e-3)


def test_liquid_height_loss_ignores_a_shared_scale_and_sees_the_heads_disagree():
    from labpour.vision.models import liquid_height_log_loss

    vessel, liquid = torch.full((1, 6, 6), 0.43), torch.full((1, 6, 6), 0.41)
    inside = torch.ones((1, 6, 6), dtype=torch.bool)
    log_v, log_l = torch.log(vessel + 1e-4), torch.log(liquid + 1e-4)
    assert float(liquid_height_log_loss(log_v + 0.2, log_l + 0.2, vessel, liquid, inside)) == pytest.approx(0, abs=1e-9)
    assert float(liquid_height_log_loss(log_v, log_l + 0.05, vessel, liquid, inside)) == pytest.approx(0.0025, rel=1e-3)


def test_lve_relative_loss_weighs_a_small_container_like_a_large_one():
    from labpour.vision.train import lve_loss

    true = torch.tensor([10.0, 500.0])
    # The same 20 % error on a 10 mL tube and a 500 mL bottle: MSE sees only the bottle, the relative loss both.
    tube, bottle = torch.tensor([12.0, 500.0]), torch.tensor([10.0, 600.0])
    assert float(lve_loss(bottle, true, "mse")) > 1000 * float(lve_loss(tube, true, "mse"))
    assert float(lve_loss(bottle, true, "relative")) < 100 * float(lve_loss(tube, true, "relative"))
    with pytest.raises(ValueError):
        lve_loss(tube, true, "l1")


def test_sde_learning_rate_warms_up_over_5_percent_of_the_steps_then_falls_to_5_percent_of_the_peak():
    from labpour.vision.train import warmup_cosine

    optimizer = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=2e-3)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, warmup_cosine(200))
    rates = []
    for _ in range(200):
        rates.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    assert rates[0] == pytest.approx(2e-3 / 10) and rates[9] == pytest.approx(2e-3)
    assert max(rates) == pytest.approx(2e-3) and rates[-1] == pytest.approx(2e-3 * 0.05, rel=0.01)
    assert all(a >= b for a, b in itertools.pairwise(rates[9:]))
    resumed = torch.optim.lr_scheduler.LambdaLR(optimizer, warmup_cosine(200))
    resumed.load_state_dict(scheduler.state_dict())
    assert resumed.last_epoch == 200


@pytest.fixture(scope="module")
def level_folder(tmp_path_factory):
    """24 tiny level renders: the first block of twelve is held out, the second trains."""
    data = tmp_path_factory.mktemp("level") / "level-small"
    render = [sys.executable, "-m", "labpour.vision.level.data", "--out", str(data), "--count", "24", "--seed", "5000"]
    render += ["--width", "64", "--height", "48", "--spp", "1", "--workers", "1", "--no-progress"]
    subprocess.run(render, check=True, capture_output=True)
    return data


@pytest.mark.sim  # renders with Mitsuba
def test_lve_trains_on_level_sample_folders_from_the_sdes_own_maps(tmp_path, level_folder):
    """A level folder (``labpour.vision.level.data``) feeds the LVE the shipped SDE's maps of each image, once:
    a second run reads them from the run folder's cache; the metrics are reported per folder and within vessels."""
    data, run = level_folder, tmp_path / "run"
    splits = [json.loads(p.read_text())["split"] for p in data.glob("[0-9]*.json")]
    assert {"train", "test"} <= set(splits)
    train = [sys.executable, "-m", "labpour.vision.train", "lve", "--data", str(data), "--out", str(run)]
    train += ["--variant", "depth_volume", "--loss", "relative", "--epochs", "1", "--threads", "1"]
    train += ["--lr", "1e-3", "--schedule", "cosine"]
    subprocess.run(train, check=True, capture_output=True)
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["test_by_folder"]["level-small"]["n"] == splits.count("test")
    assert metrics["train_samples"] == splits.count("train")
    assert "within_container_r" in metrics
    caches = sorted(p.name for p in run.glob("lve-maps-level-small-*.npz"))
    assert [name.removeprefix("lve-maps-level-small-").split("-")[0] for name in caches] == ["test", "train"]
    stamps = {p: p.stat().st_mtime_ns for p in run.glob("lve-maps-*.npz")}
    models = tmp_path / "models"
    shutil.copytree(MODELS_DIR, models)
    before = json.loads((models / "manifest.json").read_text())
    subprocess.run([*train, "--epochs", "2", "--export", str(models)], check=True, capture_output=True)
    assert {p: p.stat().st_mtime_ns for p in run.glob("lve-maps-*.npz")} == stamps
    history = json.loads((run / "history.json").read_text())
    assert len(history) == 2
    # The resumed run follows its own 2-epoch schedule from the saved step: it ends at 5 % of the peak.
    assert "lr_scheduler" in torch.load(run / "checkpoint.pt", weights_only=False)
    assert history[-1]["lr"] == pytest.approx(0.05e-3)
    after = json.loads((models / "manifest.json").read_text())
    assert after["sha256"]["lve_depth_volume"] != before["sha256"]["lve_depth_volume"]
    assert after["version"] != before["version"]  # the answers' model_version names the new weights
    assert {k: v for k, v in after["sha256"].items() if k != "lve_depth_volume"} == {
        k: v for k, v in before["sha256"].items() if k != "lve_depth_volume"
    }
    low, high = after["metrics"]["depth_volume"]["ratio_quantiles_5_95"]
    assert 0 < low <= high
    estimate = VolumeEstimator(models).estimate(np.zeros((240, 320, 3), np.uint8), vessel_volume_ml=300.0)
    assert estimate.variant == "depth_volume" and estimate.interval_ml == pytest.approx(
        (estimate.volume_ml * low, estimate.volume_ml * high)
    )


@pytest.mark.sim  # renders with Mitsuba
def test_a_level_render_reads_in_the_sdes_view_with_its_labels_warped_alike(level_folder):
    """The SDE trains on level renders as it serves them: the image warped to the training camera, and the masks
    and depths by the same warp; pixels past the rendered crop are outside the ROI."""
    from labpour.vision.data import level_renders
    from labpour.vision.inference import to_training_view
    from labpour.vision.level import data as level_data

    stem = next(s for s in level_data.complete_stems(level_folder, "train") if level_data.read_ground_truth(s)[0]["liquid"].any())
    rgb, meta = level_data.read_sample(stem)
    masks, depths = level_data.read_ground_truth(stem)
    k = meta["intrinsics"]
    intrinsics = (k["fx"], k["fy"], k["cx"], k["cy"])
    sample = level_renders.read_sample(stem, (240, 320))
    assert np.array_equal(sample.rgb, to_training_view(rgb, (240, 320), intrinsics))
    image = np.repeat((masks["vessel"].astype(np.uint8) * 255)[..., None], 3, axis=2)
    # the RGB warp replicates the border past the crop; the labels there are outside the ROI
    expected = (to_training_view(image, (240, 320), intrinsics)[..., 0] >= 128) & sample.roi
    assert (expected & sample.vessel_mask).sum() / (expected | sample.vessel_mask).sum() > 0.8
    # nearest neighbour: every warped depth is one the render has, and none lies outside its mask
    assert set(np.unique(sample.liquid_depth[sample.liquid_mask])) <= set(np.unique(depths["liquid"]))
    assert not sample.liquid_depth[~sample.liquid_mask].any()
    scale = 304.125 / k["fx"]  # the training camera's focal length at 320×240 over the render's
    assert sample.roi.sum() == pytest.approx(meta["intrinsics"]["width"] * meta["intrinsics"]["height"] * scale**2, rel=0.1)
    assert sample.volume_ml == meta["volume_ml"] and sample.vessel == meta["vessel"]


@pytest.mark.sim  # renders with Mitsuba
def test_the_sde_fine_tunes_on_level_renders_and_its_new_maps_feed_the_lve(tmp_path, level_folder):
    """``train sde --data LEVEL --export MODELS`` trains on level renders and replaces the folder's SDE under a
    new version; an LVE then trained there on ``processed`` maps reads the new SDE's, and one trained on ``gt``
    maps and scored on ``processed`` ones caches one of each."""
    models, sde_run, lve_run = tmp_path / "models", tmp_path / "sde", tmp_path / "lve"
    shutil.copytree(MODELS_DIR, models)
    before = json.loads((models / "manifest.json").read_text())
    sde = [sys.executable, "-m", "labpour.vision.train", "sde", "--data", str(level_folder), "--out", str(sde_run)]
    sde += ["--epochs", "1", "--threads", "1", "--init", str(MODELS_DIR / "sde.onnx"), "--export", str(models)]
    subprocess.run(sde, check=True, capture_output=True)
    metrics = json.loads((sde_run / "metrics.json").read_text())
    splits = [json.loads(p.read_text())["split"] for p in level_folder.glob("[0-9]*.json")]
    assert (metrics["train_samples"], metrics["test_samples"]) == (splits.count("train"), splits.count("test"))
    after = json.loads((models / "manifest.json").read_text())
    assert after["sha256"]["sde"] != before["sha256"]["sde"] and after["version"] != before["version"]
    assert after["metrics"]["segmentation_depth"]["mean_iou"] == metrics["test_metrics"]["mean_iou"]

    def train_lve(out, models, *source):
        command = [sys.executable, "-m", "labpour.vision.train", "lve", "--data", str(level_folder), "--out", str(out)]
        command += ["--variant", "depth", "--epochs", "1", "--threads", "1", "--models", str(models), "--mirror", *source]
        subprocess.run(command, check=True, capture_output=True)

    train_lve(lve_run, models, "--source", "gt", "--test-source", "processed")
    caches = sorted(p.name.removeprefix("lve-maps-level-small-").rsplit("-", 1)[0] for p in lve_run.glob("lve-maps-*.npz"))
    assert caches == ["test-processed", "train-gt"]
    shipped_run = tmp_path / "lve-on-shipped-sde"
    train_lve(shipped_run, MODELS_DIR, "--source", "processed")
    theirs = next(shipped_run.glob("lve-maps-level-small-test-processed-*.npz"))
    ours = next(lve_run.glob("lve-maps-level-small-test-processed-*.npz"))
    assert theirs.name != ours.name  # each SDE's maps are cached apart
    with np.load(theirs) as a, np.load(ours) as b:
        assert not np.array_equal(a["planes"], b["planes"])
    assert json.loads((lve_run / "metrics.json").read_text())["test_source"] == "processed"


@pytest.mark.sim  # renders with Mitsuba
def test_level_reader_trains_an_ensemble_resumes_and_exports_one_model(tmp_path, level_folder):
    """``labpour.vision.level.train --members 2``: the strips cached once (``--prepare-only``), a checkpoint per member
    (``--member 1`` trains that one alone; the next run trains the other and a third resumes both), and one
    ``level.onnx`` whose logits are the members' mean, which the served level estimator loads."""
    import onnxruntime as ort

    from labpour.vision.level import strips
    from labpour.vision.level.estimator import LevelEstimator
    from labpour.vision.level.model import LevelNet, LevelOptions

    data, run, models = level_folder, tmp_path / "run", tmp_path / "models"
    shutil.copytree(MODELS_DIR, models)
    train = [sys.executable, "-m", "labpour.vision.level.train", "--data", str(data), "--out", str(run), "--members", "2"]
    train += ["--no-liquid-probability", "--column-stem", "--calibrate-on", "level-small"]  # as make vision-level
    options = LevelOptions(liquid_probability=False, column_stem=True)
    subprocess.run([*train, "--prepare-only"], check=True, capture_output=True)
    caches = {path.name: path.stat().st_mtime_ns for path in run.glob("strips-*.npz")}
    assert len(caches) == 2 and not list(run.glob("member-*")) and not list(run.glob("*.partial.npz"))
    subprocess.run([*train, "--epochs", "1", "--batch-size", "8", "--member", "1"], check=True, capture_output=True)
    assert (run / "member-1" / "checkpoint.pt").is_file() and not (run / "member-0").exists()
    assert {path.name: path.stat().st_mtime_ns for path in run.glob("strips-*.npz")} == caches  # read, not rebuilt
    subprocess.run([*train, "--epochs", "1", "--batch-size", "8"], check=True, capture_output=True)
    assert (run / "member-0" / "checkpoint.pt").is_file()
    out = subprocess.run(
        [*train, "--epochs", "1", "--batch-size", "8", "--export", str(models)], check=True, capture_output=True, text=True
    )
    assert "member 0: resumed after epoch 1" in out.stdout and "member 1: resumed after epoch 1" in out.stdout
    history = json.loads((run / "history.json").read_text())
    assert sorted((h["member"], h["epoch"]) for h in history) == [(0, 1), (1, 1)]
    members = []
    for k in range(2):
        member = LevelNet(options=options)
        member.load_state_dict(torch.load(run / f"member-{k}" / "checkpoint.pt", weights_only=False)["model"])
        members.append(member.eval())
    x = torch.randn(3, strips.CHANNELS, strips.ROWS, strips.COLUMNS)
    with torch.no_grad():
        expected = ((members[0](x) + members[1](x)) / 2).numpy()
    session = ort.InferenceSession(str(models / "level.onnx"), providers=["CPUExecutionProvider"])
    served = session.run(None, {"strips": x.numpy()})[0]
    assert np.allclose(served, expected, atol=1e-4)
    entry = json.loads((models / "manifest.json").read_text())["level"]
    assert entry["members"] == 2 and entry["model"] == {"liquid_probability": False, "column_stem": True}
    LevelEstimator(models)
