"""A real browser for the page tests: Debian's chromium driven by Playwright (no browser download).

Where no browser can be had (Playwright not installed, no chromium binary, or it does not start), the test is
skipped with the reason, which pytest prints in its summary (``-ra``). The console's first-paint benchmark
(``bench.orchestrator.bench_console_first_paint``) launches and measures the page with the same functions."""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

CANDIDATES = ("chromium", "chromium-browser", "google-chrome")
REPO = Path(__file__).resolve().parents[2]
SCREENSHOTS = REPO / "var" / "console"


def chromium_path() -> str | None:
    configured = os.environ.get("LABPOUR_CHROMIUM")
    if configured:
        return configured
    for name in CANDIDATES:
        found = shutil.which(name)
        if found:
            return found
    return None


def launch(playwright: Any, executable: str) -> Any:
    """Headless chromium at ``executable``, as the page tests and the first-paint benchmark run it."""
    return playwright.chromium.launch(executable_path=executable, args=["--no-sandbox"])


# Module scope: while Playwright's sync API is open it holds a running event loop on the main thread, so
# any later test's asyncio.run() would fail; it must close with the page tests' module.
@pytest.fixture(scope="module", name="chromium")
def chromium_fixture() -> Iterator[Any]:
    """The browser, shared by a module's page tests (import ``chromium_fixture`` to use ``chromium``)."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as exc:
        pytest.skip(f"no browser: the Python package playwright is not installed ({exc}); pip install -r requirements-dev.txt")
    executable = chromium_path()
    if executable is None:
        pytest.skip(
            "no browser: no chromium on PATH (apt-get install chromium, as `make test` does as root; or set LABPOUR_CHROMIUM)"
        )
    with sync_playwright() as playwright:
        try:
            launched = launch(playwright, executable)
        except Exception as exc:  # a browser that does not start is no browser to test with
            pytest.skip(f"no browser: {executable} did not start: {str(exc).splitlines()[0]}")
        try:
            yield launched
        finally:
            launched.close()


def machine_note() -> str:
    """Date, commit and machine, for a figure written to var/."""
    from labpour.core.provenance import provenance

    facts = provenance(REPO)
    return f"{facts['date']}, commit {facts['commit']}, {facts['machine']}"


def paint_of_run(page: Any, url: str, baseline_url: str) -> dict[str, float]:
    """One load of the console on a finished run: ms from navigation start to the first contentful paint and to
    the frame after the run's timeline was drawn (the console's own ``performance.mark``); beside it, the first
    contentful paint of the orchestrator's ``/health`` (a few bytes of JSON) just before, as the machine's
    baseline."""
    page.goto("about:blank")
    page.goto(baseline_url)
    page.wait_for_function("performance.getEntriesByName('first-contentful-paint').length > 0")
    baseline = page.evaluate("performance.getEntriesByName('first-contentful-paint')[0].startTime")
    page.goto("about:blank")
    page.goto(url)
    page.wait_for_function("performance.getEntriesByName('console:run-painted').length > 0")
    timing: dict[str, float] = page.evaluate("""() => ({
        fcp: (performance.getEntriesByName('first-contentful-paint')[0] || {}).startTime ?? null,
        run_rendered: performance.getEntriesByName('console:run-rendered')[0].startTime,
        run_painted: performance.getEntriesByName('console:run-painted')[0].startTime,
        dom_content_loaded: performance.getEntriesByType('navigation')[0].domContentLoadedEventEnd})""")
    return {**timing, "baseline_health_fcp": baseline}


def first_paint_of_run(page: Any, url: str, baseline_url: str, loads: int = 5) -> list[dict[str, float]]:
    """``paint_of_run`` ``loads`` times on one page (its cache warm after the first)."""
    return [paint_of_run(page, url, baseline_url) for _ in range(loads)]
