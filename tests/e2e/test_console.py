"""The operator console in a real browser against the live stack (twin at max speed).

A person signs in with the operator token, starts change media from the page, watches the steps arrive from the
run's event stream, answers the run when the camera disagrees with the record of a refilled media bottle, and
sees the run finish. Screenshots of each state go to var/console/ for people to look at; the time from
navigation to the painted timeline of the finished run is printed and written there (not asserted)."""

from __future__ import annotations

import datetime as dt
import json
import os
import statistics
from collections.abc import Iterator
from typing import Any

import pytest

from .browser import SCREENSHOTS, chromium_fixture, first_paint_of_run, machine_note  # noqa: F401  (the fixture `chromium`)
from .conftest import TERMINAL, Cell, kill, start_stopped
from .test_workflows import assert_each_action_once

TOKEN = "console-operator-token"
AUTH_SETTING = "LABPOUR_ORCHESTRATOR_AUTH_TOKENS"
PARAMETERS = {"wash_ml": 30.0, "media_ml": 30.0}
DESKTOP = {"width": 1280, "height": 800}
TABLET = {"width": 820, "height": 1180}
POLL_MS = 300_000  # a wait in the page: the twin at max runs change media in tens of seconds on this machine


@pytest.fixture
def guarded_cell(cell: Cell) -> Iterator[Cell]:
    """The live orchestrator restarted with an operator token (the camera reads the media bottle to a few
    tens of mL, so a wrong bottle record stops the run for the operator at the default 4 sd)."""
    env = cell.stack.extra_env.setdefault("orchestrator", {})
    kill(cell, "orchestrator")
    env[AUTH_SETTING] = TOKEN
    start_stopped(cell.stack)
    cell.orchestrator.headers["Authorization"] = f"Bearer {TOKEN}"
    try:
        yield cell
    finally:
        cell.reset()
        kill(cell, "orchestrator")
        env.pop(AUTH_SETTING)
        cell.orchestrator.headers.pop("Authorization")
        start_stopped(cell.stack)


def shot(page: Any, name: str) -> None:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / f"{name}.png"), full_page=False)


def events_of(cell: Cell, run_id: str) -> list[str]:
    text = cell.orchestrator.get(f"/runs/{run_id}/events").text  # a finished run's stream ends
    return [line.removeprefix("event: ") for line in text.splitlines() if line.startswith("event: ")]


