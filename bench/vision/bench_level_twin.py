"""The camera as an instrument: the twin's camera, the vision service, and how close the volume comes.

For the media bottle (Gibco_500mL) and a flask (Cell_Flask_160mL), ten fills from 5 % to 95 % of the
container's capacity, in the scenes of ``--seeds`` gateway seeds (a seed draws each object's scene once: its
bench, lamp, glass and liquid tint, as a fixed camera sees the same bench every time, so a seed's ten fills share
one scene and the seeds are the sample of cells): ``POST /reset {"liquid_ml": {...}}`` on the gateway,
``GET /camera`` (the cell's fixed camera, views 1 to ``--views``: the container's sides), then
``POST /estimate-volume`` on the vision service with the image, the intrinsics and the camera pose from the
reply's headers (method geometry), for view 1 alone and for all the views together as the orchestrator sends
them (method ``views``: their median). Side by side, view 1 without the pose (the paper's SDE + LVE with the
vessel volume). Both services run on loopback ports, as deployed.

``python -m bench.vision.bench_level_twin [--levels 10] [--first-seed 0] [--seeds 5] [--views 4] [--save-views DIR]``
prints a table and writes ``bench/results/vision_level_twin.{md,json}`` (date, commit, machine); ``--save-views``
keeps every view's image, named by seed, vessel, fill and view, to look at the misreads, and beside it a JSON file
of the reply's camera headers (pose, intrinsics, true volume) to read it again without the gateway. ``--first-seed``
draws other scenes than the usual ones, to check on fresh scenes a choice made on those.
"""

from __future__ import annotations

import argparse
import base64
import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

from bench.results import RESULTS, write_json, write_markdown
from labpour.core.containers import get_container
from labpour.core.provenance import machine
from labpour.core.testing import serve_app

OBJECTS = {"media_bottle": "Gibco_500mL", "flask_2": "Cell_Flask_160mL"}
# geometry: view 1 with its pose; views: views 1 to --views together, as the orchestrator asks; sde_lve: view 1, no pose.
METHODS = ("geometry", "views", "sde_lve")


def estimate(vision: httpx.Client, png: bytes, headers: dict[str, str], vessel: str, with_pose: bool) -> dict[str, Any]:
    fx, fy, cx, cy = headers["x-intrinsics"].split(",")
    data = {"vessel": vessel, "fx": fx, "fy": fy, "cx": cx, "cy": cy}
    if with_pose:
        data["camera_pose"] = headers["x-camera-pose"]
    started = time.perf_counter()
    reply = vision.post("/estimate-volume", files={"image": ("view.png", png, "image/png")}, data=data)
    elapsed = (time.perf_counter() - started) * 1000
    if reply.status_code != 200:
        return {"status": reply.status_code, "detail": reply.json().get("detail"), "ms": elapsed}
    body = reply.json()
    return {
        "status": 200,
        "volume_ml": body["volume_ml"],
        "low_ml": body["interval_low_ml"],
        "high_ml": body["interval_high_ml"],
        "low_confidence": body.get("low_confidence", False),
        "ms": elapsed,
    }


def estimate_views(vision: httpx.Client, shots: list[httpx.Response], vessel: str) -> dict[str, Any]:
    """The views in one request, with each view's pose, as the orchestrator sends them (JSON)."""
    fx, fy, cx, cy = (float(v) for v in shots[0].headers["x-intrinsics"].split(","))
    body = {
        "images_base64": [base64.b64encode(shot.content).decode() for shot in shots],
        "vessel": vessel,
        "intrinsics": {"fx": fx, "fy": fy, "cx": cx, "cy": cy},
        "camera_poses": [json.loads(shot.headers["x-camera-pose"]) for shot in shots],
    }
    started = time.perf_counter()
    reply = vision.post("/estimate-volume", json=body)
    elapsed = (time.perf_counter() - started) * 1000
    if reply.status_code != 200:
        return {"status": reply.status_code, "detail": reply.json().get("detail"), "ms": elapsed}
    answer = reply.json()
    return {
        "status": 200,
        "volume_ml": answer["volume_ml"],
        "low_ml": answer["interval_low_ml"],
        "high_ml": answer["interval_high_ml"],
        "low_confidence": answer.get("low_confidence", False),
        "views_disagree": any(w.startswith("views-disagree") for w in answer.get("warnings", [])),
        "per_view_ml": [image["volume_ml"] for image in answer["images"]],
        "ms": elapsed,
    }


