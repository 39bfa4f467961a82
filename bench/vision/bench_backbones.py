"""SDE backbone latency on this CPU: DeepLab-v3 with MobileNetV3-Large, ResNet-50 and ResNet-101.

``python -m bench.vision.bench_backbones [--sizes 640x480,320x240] [--repeat 5]`` prints, per backbone and
input size, the median forward time of one image (torch, eval, no grad) with the LVE added, and the
parameter count, into ``bench/results/vision_backbones.md``. Run it when the machine is otherwise quiet.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from bench.results import ResultLog
from labpour.vision.models import BACKBONES, LVE, SDE


def median_ms(fn, repeat: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1000)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--sizes", default="640x480,320x240")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--backbones", default=",".join(BACKBONES))
    args = parser.parse_args()
    log = ResultLog("vision_backbones", "Vision: SDE + LVE latency per backbone")
    torch.set_num_threads(2)
    lve = LVE("depth").eval()
    log.print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    log.print("| backbone | input | SDE+LVE median ms | SDE params (M) |")
    log.print("|---|---|---|---|")
    for backbone in args.backbones.split(","):
        sde = SDE(backbone).eval()
        params = sum(p.numel() for p in sde.parameters()) / 1e6
        for size in args.sizes.split(","):
            w, h = (int(v) for v in size.split("x"))
            x = torch.rand(1, 3, h, w) * 255

            def run(x=x, sde=sde, h=h, w=w):
                with torch.no_grad():
                    sde(x)
                    lve(torch.rand(1, 2, h, w))

            log.print(f"| {backbone} | {w}×{h} | {median_ms(run, args.repeat):.0f} | {params:.1f} |")
    log.write()


if __name__ == "__main__":
    main()
