"""The shared renderer and the synthetic data generator, through their public entry points."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from labpour.core.containers import get_container
from labpour.render import render_container_view, render_microscope_image


@pytest.mark.parametrize("method", ["pbr", "raster"])
def test_container_view_has_consistent_masks_and_depths(method):
    r = render_container_view(
        "Duran_250mL", 150.0, seed=3, distance_m=0.25, width=80, height=60, spp=2, method=method, elevation_deg=70
    )
    assert r.rgb.shape == (60, 80, 3) and r.rgb.dtype == np.uint8
    vessel, liquid, opening = (r.masks[k] for k in ("vessel", "liquid", "opening"))
    assert vessel.any() and liquid.any() and opening.any()
    # The liquid and the opening lie inside the vessel's silhouette, as seen from above.
    assert (liquid & ~vessel).mean() < 0.01 and (opening & ~vessel).mean() < 0.01
    for name, depth in r.depths.items():
        assert (depth[~r.masks[name]] == 0).all()
    # The camera is 25 cm from the opening: every surface of the vessel is in that neighbourhood,
    # the liquid lies below the opening and the table behind everything.
    assert 0.1 < r.depths["opening"][opening].mean() < 0.3
    assert r.depths["liquid"][liquid].mean() > r.depths["opening"][opening].mean()
    assert r.depth.max() > r.depths["vessel"].max()
    assert r.meta["volume_ml"] == 150.0 and r.meta["material"] == get_container("Duran_250mL").material


def test_same_seed_same_image_and_more_liquid_more_liquid_pixels():
    kwargs = {
        "seed": 11,
        "distance_m": 0.3,
        "width": 64,
        "height": 48,
        "spp": 1,
        "method": "raster",
        "elevation_deg": 85,
        "azimuth_deg": 0,
    }
    a = render_container_view("Pyrex_100mL", 30.0, **kwargs)
    b = render_container_view("Pyrex_100mL", 30.0, **kwargs)
    assert (a.rgb == b.rgb).all()
    full = render_container_view("Pyrex_100mL", 110.0, **kwargs)
    # From above the liquid's silhouette barely changes; its surface comes nearer the camera.
    near = lambda r: r.depths["liquid"][r.masks["liquid"]].mean()  # noqa: E731
    assert near(full) < near(a) - 0.01


def test_renderer_rejects_bad_arguments():
    with pytest.raises(ValueError):
        render_container_view("Duran_250mL", -1.0, seed=0, width=32, height=24)
    with pytest.raises(ValueError):
        render_container_view("Duran_250mL", 10.0, seed=0, method="ray-marching")
    with pytest.raises(KeyError) as err:
        render_container_view("Beaker_9L", 10.0, seed=0)
    assert "Duran_250mL" in str(err.value)


def test_a_backdrop_evens_the_field_behind_the_wall_and_changes_nothing_else():
    """The level camera's mat and panel: the pixels round the vessel turn even, the vessel and liquid stay as
    drawn from the seed (their masks and depths are the same), and a bad name is refused."""
    kwargs = {"seed": 0, "distance_m": 0.3, "width": 80, "height": 60, "spp": 16, "method": "raster", "elevation_deg": 45}
    plain = render_container_view("Gibco_500mL", 300.0, **kwargs)
    mat = render_container_view("Gibco_500mL", 300.0, backdrop="grey", **kwargs)
    for key in ("vessel", "liquid", "opening"):
        assert (plain.masks[key] == mat.masks[key]).all() and (plain.depths[key] == mat.depths[key]).all()
    around = np.zeros_like(plain.masks["vessel"])
    rows, cols = np.nonzero(plain.masks["vessel"])
    around[max(rows.min() - 5, 0) : rows.max() + 5, max(cols.min() - 5, 0) : cols.max() + 5] = True
    around &= ~cv2.dilate(plain.masks["vessel"].astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    # Texture, not shading: the mean difference between neighbouring pixels round the vessel (seed 0's table is
    # patterned).
    texture = lambda r: float(np.abs(np.diff(r.rgb.astype(float), axis=1))[around[:, 1:] & around[:, :-1]].mean())  # noqa: E731
    assert texture(mat) < 0.5 * texture(plain), (texture(mat), texture(plain))
    assert mat.meta["backdrop"] == "grey" and plain.meta["backdrop"] is None
    with pytest.raises(ValueError, match="backdrop"):
        render_container_view("Gibco_500mL", 300.0, backdrop="mirror", **kwargs)


def test_a_checker_backdrop_is_a_printed_checkerboard_round_the_vessel():
    """Dark and light squares of BACKDROP_SQUARE_M where the even mat is one grey: the field is patterned as
    printed, and the vessel and liquid are drawn as without it."""
    kwargs = {"seed": 0, "distance_m": 0.3, "width": 320, "height": 240, "spp": 4, "method": "raster", "elevation_deg": 45}
    even = render_container_view("Gibco_500mL", 300.0, backdrop="grey", **kwargs)
    checker = render_container_view("Gibco_500mL", 300.0, backdrop="checker", **kwargs)
    assert (even.masks["liquid"] == checker.masks["liquid"]).all()
    below = np.zeros_like(even.masks["vessel"])  # the mat in front of and beside the vessel
    rows, cols = np.nonzero(even.masks["vessel"])
    below[rows.max() + 5 : rows.max() + 45, max(cols.min() - 40, 0) : cols.max() + 40] = True
    grey = lambda r: r.rgb.astype(float).mean(axis=2)[below]  # noqa: E731
    dark, light = np.percentile(grey(checker), [10, 90])
    assert dark < 0.5 * light  # two reflectances, 0.08 and 0.7 (0.37 apart in sRGB)
    low, high = np.percentile(grey(even), [10, 90])
    assert low > 0.7 * high  # one
    # The squares' size: along a row of the mat the brightness changes sign about once per square.
    row = checker.rgb.astype(float).mean(axis=2)[rows.max() + 20, max(cols.min() - 40, 0) : cols.max() + 40]
    crossings = int(np.count_nonzero(np.diff(np.sign(row - row.mean()))))
    assert crossings >= 10, crossings


def test_a_folder_is_not_resumed_with_another_backdrop(tmp_path):
    cmd = [sys.executable, "-m", "labpour.vision.level.data", "--out", str(tmp_path), "--count", "2", "--seed", "9000"]
    cmd += ["--vessels", "Cell_Flask_160mL", "--width", "64", "--height", "48", "--spp", "1", "--workers", "1", "--no-progress"]
    subprocess.run([*cmd, "--backdrop", "white"], check=True, capture_output=True, text=True)
    assert json.loads((tmp_path / "generate_summary.json").read_text())["backdrop"] == "white"
    meta = json.loads((tmp_path / "000000.json").read_text())
    assert meta["render"]["backdrop"] == "white"
    again = subprocess.run([*cmd, "--count", "3"], check=False, capture_output=True, text=True)
    assert again.returncode != 0 and "backdrop" in again.stderr
    assert not (tmp_path / "000002.json").exists()


def test_a_raster_folder_records_its_method_and_is_not_resumed_as_path_traced(tmp_path):
    """The LVE's ground-truth sets are rendered with the cheap compositor: the same views and ground truth as a
    path-traced folder of the same seed, and a folder is not continued with the other method."""
    cmd = [sys.executable, "-m", "labpour.vision.level.data", "--count", "2", "--seed", "9000", "--vessels", "Gibco_500mL"]
    cmd += ["--width", "64", "--height", "48", "--spp", "1", "--workers", "1", "--no-progress"]
    raster, traced = tmp_path / "raster", tmp_path / "traced"
    subprocess.run([*cmd, "--out", str(raster), "--method", "raster"], check=True, capture_output=True)
    subprocess.run([*cmd, "--out", str(traced)], check=True, capture_output=True)
    assert json.loads((raster / "generate_summary.json").read_text())["method"] == "raster"
    assert json.loads((raster / "000001.json").read_text())["render"]["method"] == "raster"
    with np.load(raster / "000001.npz") as a, np.load(traced / "000001.npz") as b:
        assert all(np.array_equal(a[key], b[key]) for key in a.files)
    again = subprocess.run([*cmd, "--out", str(raster), "--count", "3"], check=False, capture_output=True, text=True)
    assert again.returncode != 0 and "method" in again.stderr
    assert not (raster / "000002.json").exists()


@pytest.mark.parametrize("confluence", [0.0, 0.3, 0.8])
def test_microscope_image_has_the_requested_confluence(confluence):
    m = render_microscope_image(confluence, seed=5, size=(240, 320))
    assert m.image.shape == (240, 320) and m.image.dtype == np.uint8
    assert abs(m.confluence - confluence) < 0.03
    assert (m.cell_count == 0) == (confluence == 0.0)


def test_generator_cli_writes_lablv_folders_resumes_and_keeps_a_fixed_split(tmp_path):
    cmd = [
        sys.executable,
        "-m",
        "labpour.vision.generate",
        "--out",
        str(tmp_path),
        "--count",
        "13",
        "--width",
        "40",
        "--height",
        "30",
        "--spp",
        "1",
        "--method",
        "raster",
        "--no-progress",
    ]
    first = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1])
    assert first["rendered_this_run"] == 13
    folders = sorted(p for p in tmp_path.iterdir() if p.is_dir())
    assert len(folders) == 13
    for folder in folders:
        meta = json.loads((folder / "meta.json").read_text())
        container = get_container(meta["vessel"])
        assert 3.0 <= meta["volume_ml"] <= container.capacity_ml
        assert folder.name.startswith(f"{meta['vessel']}_")
        assert (folder / "Input_RGBImage.png").is_file() and (folder / "GT_ContentDepth.npy").is_file()
    split = json.loads((tmp_path / "split.json").read_text())
    # Samples 0–11 (one per container) are the first test block; sample 12 starts training.
    assert len(split["test"]) == 12 and len(split["train"]) == 1
    again = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1])
    assert again["rendered_this_run"] == 0 and again["done"] == 13
    # While a generator still runs there is no split.json: training must still never see a test sample.
    (tmp_path / "split.json").unlink()
    from labpour.vision.training.data import gather_items

    train = {folder.name for _, folder in gather_items(lablv_roots=[tmp_path], split="train")}
    test = {folder.name for _, folder in gather_items(lablv_roots=[tmp_path], split="test")}
    assert (sorted(train), sorted(test)) == (sorted(split["train"]), sorted(split["test"]))


def test_every_planned_sample_volume_fits_its_container():
    # Rounding to 0.1 mL once put a 15 mL tube's sample past its cavity and stopped a long run.
    from labpour.vision.generate import container_names, plan_sample

    names = container_names()
    for index in range(5451):
        plan = plan_sample(index, names, 1000)
        assert 3.0 <= plan["volume_ml"] <= plan["capacity_ml"], plan
        get_container(plan["vessel"]).fill_height_for_volume(plan["volume_ml"])


def test_a_mounted_cameras_two_sides_are_rendered_in_turn(tmp_path):
    """``--azimuth-deg`` ranges are taken in turn per container; everything else is drawn as without them."""
    from labpour.vision.level.data import ViewRanges, plan_sample

    vessels = "Gibco_500mL,Cell_Flask_160mL"
    cmd = [sys.executable, "-m", "labpour.vision.level.data", "--out", str(tmp_path), "--count", "4", "--seed", "12000"]
    cmd += ["--vessels", vessels, "--azimuth-deg", "160,200;250,290", "--width", "64", "--height", "48", "--spp", "1"]
    subprocess.run([*cmd, "--workers", "1", "--no-progress"], check=True, capture_output=True, text=True)
    metas = [json.loads((tmp_path / f"{i:06d}.json").read_text()) for i in range(4)]
    assert [m["vessel"] for m in metas] == vessels.split(",") * 2
    for meta, (low, high) in zip(metas, [(160, 200), (160, 200), (250, 290), (250, 290)], strict=True):
        assert low <= meta["render"]["azimuth_deg"] <= high, meta["render"]
        unturned = plan_sample(meta["index"], 12000, vessels.split(","), ViewRanges())
        assert {k: meta[k] for k in unturned} == unturned
