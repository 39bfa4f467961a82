"""The container catalogue's geometry functions: volume at a height (upright and tilted, one height and many), fill
height for a volume, the liquid's exit point, the meshes (``python -m labpour.core.containers --bench``'s timings,
best of 5), and importing the catalogue in a fresh interpreter (best of ``--imports``).

``python -m bench.core.bench_containers [--container Gibco_500mL] [--imports 5]``; written, with date, commit and
machine, to bench/results/core_containers.md.
"""

from __future__ import annotations

import argparse
import subprocess
import sys

from bench.results import ResultLog, arguments
from labpour.core.containers.__main__ import bench

IMPORT = "import time; t = time.perf_counter(); import labpour.core.containers; print(time.perf_counter() - t)"


def import_s() -> float:
    """Seconds to import the catalogue (all containers) in a fresh interpreter."""
    out = subprocess.run([sys.executable, "-c", IMPORT], capture_output=True, text=True, check=True)
    return float(out.stdout.strip())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--container", default="Gibco_500mL")
    parser.add_argument("--imports", type=int, default=5)
    args = parser.parse_args()
    log = ResultLog("core_containers", "Container catalogue: geometry function timings")
    log.print(arguments(args))
    log.print("")
    for line in bench(args.container).splitlines():
        log.print(line)
    fastest = min(import_s() for _ in range(args.imports))
    log.print(f"importing the catalogue, fresh interpreter (best of {args.imports}): {fastest:.3f} s")
    log.write()


if __name__ == "__main__":
    main()
