"""Contract tests of the run views a LIMS polls: ETag / If-None-Match → 304, a tag that changes with
the run (and with the queue ahead of it), cursor pages that stay whole while runs are added, and
SSE streams that give several subscribers every event, in order."""

from __future__ import annotations

import json
import threading

import httpx
from fastapi.testclient import TestClient

from labpour.core.testing import eventually, serve_app
from labpour.orchestrator.app import create_app

from .conftest import FLASK, settings_for, stock_cell

PROBLEM = "application/problem+json"


def test_a_run_view_carries_an_etag_and_answers_304_while_unchanged(tmp_path) -> None:
    with TestClient(create_app(settings_for(tmp_path, engine=False))) as client:
        stock_cell(client)
        ahead = client.post("/runs", json={"workflow": "analyze-growth"}).json()["run_id"]
        run_id = client.post("/runs", json={"workflow": "change-media"}).json()["run_id"]
        first = client.get(f"/runs/{run_id}")
        tag = first.headers["etag"]
        assert first.status_code == 200 and tag.startswith('"') and first.headers["cache-control"] == "no-cache"
        assert first.json()["queue_position"] == 2
        for header in (tag, f"W/{tag}", f'"other", {tag}', "*"):
            again = client.get(f"/runs/{run_id}", headers={"If-None-Match": header})
            assert again.status_code == 304, header
            assert again.content == b"" and again.headers["etag"] == tag
        assert client.get(f"/runs/{run_id}", headers={"If-None-Match": '"other"'}).status_code == 200
        # The run ahead leaves the queue: this run's view (queue position 1) gets a new tag.
        assert client.post(f"/runs/{ahead}/cancel").status_code == 200
        moved = client.get(f"/runs/{run_id}", headers={"If-None-Match": tag})
        assert moved.status_code == 200 and moved.json()["queue_position"] == 1
        assert moved.headers["etag"] != tag
        # The run itself changes.
        assert client.post(f"/runs/{run_id}/cancel").status_code == 200
        cancelled = client.get(f"/runs/{run_id}", headers={"If-None-Match": moved.headers["etag"]})
        assert cancelled.status_code == 200 and cancelled.json()["status"] == "cancelled"
        assert cancelled.headers["etag"] not in (tag, moved.headers["etag"])
        assert client.get(f"/runs/{run_id}", headers={"If-None-Match": cancelled.headers["etag"]}).status_code == 304
        missing = client.get("/runs/run_missing", headers={"If-None-Match": "*"})
        assert missing.status_code == 404 and missing.headers["content-type"].startswith(PROBLEM)
        # Served from the cache or built, a view gets the kit's request id and is counted under its route.
        served = client.get(f"/runs/{run_id}", headers={"X-Request-ID": "poll-1"})
        assert served.headers["x-request-id"] == "poll-1"
        metrics = client.get("/metrics").text
        assert 'labpour_http_requests_total{method="GET",route="/runs/{run_id}",status="304"}' in metrics
        assert 'labpour_http_requests_total{method="GET",route="/runs/{run_id}",status="404"}' in metrics


