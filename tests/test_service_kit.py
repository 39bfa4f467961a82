"""Every service shows the kit's behaviour on its own routes.

Each app is built as its entry point builds it, with bearer tokens configured and every
port moved to a free one; its routes are read from its own OpenAPI document.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient

from labpour.core.problems import PROBLEM_MEDIA_TYPE
from labpour.core.testing import free_port

TOKEN = "contract-token"
SERVICES = {
    "vision": ("labpour.vision.app", "labpour.vision.settings", "VisionSettings"),
    "pour-planner": ("labpour.planner.app", "labpour.planner.settings", "PlannerSettings"),
    "robot-gateway": ("labpour.gateway.app", "labpour.gateway.settings", "GatewaySettings"),
    "orchestrator": ("labpour.orchestrator.app", "labpour.orchestrator.settings", "OrchestratorSettings"),
}
KIT_PATHS = {"/health", "/ready", "/metrics"}


# The gateway's app starts its twin (PyBullet): that service's tests are in the `sim` tier.
@pytest.fixture(
    params=[pytest.param(name, marks=pytest.mark.sim) if name == "robot-gateway" else name for name in sorted(SERVICES)],
    scope="module",
)
def service(request, tmp_path_factory) -> Iterator[tuple[str, TestClient]]:
    app_module, settings_module, settings_class = SERVICES[request.param]
    settings_type = getattr(importlib.import_module(settings_module), settings_class)
    ports = {name: free_port() for name in settings_type.model_fields if name.endswith("port")}
    settings = settings_type(state_dir=tmp_path_factory.mktemp(request.param), auth_tokens=[TOKEN], **ports)
    app = importlib.import_module(app_module).create_app(settings)
    with TestClient(app, raise_server_exceptions=False) as client:
        yield request.param, client


def post_routes(client: TestClient, with_body: bool = False) -> list[str]:
    paths = client.get("/openapi.json").json()["paths"]
    return sorted(
        path
        for path, ops in paths.items()
        if "post" in ops and "{" not in path and (not with_body or "requestBody" in ops["post"])
    )


def assert_problem(reply, *statuses: int) -> dict:
    assert reply.status_code in statuses, (reply.status_code, reply.text[:300])
    assert reply.headers["content-type"].startswith(PROBLEM_MEDIA_TYPE)
    return reply.json()


def test_kit_endpoints_and_openapi(service):
    name, client = service
    assert client.get("/health").json()["service"] == name
    assert client.get("/metrics").status_code == 200
    paths = set(client.get("/openapi.json").json()["paths"])
    assert paths >= KIT_PATHS
    assert paths - KIT_PATHS, f"{name} serves no endpoints of its own"


def test_unknown_route_and_wrong_method_are_problems(service):
    _, client = service
    assert_problem(client.get("/no/such/route"), 404)
    assert_problem(client.put("/health"), 405)


def test_mutations_without_a_token_get_401(service):
    _, client = service
    routes = post_routes(client)
    assert routes, "every service has at least one POST endpoint"
    for path in routes:
        body = assert_problem(client.post(path, json={}), 401)
        assert body["errors"][0]["field"] == "header.Authorization"


def test_malformed_and_oversized_bodies_are_problems(service):
    _, client = service
    headers = {"Authorization": f"Bearer {TOKEN}", "content-type": "application/json"}
    limit = client.app.state.settings.max_body_bytes
    with_body = post_routes(client, with_body=True)
    assert with_body, "every service has a POST endpoint that takes a body"
    for path in with_body:
        assert_problem(client.post(path, content=b"{not json", headers=headers), 400, 415, 422)
        assert_problem(client.post(path, json=[1, 2, 3], headers={"Authorization": f"Bearer {TOKEN}"}), 400, 415, 422)
    for path in post_routes(client):  # the limit holds before any route reads the body
        assert_problem(client.post(path, content=b"x" * (limit + 1), headers=headers), 413)


def test_vision_replays_an_idempotent_request(tmp_path):
    """The planner, gateway and orchestrator contract tests replay their own POSTs; this is vision's."""
    import base64
    import io

    from PIL import Image

    from labpour.render.microscope import render_microscope_image
    from labpour.vision.app import create_app
    from labpour.vision.settings import VisionSettings

    image = render_microscope_image(0.4, seed=3, size=(240, 320))
    buffer = io.BytesIO()
    Image.fromarray(image.image).save(buffer, format="PNG")
    body = {"image_base64": base64.b64encode(buffer.getvalue()).decode()}
    with TestClient(create_app(VisionSettings(state_dir=tmp_path))) as client:
        key = {"Idempotency-Key": "cells-1"}
        first = client.post("/analyze-cells", json=body, headers=key)
        again = client.post("/analyze-cells", json=body, headers=key)
        assert first.status_code == again.status_code == 200
        assert again.headers["idempotent-replayed"] == "true" and again.json() == first.json()
        assert_problem(client.post("/analyze-cells", json=body | {"cell_size_px": 30}, headers=key), 409)