def test_operator_starts_watches_answers_and_sees_change_media_finish(chromium: Any, guarded_cell: Cell) -> None:
    cell = guarded_cell
    base = cell.stack.config.url("orchestrator")
    truth = cell.truth()["objects"]["media_bottle"]["liquid_ml"]
    # The media bottle was refilled by hand and its record still says 100 mL: the camera will disagree.
    stale = cell.orchestrator.patch("/inventory/media_bottle", json={"volume_ml": 100.0, "note": "before a refill"})
    assert stale.status_code == 200, stale.text
    runs_before = {r["run_id"] for r in cell.orchestrator.get("/runs").json()["runs"]}

    context = chromium.new_context(viewport=DESKTOP)
    page = context.new_page()
    page.set_default_timeout(30_000)
    requests: list[dict[str, Any]] = []
    page.on("request", lambda r: requests.append({"method": r.method, "url": r.url, "headers": r.headers}))
    try:
        # Tokens are configured: the page asks for one and reads nothing of the cell before it has it.
        page.goto(f"{base}/console")
        page.wait_for_selector("#login-form", state="visible")
        assert page.is_hidden("#app")
        assert not [r for r in requests if "/runs" in r["url"] or "/inventory" in r["url"]]
        shot(page, "01-sign-in")
        page.fill("#token", "not-the-token")
        page.click("#login-form button")
        page.wait_for_selector("#login-error:has-text('not accepted')")
        assert page.is_hidden("#app")
        page.fill("#token", TOKEN)
        page.click("#login-form button")
        page.wait_for_selector("#app", state="visible")
        page.wait_for_selector("#inventory-body tr[data-name=media_bottle]")
        assert "100.0 ± 2.0" in page.inner_text("#inventory-body tr[data-name=media_bottle]")
        page.wait_for_selector("#safety-mode:has-text('NORMAL')")

        # A volume beyond the flask's capacity is refused on the page, before anything is sent.
        page.select_option("#start-workflow", "change-media")
        page.fill("#start-parameters input[name=media_ml]", "5000")
        page.click("#start-button")
        page.wait_for_selector("[data-error-for='body.parameters.media_ml']:has-text('capacity')")
        assert not [r for r in requests if r["method"] == "POST" and r["url"].endswith("/runs")]

        for name, value in PARAMETERS.items():
            page.fill(f"#start-parameters input[name={name}]", str(value))
        page.dblclick("#start-button")  # a double click starts one run
        page.wait_for_selector("#run-body", state="visible")
        page.wait_for_function(
            "document.querySelectorAll('#timeline li.step[data-status=succeeded]').length >= 3", timeout=POLL_MS
        )
        started = [r for r in cell.orchestrator.get("/runs").json()["runs"] if r["run_id"] not in runs_before]
        assert len(started) == 1, started
        run_id = started[0]["run_id"]
        assert {k: started[0]["parameters"][k] for k in PARAMETERS} == PARAMETERS
        posts = [r for r in requests if r["method"] == "POST" and r["url"].endswith("/runs")]
        assert posts and len({r["headers"].get("idempotency-key") for r in posts}) == 1
        assert all(r["headers"].get("authorization") == f"Bearer {TOKEN}" for r in posts)
        shot(page, "02-running")

        # The camera reads the refilled bottle far from its record: the run waits, the page says what to do.
        answer_until(page, "volume-disagreement")
        assert cell.run(run_id)["status"] == "waitingForOperator"
        assert "media_bottle" in page.inner_text("#answer")
        # What the camera saw at the step that stopped the run, beside the answer.
        page.wait_for_function("[...document.querySelectorAll('#answer-images img')].some(i => i.complete && i.naturalWidth > 0)")
        page.wait_for_selector("#events :text('run.waitingForOperator')")
        shot(page, "03-waiting")
        page.fill("#answer-volume", f"{truth:.1f}")
        page.fill("#answer-note", "refilled by hand; weighed")
        page.dblclick("#answer-record-volume")  # a double click resumes once

        page.wait_for_selector("#run-status [data-status=finishedSuccessfully]", timeout=POLL_MS)
        run = cell.wait(run_id, TERMINAL)
        assert run["status"] == "finishedSuccessfully", run["reason"]
        events = events_of(cell, run_id)
        # Each wait answered once (the double click resumed once).
        assert events.count("run.waitingForOperator") == events.count("run.resumedByOperator") >= 1
        changes = cell.orchestrator.get("/inventory/changes", params={"name": "media_bottle"}).json()
        corrections = [c for c in changes if c["source"] == "correction"]
        assert corrections[0]["note"] == "refilled by hand; weighed"
        assert corrections[0]["changes"]["volume_ml"]["to"] == pytest.approx(round(truth, 1))
        resumes = [r for r in requests if r["method"] == "POST" and r["url"].endswith(f"/runs/{run_id}/resume")]
        assert resumes and all(r["headers"].get("idempotency-key") for r in resumes)
        # The finished run on the page: every step, the camera estimates with their images, each pour with its
        # plan and what the balance weighed.
        steps = len(run["steps"])
        page.wait_for_function(f"document.querySelectorAll('#timeline li.step').length === {steps}")
        assert page.locator("#timeline li.step[data-status=failed]").count() == 0
        assert page.locator("#run-images figure.estimate").count() == 2
        page.wait_for_function("[...document.querySelectorAll('#run-images img')].every(i => i.complete && i.naturalWidth > 0)")
        poured = [s for s in run["steps"] if s["kind"] == "pour" and s["status"] == "succeeded"]
        assert page.locator("#pours-body tr[data-status=succeeded]").count() == len(poured)
        assert page.locator("#answer").is_hidden()
        page.evaluate("document.activeElement.blur(); window.scrollTo(0, 0)")
        shot(page, "04-finished")
        page.screenshot(path=str(SCREENSHOTS / "04-finished-full.png"), full_page=True)

        timings = first_paint_of_run(page, f"{base}/console#run={run_id}", f"{base}/health")
        report_timing(run_id, steps, timings)

        page.set_viewport_size(TABLET)
        page.wait_for_selector("#timeline li.step")
        assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth")
        shot(page, "05-tablet")
    finally:
        context.close()