def summary(rows: list[dict[str, Any]], key: str) -> dict[str, Any]:
    ok = [r for r in rows if r[key]["status"] == 200]
    errors = [abs(r[key]["volume_ml"] - r["true_ml"]) for r in ok]
    ape = [abs(r[key]["volume_ml"] - r["true_ml"]) / r["true_ml"] * 100 for r in ok]
    covered = [r[key]["low_ml"] <= r["true_ml"] <= r[key]["high_ml"] for r in ok]
    return {
        "n": len(rows),
        "answered": len(ok),
        "mape_pct": statistics.fmean(ape) if ape else None,
        "worst_error_ml": max(errors) if errors else None,
        "coverage_90": statistics.fmean(covered) if covered else None,
        "p50_ms": statistics.median([r[key]["ms"] for r in rows]),
    }


def views_of_one_scene(
    gw: httpx.Client, vi: httpx.Client, seed: int, levels: int, views: int, save_views: Path | None = None
) -> list[dict[str, Any]]:
    rows = []
    for name, vessel in OBJECTS.items():
        capacity = get_container(vessel).capacity_ml
        for k in range(levels):
            fraction = 0.05 + 0.9 * k / max(levels - 1, 1)
            volume = round(fraction * capacity, 1)
            reset = gw.post("/reset", json={"liquid_ml": {name: volume}})
            reset.raise_for_status()
            shot = gw.get("/camera", params={"target": name})
            shot.raise_for_status()
            others = [gw.get("/camera", params={"target": name, "view": view}) for view in range(2, views + 1)]
            for other in others:
                other.raise_for_status()
            headers = {k.lower(): v for k, v in shot.headers.items()}
            if save_views is not None:  # to look at a misread: seed, vessel, fill, view
                save_views.mkdir(parents=True, exist_ok=True)
                for view, image in enumerate([shot, *others], 1):
                    stem = f"seed{seed}-{vessel}-{volume:06.1f}ml-view{view}"
                    (save_views / f"{stem}.png").write_bytes(image.content)
                    camera = {k: image.headers[k] for k in ("x-camera-pose", "x-intrinsics", "x-true-volume-ml")}
                    (save_views / f"{stem}.json").write_text(json.dumps(camera))
            row = {
                "seed": seed,
                "object": name,
                "vessel": vessel,
                "true_ml": volume,
                "fraction": fraction,
                "geometry": estimate(vi, shot.content, headers, vessel, True),
                "views": estimate_views(vi, [shot, *others], vessel),
                "sde_lve": estimate(vi, shot.content, headers, vessel, False),
            }
            rows.append(row)
            g = row["geometry"]
            print(
                f"seed {seed} {vessel:18s} true {volume:7.1f}  geometry {g.get('volume_ml', float('nan')):7.1f} "
                f"[{g.get('low_ml', float('nan')):6.1f}, {g.get('high_ml', float('nan')):6.1f}] "
                f"{g['ms']:5.0f} ms   {views} views {row['views'].get('volume_ml', float('nan')):7.1f}   "
                f"sde_lve {row['sde_lve'].get('volume_ml', float('nan')):7.1f}",
                flush=True,
            )
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--levels", type=int, default=10)
    parser.add_argument(
        "--seeds",
        type=int,
        default=5,
        help="gateway seeds, from --first-seed: each is one scene per container (its bench, lamp, glass)",
    )
    parser.add_argument(
        "--first-seed", type=int, default=0, help="the first gateway seed: scenes other than the usual ones, to check a choice"
    )
    parser.add_argument("--views", type=int, default=4, choices=range(1, 5), help="views per fill sent together (1-4)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument(
        "--save-views",
        type=Path,
        default=None,
        help="folder to write every view's PNG and camera headers into (seed, vessel, fill, view)",
    )
    args = parser.parse_args(argv)
    started_on = machine()

    from labpour.gateway.app import create_app as gateway_app
    from labpour.gateway.settings import GatewaySettings
    from labpour.vision.app import create_app as vision_app
    from labpour.vision.settings import VisionSettings

    rows: list[dict[str, Any]] = []
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    for seed in seeds:
        with tempfile.TemporaryDirectory() as state:
            gateway = gateway_app(
                GatewaySettings(
                    state_dir=Path(state) / "gw", speed_factor="max", serve_ur_sockets=False, log_level="WARNING", seed=seed
                )
            )
            vision = vision_app(VisionSettings(state_dir=Path(state) / "vision", log_level="WARNING"))
            with (
                serve_app(gateway) as gateway_url,
                serve_app(vision) as vision_url,
                httpx.Client(base_url=gateway_url, timeout=120) as gw,
                httpx.Client(base_url=vision_url, timeout=120) as vi,
            ):
                rows += views_of_one_scene(gw, vi, seed, args.levels, args.views, args.save_views)
    result: dict[str, Any] = {
        "levels": args.levels,
        "seeds": list(seeds),
        "rows": rows,
        "summary": {
            vessel: {m: summary([r for r in rows if r["vessel"] == vessel], m) for m in METHODS} for vessel in OBJECTS.values()
        },
    }
    result["summary"]["all"] = {m: summary(rows, m) for m in METHODS}
    result["by_seed"] = {
        vessel: {
            method: [summary([r for r in rows if (r["vessel"], r["seed"]) == (vessel, s)], method) for s in seeds]
            for method in ("geometry", "views")
        }
        for vessel in OBJECTS.values()
    }
    title = "The twin's camera through the vision service"
    lines = [
        f"{args.levels} fills from 5 % to 95 % of capacity per container in the scenes of gateway seeds {seeds[0]} to "
        f"{seeds[-1]} (`python -m bench.vision.bench_level_twin --levels {args.levels} --first-seed {args.first_seed} "
        f"--seeds {args.seeds} --views {args.views}`); "
        f"method `views`: views 1 to {args.views} in one request, as the orchestrator sends them.",
        "",
        "| container | method | answered | MAPE % | worst error mL | 90 % interval coverage | p50 ms over HTTP |",
        "|---|---|---|---|---|---|---|",
    ]
    for vessel, by_method in result["summary"].items():
        for method, s in by_method.items():
            fmt = lambda v, f: f.format(v) if v is not None else "–"  # noqa: E731
            lines.append(
                f"| {vessel} | {method} | {s['answered']}/{s['n']} | {fmt(s['mape_pct'], '{:.2f}')} | "
                f"{fmt(s['worst_error_ml'], '{:.1f}')} | {fmt(s['coverage_90'], '{:.2f}')} | {s['p50_ms']:.0f} |"
            )
    lines += ["", "Scene by scene (MAPE % / worst error mL):", ""]
    lines += ["| container | method | " + " | ".join(f"seed {seed}" for seed in seeds) + " |"]
    lines += ["|---|---|" + "---|" * args.seeds]
    for vessel, by_method in result["by_seed"].items():
        for method, per_seed in by_method.items():
            cells = [f"{s['mape_pct']:.2f} / {s['worst_error_ml']:.1f}" if s["mape_pct"] is not None else "–" for s in per_seed]
            lines.append(f"| {vessel} | {method} | " + " | ".join(cells) + " |")
    write_markdown("vision_level_twin", title, lines, started_on=started_on, out=args.out)
    write_json("vision_level_twin", result, started_on=started_on, out=args.out)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
