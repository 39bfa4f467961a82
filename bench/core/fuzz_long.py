"""A long schemathesis run per service, by hand: ``python -m bench.core.fuzz_long [--scale N]``.

Each service is served in this process on a free loopback port with a bearer token, as the suite's bounded runs
are (tests/*/test_hostile_input.py), and fuzzed by the schemathesis CLI with its default checks but
positive_data_acceptance (labpour.core.testing.FUZZ_EXCLUDED_CHECKS), every phase including the stateful links
it infers. The gateway's twin runs at max speed with the raster camera; the orchestrator talks to a live gateway
with its step engine off, so nothing the fuzzer starts moves the arm. Not part of ``make bench`` (it takes tens of
minutes); the figures go to bench/results/fuzz-long.md with the date, commit and machine.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from labpour.core.testing import FUZZ_EXCLUDED_CHECKS, run_schemathesis, serve_app

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "bench" / "results" / "fuzz-long.md"
TOKEN = "fuzz-long-token"
SEED = 20261217
EVENT_STREAM = ("--exclude-path", "/runs/{run_id}/events")  # stays open while its run lives


@contextmanager
def planner(state: Path) -> Iterator[str]:
    from labpour.planner.app import create_app
    from labpour.planner.settings import PlannerSettings

    with serve_app(create_app(PlannerSettings(state_dir=state, auth_tokens=[TOKEN], log_level="ERROR"))) as url:
        yield url


@contextmanager
def vision(state: Path) -> Iterator[str]:
    from labpour.vision.app import create_app
    from labpour.vision.settings import VisionSettings

    with serve_app(create_app(VisionSettings(state_dir=state, auth_tokens=[TOKEN], log_level="ERROR")),
                   timeout_s=120) as url:
        yield url


def gateway_app(state: Path, token: str | None) -> Any:
    from labpour.gateway.app import create_app
    from labpour.gateway.settings import GatewaySettings

    return create_app(GatewaySettings(state_dir=state, speed_factor="max", serve_ur_sockets=False,
                                      camera_method="raster", auth_tokens=[token] if token else [], log_level="ERROR"))


@contextmanager
def gateway(state: Path) -> Iterator[str]:
    with serve_app(gateway_app(state, TOKEN), timeout_s=60) as url:
        yield url


@contextmanager
def orchestrator(state: Path) -> Iterator[str]:
    from labpour.orchestrator.app import create_app
    from labpour.orchestrator.settings import OrchestratorSettings

    with serve_app(gateway_app(state / "gateway", None), timeout_s=60) as gateway_url:
        dead = "http://127.0.0.1:9"  # vision and planner: not needed with the engine off
        settings = OrchestratorSettings(state_dir=state / "orchestrator", gateway_url=gateway_url, planner_url=dead,
                                        vision_url=dead, engine=False, auth_tokens=[TOKEN], log_level="ERROR")
        with serve_app(create_app(settings)) as url:
            yield url


# Max examples per operation, each enough for more than 2000 cases on its service.
SERVICES = {"pour-planner": (planner, 400, ()), "vision": (vision, 350, ()), "robot-gateway": (gateway, 200, ()),
            "orchestrator": (orchestrator, 80, EVENT_STREAM)}


def commit() -> str:
    out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=False)
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True,
                           text=True, check=False).stdout.strip()
    return out.stdout.strip() + ("-dirty" if dirty else "")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scale", type=float, default=1.0, help="multiply every service's max examples")
    parser.add_argument("--only", nargs="*", default=list(SERVICES), choices=list(SERVICES))
    args = parser.parse_args()
    rows = []
    for name in args.only:
        serve, examples, extra = SERVICES[name]
        n = max(1, round(examples * args.scale))
        with tempfile.TemporaryDirectory() as tmp:
            state = Path(tmp)
            with serve(state / "state") as url:
                report = run_schemathesis(url, token=TOKEN, max_examples=n, seed=SEED, report_path=state / "report.json",
                                          timeout_s=3600, extra_args=extra)
        failures = {f["code"]: f["count"] for f in report["failures"]}
        rows.append({"service": name, "max_examples": n, "cases": report["test_cases"]["generated"],
                     "operations": report["operations"]["tested"], "failures": failures, "errors": len(report["errors"]),
                     "stateful": report["phases"]["stateful"]["status"], "wall_s": round(report["running_time"], 1)})
        print(rows[-1], flush=True)
        if failures or report["errors"]:
            print(report["output_tail"])
    write(rows)


def write(rows: list[dict[str, Any]]) -> None:
    lines = [
        "# Long schemathesis run per service (generated by `python -m bench.core.fuzz_long`)",
        "",
        f"- date: {datetime.datetime.now(datetime.UTC).strftime('%Y-%m-%d %H:%M UTC')}",
        f"- commit: {commit()}",
        f"- machine: {platform.node()}, {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}",
        f"- schemathesis {version()}, seed {SEED}, default checks but {', '.join(FUZZ_EXCLUDED_CHECKS)}, with a bearer "
        "token, all phases (examples, coverage, fuzzing, stateful)",
        "- server errors are ST101, schema violations ST2xx/ST3xx (response schema, content type, negative data "
        "accepted), undocumented statuses ST3xx (status code conformance): every failure is counted below",
        "",
        "| service | max examples | cases | operations | stateful phase | failures | errors | wall (s) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        failures = ", ".join(f"{code}: {count}" for code, count in r["failures"].items()) or "0"
        lines.append(f"| {r['service']} | {r['max_examples']} | {r['cases']} | {r['operations']} | {r['stateful']} | "
                     f"{failures} | {r['errors']} | {r['wall_s']} |")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text("\n".join(lines) + "\n")
    print(f"wrote {RESULTS}")


def version() -> str:
    from importlib.metadata import version as dist_version

    return dist_version("schemathesis")


if __name__ == "__main__":
    main()