def signed_in(chromium: Any, url: str, viewport: dict[str, int] = DESKTOP) -> tuple[Any, Any]:
    context = chromium.new_context(viewport=viewport)
    page = context.new_page()
    page.set_default_timeout(30_000)
    page.goto(url)
    page.fill("#token", TOKEN)
    page.click("#login-form button")
    page.wait_for_selector("#app", state="visible")
    return context, page


def test_a_run_stopped_by_a_protective_stop_resumes_from_the_page_once_the_arm_is_released(
    chromium: Any, guarded_cell: Cell
) -> None:
    cell = guarded_cell
    base = cell.stack.config.url("orchestrator")
    # Something tripped the arm's safety before the run: the gateway refuses to move until it is released.
    stopped = cell.gateway.post("/stop")
    assert stopped.status_code == 200 and stopped.json()["safety_mode"] == "PROTECTIVE_STOP"
    run_id = cell.start("analyze-growth")
    context, page = signed_in(chromium, f"{base}/console#run={run_id}")
    try:
        page.wait_for_selector("#safety:has-text('PROTECTIVE_STOP')")
        page.wait_for_selector("#answer[data-answer=protective-stop]", state="visible", timeout=POLL_MS)
        resume = page.locator("#answer-resume")
        assert resume.is_disabled()
        page.check("#answer-checked")
        # Checked, but the arm is still stopped: the page will not resume into a protective stop.
        page.wait_for_selector("#resume-why:has-text('PROTECTIVE_STOP')")
        assert resume.is_disabled()
        shot(page, "06-protective-stop")
        released = cell.gateway.post("/unlock")  # the person releases the stop at the robot
        assert released.status_code == 200 and released.json()["safety_mode"] == "NORMAL"
        page.wait_for_selector("#answer-resume:enabled")
        page.dblclick("#answer-resume")
        page.wait_for_selector("#run-status [data-status=finishedSuccessfully]", timeout=POLL_MS)
        run = cell.wait(run_id, TERMINAL)
        assert run["status"] == "finishedSuccessfully", run["reason"]
        events = events_of(cell, run_id)
        assert events.count("run.waitingForOperator") == 1 and events.count("run.resumedByOperator") == 1
        assert_each_action_once(cell, run)
    finally:
        context.close()
        cell.gateway.post("/unlock")


def answer_until(page: Any, wanted: str, tries: int = 3) -> None:
    """Wait for the run to wait for the operator with ``wanted``; a service that did not answer in time on this
    busy machine is answered as a person would once it is back: resume."""
    for _ in range(tries):
        page.wait_for_selector("#answer[data-answer]", state="visible", timeout=POLL_MS)
        found = page.get_attribute("#answer", "data-answer")
        if found == wanted:
            return
        assert found == "service-unavailable", page.inner_text("#run-reason")
        print(f"console test: answered {page.inner_text('#run-reason')!r} with resume")
        page.click("#answer-resume")
        page.wait_for_selector("#answer", state="hidden", timeout=POLL_MS)
    raise AssertionError(f"the run did not wait with {wanted}")


def report_timing(run_id: str, steps: int, timings: list[dict[str, float]]) -> None:
    painted = statistics.median(t["run_painted"] for t in timings)
    fcp = statistics.median(t["fcp"] for t in timings if t["fcp"] is not None)
    baseline = statistics.median(t["baseline_health_fcp"] for t in timings)
    each = ", ".join(f"{t['run_painted']:.0f}" for t in timings)
    line = (
        f"console: a finished run of {steps} steps, {len(timings)} loads in chromium: first contentful paint "
        f"{fcp:.0f} ms, run timeline painted {painted:.0f} ms (medians; each {each} ms); baseline /health first "
        f"paint {baseline:.0f} ms: run painted = {painted / baseline:.1f} x the baseline"
    )
    print(line)
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    record = {
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "machine": machine_note(),
        "load_average": os.getloadavg()[0],
        "run_id": run_id,
        "steps": steps,
        "loads": timings,
        "median_fcp_ms": fcp,
        "median_run_painted_ms": painted,
        "median_baseline_health_fcp_ms": baseline,
    }
    with (SCREENSHOTS / "first-paint.jsonl").open("a") as out:
        out.write(json.dumps(record) + "\n")