def test_a_poll_with_the_current_tag_gets_the_routes_304_and_a_changed_run_its_new_view(tmp_path) -> None:
    """A conditional GET whose tag is current is answered before the routing (the kit's fast path);
    one it leaves to the route (here: with If-Modified-Since, which neither evaluates) gets the same."""
    with TestClient(create_app(settings_for(tmp_path, engine=False))) as client:
        stock_cell(client)
        run_id = client.post("/runs", json={"workflow": "change-media"}).json()["run_id"]
        tag = client.get(f"/runs/{run_id}").headers["etag"]
        fast = client.get(f"/runs/{run_id}", headers={"If-None-Match": tag, "X-Request-ID": "poll-2"})
        by_route = client.get(f"/runs/{run_id}", headers={"If-None-Match": tag, "If-Modified-Since": "x"})
        assert fast.status_code == by_route.status_code == 304 and fast.content == by_route.content == b""
        assert set(fast.headers) == set(by_route.headers) == {"etag", "cache-control", "x-request-id"}
        assert fast.headers["etag"] == tag and fast.headers["cache-control"] == "no-cache"
        assert fast.headers["x-request-id"] == "poll-2" and len(by_route.headers["x-request-id"]) == 32
        for header in (f"W/{tag}", f'"other", {tag}', f'"a",W/{tag} , "b"', "*"):
            assert client.get(f"/runs/{run_id}", headers={"If-None-Match": header}).status_code == 304, header
        # The run changes: the tag the poller holds is stale, it gets the view and its new tag.
        assert client.post(f"/runs/{run_id}/cancel").status_code == 200
        changed = client.get(f"/runs/{run_id}", headers={"If-None-Match": tag})
        assert changed.status_code == 200 and changed.json()["status"] == "cancelled"
        new = changed.headers["etag"]
        assert new != tag and client.get(f"/runs/{run_id}", headers={"If-None-Match": new}).status_code == 304
        assert client.get(f"/runs/{run_id}", headers={"If-None-Match": tag}).status_code == 200
        for header in ("*", tag):
            missing = client.get("/runs/run_missing", headers={"If-None-Match": header})
            assert missing.status_code == 404 and missing.headers["content-type"].startswith(PROBLEM)
            assert missing.json()["errors"][0]["field"] == "path.run_id"
        metrics = client.get("/metrics").text
        assert 'labpour_http_requests_total{method="GET",route="/runs/{run_id}",status="304"} 7.0' in metrics


def test_a_conditional_poll_passes_the_same_auth_as_the_route(tmp_path) -> None:
    """With tokens configured, reads are open and writes are not (the kit's policy): a conditional
    GET gets what the route gives it, whatever its Authorization, and a write without a token is
    still a 401."""
    token = "op-token"
    with TestClient(create_app(settings_for(tmp_path, auth_tokens=[token], engine=False))) as client:
        authorized = {"Authorization": f"Bearer {token}"}
        assert client.put("/inventory/flask_1", json=FLASK).status_code == 401
        assert client.put("/inventory/flask_1", json=FLASK, headers=authorized).status_code == 200
        run_id = client.post("/runs", json={"workflow": "analyze-growth"}, headers=authorized).json()["run_id"]
        tag = client.get(f"/runs/{run_id}").headers["etag"]
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "Basic eDp5"}, authorized):
            by_route = client.get(f"/runs/{run_id}", headers={"If-None-Match": tag, "If-Modified-Since": "x", **headers})
            fast = client.get(f"/runs/{run_id}", headers={"If-None-Match": tag, **headers})
            assert fast.status_code == by_route.status_code == 304, headers
        refused = client.post(f"/runs/{run_id}/cancel", headers={"If-None-Match": tag})
        assert refused.status_code == 401 and refused.headers["content-type"].startswith(PROBLEM)


def test_a_run_view_changes_its_etag_with_every_step_the_engine_journals(client: TestClient) -> None:
    stock_cell(client)
    run_id = client.post("/runs", json={"workflow": "analyze-growth"}).json()["run_id"]
    seen: dict[str, str] = {}  # ETag -> body of the view it tagged

    def stopped() -> bool:
        reply = client.get(f"/runs/{run_id}")
        assert seen.setdefault(reply.headers["etag"], reply.text) == reply.text, "one tag for two bodies"
        return bool(reply.json()["status"] == "waitingForOperator")

    eventually(stopped, 30, what="the run to wait for the operator")
    client.post(f"/runs/{run_id}/abort")
    final = client.get(f"/runs/{run_id}")
    assert final.json()["status"] == "finishedWithError" and final.headers["etag"] not in seen


