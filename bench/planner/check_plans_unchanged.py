"""Whether the planner at this checkout answers random ``POST /plan-pour`` requests exactly as it did at a revision.

    python -m bench.planner.check_plans_unchanged --against REV [--n 3000] [--seed 5]

A faster planner must plan the same pours to the last bit: the pinned-plan test holds a fixed set of requests to
1e-9, this holds thousands of random ones to equality. The planner and core library at ``REV`` are unpacked
(``git archive``) into a temporary folder; each side answers the same requests in its own interpreter, through its
app in-process, and the answers are compared field by field: every field of the plan (stop angle, hold, predictions,
uncertainty, warnings, chosen pool row) and every 422 refusal must be equal; the trajectory's numbers (they follow
from the plan through the pour's rotation) are compared too, and their largest difference is reported. Requests:
both pairs, start volumes across the covered range, targets 2-60 % of the start, a spill limit on a fifth of them,
the default method on all but a tenth (lookup). Writes ``bench/results/planner_plans_unchanged.md``; exits 1 where a
plan differs.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path
from typing import Any

from bench.results import ROOT, ResultLog

SOURCES = ("libs/core/src", "services/pour-planner/src")
TRAJECTORY_NUMBERS = ("exit_point", "rotation_axis", "waypoints", "start_tcp_pose")
DUMP = """
import json, logging, sys, tempfile
from pathlib import Path
from fastapi.testclient import TestClient
from labpour.planner.app import create_app
from labpour.planner.settings import PlannerSettings
requests = json.loads(Path(sys.argv[1]).read_text())
with tempfile.TemporaryDirectory() as state:
    settings = PlannerSettings(state_dir=Path(state), log_level="WARNING")
    with TestClient(create_app(settings)) as client:
        logging.disable(logging.WARNING)  # a line per request otherwise
        answers = [[r.status_code, r.json()] for r in (client.post("/plan-pour", json=body) for body in requests)]
Path(sys.argv[2]).write_text(json.dumps(answers))
"""


def random_requests(n: int, seed: int) -> list[dict[str, Any]]:
    """``n`` requests over the plannable pairs' covered start volumes (read from the checkout's own planner)."""
    from fastapi.testclient import TestClient

    from labpour.planner.app import create_app
    from labpour.planner.settings import PlannerSettings

    with tempfile.TemporaryDirectory() as state, TestClient(create_app(PlannerSettings(state_dir=Path(state)))) as c:
        pairs = [(e["name"], r) for e in c.get("/containers").json()["containers"] for r in e["receivers"]]
    rng = random.Random(seed)
    out = []
    for i in range(n):
        name, r = pairs[i % len(pairs)]
        start = rng.uniform(r["start_volume_ml"]["low"], r["start_volume_ml"]["high"])
        body: dict[str, Any] = {
            "container": name,
            "receiver": r["receiver"],
            "start_volume_ml": start,
            "target_volume_ml": rng.uniform(0.02, 0.6) * start,
        }
        if rng.random() < 0.2:
            body["max_spill_ml"] = rng.choice([0.0, rng.uniform(0.0, 5.0)])
        if rng.random() < 0.1:
            body["method"] = "lookup"
        out.append(body)
    return out


def answers(sources: list[Path], requests: Path, out: Path) -> list[list[Any]]:
    """Each request's (status, body) from the planner whose source folders are ``sources``."""
    path = os.pathsep.join([*map(str, sources), *(p for p in sys.path if p)])
    subprocess.run([sys.executable, "-c", DUMP, str(requests), str(out)], check=True, env={**os.environ, "PYTHONPATH": path})
    return list(json.loads(out.read_text()))


def largest_difference(a: Any, b: Any) -> float:
    """The largest absolute difference between the numbers of two equally shaped JSON values (inf if the shapes
    differ)."""
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return math.inf
        return max((largest_difference(a[k], b[k]) for k in a), default=0.0)
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return math.inf
        return max((largest_difference(x, y) for x, y in zip(a, b, strict=True)), default=0.0)
    if isinstance(a, int | float) and isinstance(b, int | float) and not isinstance(a, bool):
        return abs(a - b)
    return 0.0 if a == b else math.inf


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--against", required=True, help="the revision whose planner gives the reference answers")
    ap.add_argument("--n", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=5)
    args = ap.parse_args()
    rev = subprocess.run(["git", "rev-parse", "--short=12", args.against], cwd=ROOT, capture_output=True, text=True, check=True)
    log = ResultLog("planner_plans_unchanged", f"Plans at this commit against {rev.stdout.strip()}'s")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        archive = subprocess.run(["git", "archive", args.against, *SOURCES], cwd=ROOT, capture_output=True, check=True)
        (work / "old.tar").write_bytes(archive.stdout)
        with tarfile.open(work / "old.tar") as tar:
            tar.extractall(work / "old", filter="data")
        requests = random_requests(args.n, args.seed)
        (work / "requests.json").write_text(json.dumps(requests))
        old = answers([work / "old" / s for s in SOURCES], work / "requests.json", work / "old.json")
        new = answers([ROOT / s for s in SOURCES], work / "requests.json", work / "new.json")
    differing, trajectory_diff, urscripts = [], 0.0, 0
    for i, ((status_old, body_old), (status_new, body_new)) in enumerate(zip(old, new, strict=True)):
        if status_old != 200 or status_new != 200:
            for body in (body_old, body_new):
                body.pop("request_id", None)  # a fresh one per request
            if [status_old, body_old] != [status_new, body_new]:
                differing.append(i)
            continue
        plan_old = {k: v for k, v in body_old.items() if k not in ("trajectory", "urscript")}
        plan_new = {k: v for k, v in body_new.items() if k not in ("trajectory", "urscript")}
        same = plan_old == plan_new and all(
            body_old["trajectory"][k] == body_new["trajectory"][k] for k in body_old["trajectory"] if k not in TRAJECTORY_NUMBERS
        )
        if not same:
            differing.append(i)
        for k in TRAJECTORY_NUMBERS:
            trajectory_diff = max(trajectory_diff, largest_difference(body_old["trajectory"][k], body_new["trajectory"][k]))
        urscripts += body_old["urscript"] != body_new["urscript"]
    planned = sum(status == 200 for status, _ in new)
    log.print(f"requests: {len(requests)} (seed {args.seed}); planned {planned}, refused {len(requests) - planned}")
    log.print(f"plans or refusals that differ: {len(differing)}" + (f" (requests {differing[:20]})" if differing else ""))
    log.print(f"largest difference of a trajectory number (m, rad, deg, s): {trajectory_diff:.3g}")
    log.print(f"URScript programs whose text differs: {urscripts}")
    log.write()
    return 1 if differing else 0


if __name__ == "__main__":
    sys.exit(main())
