"""Accuracy of ``/analyze-cells``' confluence analysis on the twin's microscope images.

``python -m bench.vision.bench_cells [--seeds 5]`` prints, per target confluence, the mean absolute
error in percentage points and the counted vs drawn cells, and writes them to
``bench/results/vision_cells.md`` (date, commit, machine).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from bench.results import ResultLog
from labpour.render import render_microscope_image
from labpour.vision.cells import analyse_cells


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, default=5)
    args = parser.parse_args()
    log = ResultLog("vision_cells", "Vision: confluence analysis on the twin's microscope images")
    log.print("| target confluence | mean abs error (points) | drawn cells (mean) | counted (mean) | ms/image |")
    log.print("|---|---|---|---|---|")
    for target in (0.0, 0.1, 0.3, 0.5, 0.7, 0.9):
        errors, drawn, counted, times = [], [], [], []
        for seed in range(args.seeds):
            truth = render_microscope_image(target, seed=1000 + seed)
            start = time.perf_counter()
            result = analyse_cells(truth.image)
            times.append((time.perf_counter() - start) * 1000)
            errors.append(abs(result.confluence - truth.confluence) * 100)
            drawn.append(truth.cell_count)
            counted.append(result.cell_count)
        log.print(
            f"| {target:.1f} | {np.mean(errors):.1f} | {np.mean(drawn):.0f} | {np.mean(counted):.0f} | {np.median(times):.0f} |"
        )
    log.write()


if __name__ == "__main__":
    main()
