"""The fixed plan requests the planner's answers are pinned on, and the writer of their recorded answers.

    python -m tests.planner.plan_fixture   # rewrite tests/planner/data/plans.json from the planner as it is

Both plannable pairs, a spread of start volumes and targets, both methods, spill limits, and requests the pool
cannot answer (422). Rewrite the file only when the plans are meant to change (a grown pool, a new model); the
test compares every answer to it to 1e-9 on a machine whose floating-point paths are those it was recorded with
(:func:`floating_point_signature`), and more loosely elsewhere.
"""

from __future__ import annotations

import json
import platform
import tempfile
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from labpour.core.testing import serve_app
from labpour.planner.app import create_app
from labpour.planner.pool import shipped_pool_dir
from labpour.planner.settings import PlannerSettings

FIXTURE = Path(__file__).parent / "data" / "plans.json"
# Everything of a plan that depends on the planning (the trajectory and program follow from angle, hold and speed).
PLAN_FIELDS = (
    "stop_angle_deg",
    "stop_time_s",
    "angular_speed_deg_s",
    "predicted_received_ml",
    "predicted_spill_ml",
    "cost_ml",
    "near_pool_edge",
    "warnings",
    "simulated_start_volume_ml",
    "curve_pour",
    "pool_hash",
)
UNCERTAINTY_FIELDS = ("received_low_ml", "received_high_ml", "std_ml", "neighbours")
START_FRACTIONS = (0.0, 0.03, 0.12, 0.27, 0.41, 0.55, 0.68, 0.83, 0.96, 1.0)
TARGET_FRACTIONS = (0.04, 0.1, 0.2, 0.33, 0.5)
SPILL_LIMITS = (0.0, 0.5, 3.0)


def plan_requests(containers: dict[str, Any]) -> list[dict[str, Any]]:
    """The pinned requests, from the covered ranges ``GET /containers`` reports."""
    out: list[dict[str, Any]] = []
    for c in containers["containers"]:
        for r in c["receivers"]:
            lo, hi = r["start_volume_ml"]["low"], r["start_volume_ml"]["high"]
            base = {"container": c["name"], "receiver": r["receiver"]}
            for i, fs in enumerate(START_FRACTIONS):
                start = round(lo + fs * (hi - lo), 3)
                for j, ft in enumerate(TARGET_FRACTIONS):
                    body = {**base, "start_volume_ml": start, "target_volume_ml": round(ft * start, 3)}
                    for method in ("surface", "lookup"):
                        out.append({**body, "method": method})
                    if (i + j) % 3 == 0:  # a spill limit on a third of them, both methods
                        limit = SPILL_LIMITS[(i + j) % len(SPILL_LIMITS)]
                        out += [{**body, "method": m, "max_spill_ml": limit} for m in ("surface", "lookup")]
            # the default method (no "method" field) and a target far beyond what any pour delivers
            mid = round(0.5 * (lo + hi), 3)
            out.append({**base, "start_volume_ml": mid, "target_volume_ml": round(0.25 * mid, 3)})
            out.append({**base, "start_volume_ml": hi, "target_volume_ml": round(0.98 * hi, 3), "method": "surface"})
    return out


def recorded_answer(resp: httpx.Response) -> dict[str, Any]:
    """What the fixture keeps of one answer: the plan's fields, or the problem's status and fields."""
    body = resp.json()
    if resp.status_code != 200:
        return {"status": resp.status_code, "fields": sorted(e["field"] for e in body.get("errors", []))}
    return {"status": 200, **{k: body[k] for k in PLAN_FIELDS}, **{k: body["uncertainty"][k] for k in UNCERTAINTY_FIELDS}}


def floating_point_signature() -> dict[str, Any]:
    """What decides the last bits of the planner's numpy arithmetic here: numpy's version and the SIMD extensions
    its vectorised loops dispatch to on this CPU (exp, sums and products take other paths with AVX-512 than
    without), and the machine's architecture."""
    from numpy._core import _multiarray_umath as umath

    features = getattr(umath, "__cpu_features__", {})
    dispatch = getattr(umath, "__cpu_dispatch__", [])
    return {
        "numpy": np.__version__,
        "machine": platform.machine(),
        "simd_dispatched": sorted(name for name in dispatch if features.get(name)),
    }


def main() -> None:
    with tempfile.TemporaryDirectory() as state:
        settings = PlannerSettings(state_dir=Path(state), pool_dir=shipped_pool_dir(), log_level="WARNING")
        with serve_app(create_app(settings)) as url, httpx.Client(base_url=url, timeout=60) as client:
            requests = plan_requests(client.get("/containers").json())
            cases = [{"request": body, "answer": recorded_answer(client.post("/plan-pour", json=body))} for body in requests]
            pool_hash = client.get("/pool").json()["pool_hash"]
    fixture = {"pool_hash": pool_hash, "recorded_on": floating_point_signature(), "cases": cases}
    FIXTURE.write_text(json.dumps(fixture, indent=1) + "\n", encoding="utf-8")
    ok = sum(c["answer"]["status"] == 200 for c in cases)
    print(f"{len(cases)} requests ({ok} planned, {len(cases) - ok} refused) -> {FIXTURE}")


if __name__ == "__main__":
    main()
