"""Renders for the level reader: ``python -m labpour.vision.level.data --out DIR --count N``.

Sample ``i`` shows catalogue container ``i % 12`` with a volume uniform from 3 % to 97 % of its capacity,
seen from an elevation of 30–70° (the range a fixed cell camera can read a level from), aimed near the
container's middle from 1.5–3.2 container sizes (log-uniform; the size is the larger of its height and
width) from its opening. The image is a 480×360 crop of the cell's 640×480 D415 (its focal length,
608 px): the container gets as many pixels as the cell's camera gives it (which sees the media bottle
from 1.6 sizes, a flask from 2.2) at half the cost of the whole frame. Everything else is drawn
from seed ``base_seed + i`` by :func:`labpour.render.render_container_view`. Sample ``i`` is held out (``split: test``) when
``(i // 12) % 10 == 0``.

``--vessels``, ``--elevation-deg`` and ``--distance-m`` render a set for one cell's camera instead: its
containers, from its mount; ``--azimuth-deg`` from the sides it sees them (``make vision-data`` adds 1,000
views of the cell's media bottle and flask from 40–50° at 0.25–0.35 m in ``var/vision/level-cell``, and 200
from the camera's two sides in ``var/vision/level-twin``).

Each sample is three small files: ``NNNNNN.png`` (RGB), ``NNNNNN.npz`` (bit-packed ground-truth masks
and float16 depths in metres) and ``NNNNNN.json`` (container, volume, fill height, intrinsics, camera
pose and the render's metadata; written last, so its presence marks the sample complete). Resumable:
complete samples are skipped. Deterministic: the same index and base seed give the same image.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ELEVATION_RANGE_DEG = (30.0, 70.0)
DISTANCE_RANGE_SIZES = (1.5, 3.2)  # distance from the opening, in container sizes (larger of height and width)
FILL_RANGE = (0.03, 0.97)  # fractions of capacity
TEST_EVERY = 10
MASK_NAMES = ("vessel", "liquid", "opening")
CELL_FOCAL_PX = 608.25  # the D415 colour camera at 640×480 (labpour.render.camera), square pixels


def container_names() -> list[str]:
    from labpour.core.containers import CONTAINERS

    return list(CONTAINERS)


def is_test_index(index: int, n_containers: int) -> bool:
    return (index // n_containers) % TEST_EVERY == 0


@dataclass(frozen=True)
class ViewRanges:
    """Where the camera may be: elevation (degrees) and distance from the opening, either in container sizes
    (the larger of height and width) or, for a mounted camera, in metres; and, for a camera that sees the
    container from known sides, azimuth ranges (degrees in the container's frame, taken in turn; None: any)."""

    elevation_deg: tuple[float, float] = ELEVATION_RANGE_DEG
    distance_sizes: tuple[float, float] | None = DISTANCE_RANGE_SIZES
    distance_m: tuple[float, float] | None = None
    azimuth_deg: tuple[tuple[float, float], ...] | None = None


def plan_sample(index: int, base_seed: int, names: list[str] | None = None, views: ViewRanges = ViewRanges()) -> dict[str, Any]:
    """Container, volume and view of sample ``index``: a pure function of its arguments."""
    from labpour.core.containers import get_container

    names = names or container_names()
    name = names[index % len(names)]
    container = get_container(name)
    rng = np.random.default_rng([base_seed, index, 7])
    volume = round(float(rng.uniform(*FILL_RANGE)) * float(container.capacity_ml), 2)
    low, high = container.outer_bounding_box_m
    size = float(max(high[2] - low[2], high[0] - low[0], high[1] - low[1]))
    if views.distance_m is not None:
        scale, (near, far) = 1.0, views.distance_m
    elif views.distance_sizes is not None:
        scale, (near, far) = size, views.distance_sizes
    else:
        raise ValueError("a view range needs distance_m or distance_sizes")
    height = float(container.outer_height_m)
    look_at = [
        float(rng.normal(0.0, 0.05 * height)),
        float(rng.normal(0.0, 0.05 * height)),
        float(rng.uniform(0.35, 0.65) * container.rim_height_m),
    ]
    plan: dict[str, Any] = {
        "index": index,
        "vessel": name,
        "volume_ml": volume,
        "fill_height_m": float(container.fill_height_for_volume(volume)),
        "seed": base_seed + index,
        "elevation_deg": float(rng.uniform(*views.elevation_deg)),
        "distance_m": float(math.exp(rng.uniform(math.log(near), math.log(far))) * scale),
        "look_at": look_at,
        "split": "test" if is_test_index(index, len(names)) else "train",
    }
    if views.azimuth_deg:  # drawn last: the other draws stay those of a set without azimuth ranges
        low_az, high_az = views.azimuth_deg[(index // len(names)) % len(views.azimuth_deg)]
        plan["azimuth_deg"] = float(rng.uniform(low_az, high_az))
    return plan


def render_sample(
    out: Path,
    plan: dict[str, Any],
    *,
    width: int,
    height: int,
    spp: int,
    focal_px: float | None = None,
    backdrop: str | None = None,
    method: str = "pbr",
) -> dict[str, Any]:
    from PIL import Image

    from labpour.render import render_container_view

    result = render_container_view(
        plan["vessel"],
        plan["volume_ml"],
        seed=plan["seed"],
        width=width,
        height=height,
        spp=spp,
        distance_m=plan["distance_m"],
        elevation_deg=plan["elevation_deg"],
        look_at=tuple(plan["look_at"]),
        focal_px=focal_px,
        azimuth_deg=plan.get("azimuth_deg"),
        backdrop=backdrop,
        method=method,
    )
    stem = out / f"{plan['index']:06d}"
    Image.fromarray(result.rgb).save(stem.with_suffix(".png"), optimize=False, compress_level=6)
    arrays: dict[str, np.ndarray] = {"shape": np.array(result.rgb.shape[:2])}
    for key in MASK_NAMES:
        arrays[f"mask_{key}"] = np.packbits(result.masks[key])
        arrays[f"depth_{key}"] = result.depths[key].astype(np.float16)
    np.savez_compressed(stem.with_suffix(".npz"), **arrays)  # type: ignore[arg-type]  # numpy types **kwds as bool
    intr = result.intrinsics
    meta = {
        **plan,
        "render": result.meta,
        "intrinsics": {"fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy, "width": intr.width, "height": intr.height},
        "camera_to_container": result.camera_pose.to_list(),
    }
    stem.with_suffix(".json").write_text(json.dumps(meta))
    return meta


def read_sample(stem: Path) -> tuple[np.ndarray, dict[str, Any]]:
    """The RGB image and the metadata of one sample (``stem`` without suffix)."""
    from PIL import Image

    rgb = np.asarray(Image.open(stem.with_suffix(".png")).convert("RGB"))
    return rgb, read_meta(stem)


def read_meta(stem: Path) -> dict[str, Any]:
    """The metadata of one sample (container, volume, intrinsics, pose, the render's settings)."""
    meta: dict[str, Any] = json.loads(stem.with_suffix(".json").read_text())
    return meta


def read_ground_truth(stem: Path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Ground-truth masks (bool) and depths (float32 m) of one sample."""
    with np.load(stem.with_suffix(".npz")) as data:
        h, w = (int(v) for v in data["shape"])
        masks = {k: np.unpackbits(data[f"mask_{k}"])[: h * w].reshape(h, w).astype(bool) for k in MASK_NAMES}
        depths = {k: data[f"depth_{k}"].astype(np.float32) for k in MASK_NAMES}
    return masks, depths


def complete_stems(folder: Path, split: str | None = None) -> list[Path]:
    stems = []
    for meta_path in sorted(folder.glob("*.json")):
        if not meta_path.stem.isdigit():
            continue
        if split is not None and json.loads(meta_path.read_text())["split"] != split:
            continue
        stems.append(meta_path.with_suffix(""))
    return stems


def folder_settings(folder: Path) -> dict[str, Any]:
    """How a folder's samples were rendered (size, samples per pixel, focal length, backdrop; {} if unknown)."""
    path = folder / "generate_summary.json"
    if not path.is_file():
        return {}
    summary = json.loads(path.read_text())
    settings = {k: summary.get(k) for k in ("width", "height", "spp", "focal_px", "backdrop", "base_seed")}
    return {**settings, "method": summary.get("method", "pbr")}


def _render_one(args: tuple[str, dict[str, Any], int, int, int, float, str | None, str]) -> float:
    out, plan, width, height, spp, focal_px, backdrop, method = args
    started = time.perf_counter()
    render_sample(Path(out), plan, width=width, height=height, spp=spp, focal_px=focal_px, backdrop=backdrop, method=method)
    return time.perf_counter() - started


def generate(
    out: Path,
    count: int,
    *,
    base_seed: int = 5000,
    width: int = 480,
    height: int = 360,
    spp: int = 4,
    focal_px: float = CELL_FOCAL_PX,
    workers: int = 2,
    progress: bool = True,
    names: list[str] | None = None,
    views: ViewRanges = ViewRanges(),
    backdrop: str | None = None,
    method: str = "pbr",
) -> dict[str, Any]:
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    rendered_with = folder_settings(out)
    if rendered_with and complete_stems(out):
        wanted = {"width": width, "height": height, "spp": spp, "focal_px": focal_px, "backdrop": backdrop, "method": method}
        if {k: rendered_with.get(k) for k in wanted} != wanted:
            raise SystemExit(f"{out} was rendered with {rendered_with}, not {wanted}: use another --out")
    names = names or container_names()
    todo = [plan_sample(i, base_seed, names, views) for i in range(count) if not (out / f"{i:06d}.json").is_file()]
    started = time.perf_counter()
    with (
        open(out / "generate.log", "a") as log,
        ProcessPoolExecutor(workers) as pool,
        tqdm(total=count, initial=count - len(todo), desc="render", unit="img", disable=not progress) as bar,
    ):
        jobs = pool.map(_render_one, [(str(out), plan, width, height, spp, focal_px, backdrop, method) for plan in todo])
        for n, _seconds in enumerate(jobs, 1):
            bar.update(1)
            if n % 25 == 0 or n == len(todo):
                minutes = (time.perf_counter() - started) / 60.0
                log.write(
                    json.dumps(
                        {
                            "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
                            "rendered": n,
                            "left": len(todo) - n,
                            "images_per_minute": round(n / minutes, 1),
                        }
                    )
                    + "\n"
                )
                log.flush()
    summary = {
        "count": count,
        "rendered_this_run": len(todo),
        "minutes": round((time.perf_counter() - started) / 60, 2),
        "width": width,
        "height": height,
        "spp": spp,
        "focal_px": focal_px,
        "backdrop": backdrop,
        "method": method,
        "base_seed": base_seed,
    }
    if todo or not (out / "generate_summary.json").is_file():  # a rerun with nothing left keeps the first run's record
        (out / "generate_summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def main(argv: list[str] | None = None) -> int:
    from labpour.render import BACKDROPS

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("var/vision/level"))
    parser.add_argument("--count", type=int, default=1200, help="total samples wanted (resumes up to this)")
    parser.add_argument("--seed", type=int, default=5000, help="base seed; sample i uses seed + i")
    parser.add_argument("--width", type=int, default=480)
    parser.add_argument("--height", type=int, default=360)
    parser.add_argument("--focal-px", type=float, default=CELL_FOCAL_PX, help="focal length in pixels (the D415's at 640×480)")
    parser.add_argument("--spp", type=int, default=4)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--vessels", default=None, help="comma-separated catalogue names (default: all, in turn)")
    parser.add_argument("--elevation-deg", default=None, help="LOW,HIGH (default 30,70)")
    parser.add_argument(
        "--distance-m",
        default=None,
        help="LOW,HIGH in metres from the opening, as a mounted camera (default: 1.5-3.2 container sizes)",
    )
    parser.add_argument(
        "--azimuth-deg",
        default=None,
        help="LOW,HIGH[;LOW,HIGH...] in the container's frame, taken in turn, for a camera that sees known sides "
        "(default: any side)",
    )
    parser.add_argument(
        "--backdrop",
        default=None,
        choices=sorted(BACKDROPS),
        help="a mat and panel around the container, even or a checkerboard, as at a level camera (default: the seed's clutter)",
    )
    parser.add_argument(
        "--method",
        default="pbr",
        choices=("pbr", "raster"),
        help="raster: the cheap compositor, for sets whose ground truth alone is used (the LVE's ground-truth maps)",
    )
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)

    def pair(text: str | None, default: tuple[float, float] | None) -> tuple[float, float] | None:
        return default if text is None else tuple(float(v) for v in text.split(","))  # type: ignore[return-value]

    views = ViewRanges(
        elevation_deg=pair(args.elevation_deg, ELEVATION_RANGE_DEG) or ELEVATION_RANGE_DEG,
        distance_m=pair(args.distance_m, None),
        azimuth_deg=tuple(pair(part, None) for part in args.azimuth_deg.split(";")) if args.azimuth_deg else None,  # type: ignore[misc]
    )
    names = args.vessels.split(",") if args.vessels else None
    print(
        json.dumps(
            generate(
                args.out,
                args.count,
                base_seed=args.seed,
                width=args.width,
                height=args.height,
                spp=args.spp,
                focal_px=args.focal_px,
                workers=args.workers,
                progress=not args.no_progress,
                names=names,
                views=views,
                backdrop=args.backdrop,
                method=args.method,
            )
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