def test_cursor_pages_have_no_duplicates_or_omissions_while_runs_are_added(tmp_path) -> None:
    with TestClient(create_app(settings_for(tmp_path, engine=False))) as client:
        stock_cell(client)

        kinds: dict[str, str] = {}  # run id -> workflow, in creation order

        def add(workflow: str) -> str:
            run_id = str(client.post("/runs", json={"workflow": workflow}).json()["run_id"])
            kinds[run_id] = workflow
            return run_id

        before = [add("analyze-growth" if i % 3 else "change-media") for i in range(8)]
        page = client.get("/runs", params={"limit": 3}).json()
        assert page["total"] == 8 and page["next_cursor"]
        seen = [r["run_id"] for r in page["runs"]]
        while page["next_cursor"]:
            add("analyze-growth"), add("change-media")  # newer than every page still to come
            page = client.get("/runs", params={"limit": 3, "cursor": page["next_cursor"]}).json()
            seen += [r["run_id"] for r in page["runs"]]
        assert seen == before[::-1]
        assert page["total"] == len(kinds) > 8
        # Filters apply to every page; the last page says so with a null cursor.
        filtered: list[str] = []
        cursor = None
        while True:
            params: dict[str, str | int] = {"limit": 2, "workflow": "change-media"}
            if cursor:
                params["cursor"] = cursor
            page = client.get("/runs", params=params).json()
            filtered += [r["run_id"] for r in page["runs"]]
            cursor = page["next_cursor"]
            if cursor is None:
                break
        assert filtered == [r for r in reversed(kinds) if kinds[r] == "change-media"] and len(filtered) == page["total"]
        # Offset pages still work; a page's runs are the same views GET /runs/{id} serves.
        offset_page = client.get("/runs", params={"limit": 2, "offset": 1}).json()
        newest = client.get("/runs", params={"limit": 3}).json()["runs"]
        assert offset_page["runs"] == newest[1:3]
        assert offset_page["runs"][0] == client.get(f"/runs/{newest[1]['run_id']}").json()
        for params in ({"cursor": "bm9wZQ"}, {"cursor": "%%%"}, {"cursor": page_cursor(client), "offset": 2}):
            bad = client.get("/runs", params=params)
            assert bad.status_code == 422 and bad.headers["content-type"].startswith(PROBLEM), params
            field = "query.offset" if "offset" in params else "query.cursor"
            assert bad.json()["errors"][0]["field"] == field


def page_cursor(client: TestClient) -> str:
    return str(client.get("/runs", params={"limit": 1}).json()["next_cursor"])


def test_sse_gives_every_subscriber_every_event_in_order(tmp_path) -> None:
    subscribers = 5
    with serve_app(create_app(settings_for(tmp_path))) as url, httpx.Client(base_url=url, timeout=30) as client:
        stock_cell(client)  # type: ignore[arg-type]
        run_id = client.post("/runs", json={"workflow": "analyze-growth"}).json()["run_id"]
        eventually(lambda: client.get(f"/runs/{run_id}").json()["status"] == "waitingForOperator", 30, what="the operator wait")
        received: list[list[dict]] = [[] for _ in range(subscribers)]
        errors: list[BaseException] = []

        def listen(into: list[dict]) -> None:
            try:
                with httpx.stream("GET", f"{url}/runs/{run_id}/events", timeout=60) as reply:
                    for line in reply.iter_lines():
                        if line.startswith("data: "):
                            into.append(json.loads(line[len("data: ") :]))
            except BaseException as exc:  # reported by the test thread
                errors.append(exc)

        threads = [threading.Thread(target=listen, args=(r,), daemon=True) for r in received]
        for thread in threads:
            thread.start()
        eventually(
            lambda: all(any(e["type"] == "run.waitingForOperator" for e in r) for r in received),
            30,
            what="every subscriber to have the run's history",
        )
        # Live from here: the step is retried (the gateway is still down), the run waits again, then ends.
        client.post(f"/runs/{run_id}/resume", json={"note": "try again"}).raise_for_status()
        eventually(
            lambda: all(sum(e["type"] == "run.waitingForOperator" for e in r) == 2 for r in received),
            30,
            what="every subscriber to see the second wait",
        )
        client.post(f"/runs/{run_id}/abort").raise_for_status()
        for thread in threads:
            thread.join(30)
        assert not errors and not any(t.is_alive() for t in threads)
        with client.stream("GET", f"/runs/{run_id}/events") as reply:
            everything = [json.loads(line[6:]) for line in reply.iter_lines() if line.startswith("data: ")]
    seqs = [e["seq"] for e in everything]
    assert seqs == sorted(set(seqs)) and everything[-1]["type"] == "run.finished"
    assert "run.resumedByOperator" in [e["type"] for e in everything]
    for events in received:
        assert events == everything
