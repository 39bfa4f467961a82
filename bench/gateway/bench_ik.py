"""IK time (goal: median ≤ 1 ms): tracking a nearby pose (the controller's case) and from scratch.

Written, with date, commit and machine, to bench/results/gateway_ik.md.
"""

from __future__ import annotations

import math
import time

import numpy as np

from bench.results import ResultLog
from labpour.gateway.kinematics import UR5eKinematics


def main() -> None:
    log = ResultLog("gateway_ik", "Gateway: inverse kinematics time (goal: median ≤ 1 ms when tracking)")
    kin = UR5eKinematics(seed=0)
    rng = np.random.default_rng(0)
    n = 2000
    near, scratch, failures = [], [], 0
    for _ in range(n):
        q = rng.uniform(-math.pi, math.pi, 6)
        pose = kin.forward(q)
        t = time.perf_counter()
        res = kin.inverse(pose, q + rng.normal(0, 0.05, 6))
        near.append(time.perf_counter() - t)
        t = time.perf_counter()
        res2 = kin.inverse(pose, rng.uniform(-math.pi, math.pi, 6))
        scratch.append(time.perf_counter() - t)
        failures += (not res.ok) + (not res2.ok)
    for name, times in (("seed within 0.05 rad (tracking)", near), ("random seed (from scratch)", scratch)):
        ms = np.array(times) * 1000
        log.print(
            f"IK {name}: median {np.median(ms):.3f} ms, p90 {np.percentile(ms, 90):.3f} ms, "
            f"p99 {np.percentile(ms, 99):.3f} ms over {n} random reachable poses"
        )
    log.print(f"failures: {failures} of {2 * n}")
    log.write()


if __name__ == "__main__":
    main()
