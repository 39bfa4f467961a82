"""The service kit's behaviour, exercised through a small app built with it."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from fastapi import APIRouter
from fastapi.testclient import TestClient
from pydantic import BaseModel

from labpour.core.app import create_app
from labpour.core.problems import PROBLEM_MEDIA_TYPE, ProblemError
from labpour.core.settings import ServiceSettings

TOKEN = "s3cret"


class Order(BaseModel):
    volume_ml: float
    label: str = "x"


def make_app(tmp_path: Path, tokens: list[str] | None = None, readiness=()):
    router = APIRouter()
    effects: list[float] = []

    @router.post("/orders", status_code=202)
    def place(order: Order) -> dict[str, object]:
        if order.volume_ml < 0:
            raise ProblemError(422, "volume_ml must be positive", field="body.volume_ml", valid_range=[0, 100])
        effects.append(order.volume_ml)
        return {"order": len(effects), "volume_ml": order.volume_ml}

    @router.get("/boom")
    def boom() -> None:
        raise RuntimeError("secret internal detail")

    settings = ServiceSettings(state_dir=tmp_path, auth_tokens=tokens or [], max_body_bytes=2048)
    app = create_app(name="kit-test", version="9.9", settings=settings, routers=[router], readiness=readiness)
    return app, effects


def auth() -> dict[str, str]:
    return {"Authorization": f"Bearer {TOKEN}"}


def assert_problem(reply, status: int) -> dict:
    assert reply.status_code == status, reply.text
    assert reply.headers["content-type"].startswith(PROBLEM_MEDIA_TYPE)
    body = reply.json()
    assert body["status"] == status and body["title"]
    assert body["request_id"] == reply.headers["x-request-id"]
    return body


def test_health_ready_metrics_openapi(tmp_path):
    app, _ = make_app(tmp_path)
    with TestClient(app) as client:
        assert client.get("/health").json() == {"status": "ok", "service": "kit-test", "version": "9.9"}
        assert client.get("/ready").json()["status"] == "ready"
        client.post("/orders", json={"volume_ml": 1})
        metrics = client.get("/metrics").text
        assert 'labpour_http_requests_total{method="POST",route="/orders",status="202"} 1.0' in metrics
        assert "labpour_http_request_duration_seconds_bucket" in metrics
        schema = client.get("/openapi.json").json()
        assert "/orders" in schema["paths"] and "/health" in schema["paths"]


def test_readiness_reports_reasons_with_503(tmp_path):
    def model_loaded(app):
        return "model not loaded"

    def broken(app):
        raise OSError("disk")

    app, _ = make_app(tmp_path, readiness=[model_loaded, broken])
    with TestClient(app) as client:
        reply = client.get("/ready")
        assert reply.status_code == 503
        assert reply.json()["reasons"] == ["model not loaded", "broken raised OSError"]
        assert client.get("/health").status_code == 200


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"content": b"{not json", "headers": {"content-type": "application/json"}}, "body"),
        ({"json": {"volume_ml": "lots"}}, "body.volume_ml"),
        ({"json": {}}, "body.volume_ml"),
        ({"json": {"volume_ml": -1}}, "body.volume_ml"),
    ],
)
def test_bad_input_is_a_problem_naming_the_field(tmp_path, kwargs, field):
    app, effects = make_app(tmp_path)
    with TestClient(app) as client:
        body = assert_problem(client.post("/orders", **kwargs), 422)
        assert field in [e["field"] for e in body["errors"]]
        assert effects == []


def test_unknown_route_wrong_method_and_oversized_body(tmp_path):
    app, effects = make_app(tmp_path)
    with TestClient(app) as client:
        assert "GET /nowhere" in assert_problem(client.get("/nowhere"), 404)["detail"]
        assert_problem(client.delete("/orders"), 405)
        big = {"volume_ml": 1, "label": "x" * 5000}
        assert assert_problem(client.post("/orders", json=big), 413)["limit_bytes"] == 2048

        def chunks():  # no Content-Length: the limit holds while streaming too
            for _ in range(10):
                yield b"x" * 500

        assert_problem(client.post("/orders", content=chunks(), headers={"content-type": "application/json"}), 413)
        assert effects == []


def test_unhandled_error_is_a_500_problem_without_internals(tmp_path, capfd):
    app, _ = make_app(tmp_path)
    with TestClient(app, raise_server_exceptions=False) as client:
        reply = client.get("/boom", headers={"X-Request-ID": "req-123"})
        body = assert_problem(reply, 500)
        assert "secret" not in reply.text and body["request_id"] == "req-123"
    logged = [json.loads(line) for line in capfd.readouterr().err.splitlines() if line.startswith("{")]
    errors = [entry for entry in logged if entry["msg"] == "unhandled error"]
    assert errors and errors[0]["request_id"] == "req-123" and "secret internal detail" in errors[0]["exc"]


def test_request_id_is_echoed_or_made(tmp_path):
    app, _ = make_app(tmp_path)
    with TestClient(app) as client:
        assert client.get("/health", headers={"X-Request-ID": "abc"}).headers["x-request-id"] == "abc"
        made = {client.get("/health").headers["x-request-id"] for _ in range(200)}
        assert len(made) == 200 and all(re.fullmatch(r"[0-9a-f]{32}", rid) for rid in made)


def test_a_forked_child_makes_request_ids_of_its_own():
    import os

    from labpour.core.observability import new_request_id

    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: its first id, then out without running the parent's cleanup
        os.write(write, new_request_id().encode())
        os._exit(0)
    os.close(write)
    child_id = os.read(read, 64).decode()
    os.waitpid(pid, 0)
    os.close(read)
    assert re.fullmatch(r"[0-9a-f]{32}", child_id) and child_id != new_request_id()


def test_mutations_need_a_token_when_tokens_are_configured(tmp_path):
    app, effects = make_app(tmp_path, tokens=[TOKEN])
    with TestClient(app) as client:
        body = assert_problem(client.post("/orders", json={"volume_ml": 1}), 401)
        assert body["errors"][0]["field"] == "header.Authorization"
        assert_problem(client.post("/orders", json={"volume_ml": 1}, headers={"Authorization": "Bearer nope"}), 401)
        assert client.post("/orders", json={"volume_ml": 1}, headers=auth()).status_code == 202
        assert client.get("/health").status_code == 200  # reads stay open
        assert effects == [1]


def test_open_mode_warns_at_start_up(tmp_path, capfd):
    app, _ = make_app(tmp_path)
    with TestClient(app) as client:
        assert client.post("/orders", json={"volume_ml": 2}).status_code == 202
    assert "no auth_tokens configured" in capfd.readouterr().err


def test_idempotent_replay_conflict_and_persistence(tmp_path):
    app, effects = make_app(tmp_path)
    key = {"Idempotency-Key": "pour-42"}
    with TestClient(app) as client:
        first = client.post("/orders", json={"volume_ml": 5}, headers=key)
        again = client.post("/orders", json={"volume_ml": 5}, headers=key)
        assert first.status_code == again.status_code == 202
        assert first.json() == again.json() and again.headers["idempotent-replayed"] == "true"
        other = assert_problem(client.post("/orders", json={"volume_ml": 6}, headers=key), 409)
        assert other["errors"][0]["field"] == "header.Idempotency-Key"
        assert effects == [5]
        # A failed request is not remembered: the same key may be retried with a corrected body.
        bad_key = {"Idempotency-Key": "pour-43"}
        assert client.post("/orders", json={"volume_ml": -1}, headers=bad_key).status_code == 422
        assert client.post("/orders", json={"volume_ml": 7}, headers=bad_key).status_code == 202
        assert_problem(client.post("/orders", json={"volume_ml": 1}, headers={"Idempotency-Key": "k" * 300}), 400)
    # A restarted service still replays the first answer.
    app2, effects2 = make_app(tmp_path)
    with TestClient(app2) as client:
        replay = client.post("/orders", json={"volume_ml": 5}, headers=key)
        assert replay.json() == first.json() and effects2 == []


def test_settings_read_tokens_from_env(monkeypatch):
    monkeypatch.setenv("LABPOUR_AUTH_TOKENS", "a, b")
    assert ServiceSettings().auth_tokens == ["a", "b"]
    monkeypatch.setenv("LABPOUR_AUTH_TOKENS", '["c"]')
    assert ServiceSettings().auth_tokens == ["c"]


def test_a_served_app_freezes_what_its_startup_built_and_still_collects_what_comes_after(tmp_path):
    import gc
    import weakref

    from labpour.core.serve import freeze_after_startup

    app, _ = make_app(tmp_path)
    freeze_after_startup(app)
    gc.unfreeze()
    try:
        assert gc.get_freeze_count() == 0
        with TestClient(app) as client:
            frozen = gc.get_freeze_count()
            assert frozen > 10_000  # the framework and the app, moved out of the collector's walk
            assert client.get("/health").status_code == 200

            class Node:
                pass

            a, b = Node(), Node()
            a.other, b.other = b, a  # a cycle made after start-up: only the collector frees it
            dead = weakref.ref(a)
            del a, b
            gc.collect()
            assert dead() is None
            assert gc.get_freeze_count() <= frozen  # nothing frozen after start-up (freed ones leave the count)
    finally:
        gc.unfreeze()
