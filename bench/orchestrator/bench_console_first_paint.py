"""The operator console's first paint in headless chromium, on a finished change media run, beside the
orchestrator's ``/health`` painted in the same browser just before each load as the machine's baseline.

The benchmark starts its own stack (the twin at ``max``), runs change media once from a reset cell (``--media-ml``
and ``--wash-ml``, 30 mL each as the console's browser test pours), then loads ``/console#run=<id>`` ``--loads``
times in two ways:

- **first visit**: a new browser context per load (no cache, no storage), as a person opening the console;
- **reload**: one page loaded again and again, its cache warm after one load that is not counted (what the
  console's browser test in tests/e2e measures).

Per load: ms from navigation start to the first contentful paint, to DOMContentLoaded, and to the frame after the
run's timeline was drawn (the console's ``performance.mark("console:run-painted")``); p50 and p95 over the loads,
and the run painted against the baseline's first paint. Needs Playwright (requirements-dev.txt) and a chromium
(``make browser``; or ``LABPOUR_CHROMIUM``). Written, with date, commit, machine and the arguments, to
bench/results/console-first-paint.md (and .json).

Usage: ``python -m bench.orchestrator.bench_console_first_paint [--loads 20]``
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

from bench.orchestrator.common import Lims, start
from bench.results import arguments, write_json, write_markdown
from labpour.core.provenance import machine
from labpour.core.stack import REPO_ROOT
from tests.e2e.browser import chromium_path, launch, paint_of_run

VIEWPORT = {"width": 1280, "height": 800}  # the console test's desktop
MEASURES = {
    "run_painted": "run timeline painted",
    "fcp": "first contentful paint",
    "dom_content_loaded": "DOMContentLoaded",
    "baseline_health_fcp": "baseline: `/health` first contentful paint",
}


def spread(values: list[float]) -> dict[str, float]:
    """p50 and p95 (inclusive quantiles: with 20 loads the p95 lies between the two slowest)."""
    p95 = statistics.quantiles(values, n=20, method="inclusive")[18] if len(values) > 1 else values[0]
    figures = {"p50": statistics.median(values), "p95": p95, "min": min(values), "max": max(values)}
    return {k: round(v, 1) for k, v in figures.items()}


def first_visits(browser: Any, url: str, baseline_url: str, loads: int) -> list[dict[str, float]]:
    timings = []
    for _ in range(loads):
        context = browser.new_context(viewport=VIEWPORT)
        try:
            timings.append(paint_of_run(context.new_page(), url, baseline_url))
        finally:
            context.close()
    return timings


def reloads(browser: Any, url: str, baseline_url: str, loads: int) -> list[dict[str, float]]:
    context = browser.new_context(viewport=VIEWPORT)
    try:
        page = context.new_page()
        paint_of_run(page, url, baseline_url)  # fills the cache; not counted
        return [paint_of_run(page, url, baseline_url) for _ in range(loads)]
    finally:
        context.close()


MODES: dict[str, Callable[[Any, str, str, int], list[dict[str, float]]]] = {
    "first visit": first_visits,
    "reload": reloads,
}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--loads", type=int, default=20, help="loads of the page per way of loading it")
    parser.add_argument("--media-ml", type=float, default=30.0)
    parser.add_argument("--wash-ml", type=float, default=30.0)
    parser.add_argument("--label", default="console-first-paint", help="the results files' name")
    args = parser.parse_args()
    executable = chromium_path()
    if executable is None:
        print("no chromium on PATH (make browser, or set LABPOUR_CHROMIUM): nothing measured, no result file written")
        return 0
    from playwright.sync_api import sync_playwright

    started_on = machine()
    stack = start("console")
    try:
        lims = Lims(stack)
        lims.reset()
        started = time.monotonic()
        run = lims.run("change-media", {"media_ml": args.media_ml, "wash_ml": args.wash_ml})
        run_wall_s = time.monotonic() - started
        if run["status"] != "finishedSuccessfully":
            print(f"change media did not finish ({run['status']}: {run.get('reason')}): nothing measured", file=sys.stderr)
            return 1
        base = stack.config.url("orchestrator")
        url, baseline_url = f"{base}/console#run={run['run_id']}", f"{base}/health"
        with sync_playwright() as playwright:
            browser = launch(playwright, executable)
            try:
                version = browser.version
                measured = {mode: load(browser, url, baseline_url, args.loads) for mode, load in MODES.items()}
            finally:
                browser.close()
    finally:
        stack.down()

    steps = len(run["steps"])
    figures: dict[str, Any] = {
        "arguments": vars(args),
        "browser": f"chromium {version} (headless, {executable})",
        "run": {"workflow": "change-media", "steps": steps, "wall_s": round(run_wall_s, 1)},
        "modes": {},
    }
    lines = [
        arguments(args),
        "",
        f"{figures['browser']}, viewport {VIEWPORT['width']}×{VIEWPORT['height']}; a finished change media run of "
        f"{steps} steps (run in {run_wall_s:.0f} s on the twin at `max`). ms from navigation start, p50 / p95 over "
        f"{args.loads} loads each:",
        "",
        "| loads | " + " | ".join(MEASURES.values()) + " | run painted / baseline (p50) |",
        "|---" * (len(MEASURES) + 2) + "|",
    ]
    for mode, timings in measured.items():
        summary = {key: spread([t[key] for t in timings if t[key] is not None]) for key in MEASURES}
        ratio = summary["run_painted"]["p50"] / summary["baseline_health_fcp"]["p50"]
        figures["modes"][mode] = {
            "summary": summary,
            "run_painted_over_baseline_p50": round(ratio, 2),
            "loads": [{k: v if v is None else round(v, 1) for k, v in t.items()} for t in timings],
        }
        cells = [f"{summary[key]['p50']:.0f} / {summary[key]['p95']:.0f}" for key in MEASURES]
        lines.append(f"| {mode} | " + " | ".join(cells) + f" | {ratio:.1f} × |")
    lines += [
        "",
        "Each load's run painted, ms:",
        "",
        *(f"- {mode}: " + ", ".join(f"{t['run_painted']:.0f}" for t in timings) for mode, timings in measured.items()),
        "",
    ]
    print("\n".join(lines))
    path = write_markdown(args.label, "The console's first paint in chromium", lines, started_on=started_on)
    write_json(args.label, figures, started_on=started_on)
    print(f"written to {path.relative_to(REPO_ROOT)} and .json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
