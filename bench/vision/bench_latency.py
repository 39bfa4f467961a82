"""Latency per 640×480 image on this CPU, side by side:

* our service end to end over HTTP (uvicorn on a loopback port, multipart PNG upload, JSON reply);
* our model alone (the service's ONNX Runtime estimator: resize, SDE MobileNetV3-Large, LVE);
* the paper's configuration as the baseline: DeepLab-v3 ResNet-101 SDE + LVE, torch float32, at
  the full 640×480 input (random weights: latency does not depend on their values).

``python -m bench.vision.bench_latency [--n 30] [--baseline-n 5]`` prints p50/p95 in ms and the speed-up,
and writes them to ``bench/results/vision_latency.md`` (date, commit, machine).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
import torch

from bench.results import ResultLog
from labpour.core.testing import serve_app
from labpour.render import render_container_view
from labpour.vision.app import create_app
from labpour.vision.inference import VolumeEstimator
from labpour.vision.models import LVE, SDE
from labpour.vision.settings import VisionSettings


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q))


def timed(fn, n: int) -> list[float]:
    fn()
    out = []
    for _ in range(n):
        start = time.perf_counter()
        fn()
        out.append((time.perf_counter() - start) * 1000)
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--n", type=int, default=30)
    parser.add_argument("--baseline-n", type=int, default=5)
    args = parser.parse_args()
    log = ResultLog("vision_latency", "Vision: latency per 640×480 image, ours against the paper's configuration")
    view = render_container_view("Gibco_500mL", 300.0, seed=7, distance_m=0.2, width=640, height=480, spp=4, elevation_deg=80)
    png = cv2.imencode(".png", cv2.cvtColor(view.rgb, cv2.COLOR_RGB2BGR))[1].tobytes()
    rows = []

    estimator = VolumeEstimator()
    model_ms = timed(lambda: estimator.estimate(view.rgb), args.n)
    rows.append(("our model alone (ONNX Runtime)", model_ms))

    with tempfile.TemporaryDirectory() as state:
        app = create_app(VisionSettings(state_dir=Path(state), port=0, log_level="WARNING"))
        with serve_app(app) as url, httpx.Client(base_url=url, timeout=30) as client:

            def call():
                reply = client.post("/estimate-volume", files={"image": ("v.png", png, "image/png")})
                assert reply.status_code in (200, 422), reply.text[:200]

            http_ms = timed(call, args.n)
    rows.append(("our service over HTTP (multipart PNG)", http_ms))

    torch.set_num_threads(2)
    sde, lve = SDE("resnet101").eval(), LVE("depth").eval()
    x = torch.from_numpy(view.rgb.transpose(2, 0, 1)[None].astype(np.float32))

    def baseline():
        with torch.no_grad():
            logits, depths = sde(x)
            masks = logits.argmax(2)
            lve(torch.stack([depths[:, 0].exp() * masks[:, 0], depths[:, 1].exp() * masks[:, 1]], 1))

    base_ms = timed(baseline, args.baseline_n)
    rows.append(("paper's configuration (ResNet-101 SDE + LVE, torch, 640×480)", base_ms))

    log.print(f"torch threads {torch.get_num_threads()}, ONNX backend {estimator.backend}, image 640×480")
    log.print("| path | n | p50 ms | p95 ms |")
    log.print("|---|---|---|---|")
    for name, values in rows:
        log.print(f"| {name} | {len(values)} | {statistics.median(values):.1f} | {pct(values, 95):.1f} |")
    base = statistics.median(base_ms)
    log.print(f"speed-up of our model alone over the baseline: {base / statistics.median(model_ms):.1f}×")
    log.print(f"speed-up of our service over HTTP over the baseline: {base / statistics.median(http_ms):.1f}×")

    log.write()


if __name__ == "__main__":
    main()
