"""Renderer throughput on this CPU: Mitsuba 3 path tracing (``pbr``) against the non-refractive
compositor (``raster``), over the twelve catalogue containers.

``python -m bench.vision.bench_render [--n 12] [--configs pbr:320x240:8,pbr:320x240:16,raster:320x240:4,pbr:640x480:16]``
prints seconds per image (median, including the four ground-truth passes) and images per minute, and writes them,
with date, commit and machine, to bench/results/vision_render.md.
"""

from __future__ import annotations

import argparse
import statistics
import time

from bench.results import ResultLog, arguments
from labpour.core.containers import CONTAINERS
from labpour.render import render_container_view


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--n", type=int, default=12)
    parser.add_argument("--configs", default="pbr:320x240:8,pbr:320x240:16,raster:320x240:4,pbr:640x480:16")
    args = parser.parse_args()
    log = ResultLog("vision_render", "Renderer throughput: Mitsuba path tracing against the compositor")
    log.print(arguments(args))
    log.print("")
    names = list(CONTAINERS)
    render_container_view(names[0], 10.0, seed=0, width=64, height=48, spp=1)  # load Mitsuba once
    log.print("| method | size | spp | median s/image | images/min |")
    log.print("|---|---|---|---|---|")
    for config in args.configs.split(","):
        method, size, spp = config.split(":")
        w, h = (int(v) for v in size.split("x"))
        times = []
        for i in range(args.n):
            name = names[i % len(names)]
            volume = 0.5 * CONTAINERS[name].capacity_ml
            start = time.perf_counter()
            render_container_view(name, volume, seed=100 + i, width=w, height=h, spp=int(spp), method=method)
            times.append(time.perf_counter() - start)
        median = statistics.median(times)
        log.print(f"| {method} | {w}×{h} | {spp} | {median:.2f} | {60 / median:.0f} |")
    log.write()


if __name__ == "__main__":
    main()
