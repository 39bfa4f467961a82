"""Consumer contract tests: what the orchestrator sends to and reads from vision, the pour
planner and the robot gateway, checked against each provider's own OpenAPI document."""

from __future__ import annotations

from typing import Any

import pytest


def openapi_of(module: str) -> dict[str, Any]:
    app_module = pytest.importorskip(module)
    return dict(app_module.create_app().openapi())


def resolve(doc: dict[str, Any], schema: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in schema:
        name = schema["$ref"].rsplit("/", 1)[1]
        schema = doc["components"]["schemas"][name]
    return schema


def properties(doc: dict[str, Any], schema: dict[str, Any]) -> set[str]:
    schema = resolve(doc, schema)
    found = set(schema.get("properties", {}))
    for part in schema.get("allOf", []) + schema.get("anyOf", []):
        found |= properties(doc, part)
    return found


def operation(doc: dict[str, Any], method: str, path: str) -> dict[str, Any]:
    assert path in doc["paths"], f"{path} missing; provider has {sorted(doc['paths'])}"
    assert method in doc["paths"][path], f"{method.upper()} {path} missing"
    return dict(doc["paths"][path][method])


def request_fields(doc: dict[str, Any], op: dict[str, Any]) -> set[str]:
    content = op["requestBody"]["content"]
    return properties(doc, content["application/json"]["schema"])


def response_fields(doc: dict[str, Any], op: dict[str, Any], status: str) -> set[str]:
    return properties(doc, op["responses"][status]["content"]["application/json"]["schema"])


def query_parameters(op: dict[str, Any]) -> set[str]:
    return {p["name"] for p in op.get("parameters", []) if p["in"] == "query"}


def test_gateway_offers_what_the_steps_use() -> None:
    doc = openapi_of("labpour.gateway.app")
    execute = operation(doc, "post", "/execute")
    assert "job" in request_fields(doc, execute)
    accepted = next(s for s in ("202", "200") if s in execute["responses"])
    assert {"id", "idempotency_key", "status", "simulated_s", "result", "error"} <= response_fields(doc, execute, accepted)
    job = resolve(doc, resolve(doc, execute["requestBody"]["content"]["application/json"]["schema"])["properties"]["job"])
    kinds = set(job.get("discriminator", {}).get("mapping", {}))
    assert {"pick_place", "device", "empty", "pour"} <= kinds, kinds
    by_id = next(p for p in doc["paths"] if p.startswith("/executions/{"))
    assert "status" in response_fields(doc, operation(doc, "get", by_id), "200")
    assert "idempotency_key" in query_parameters(operation(doc, "get", "/executions"))
    assert "target" in query_parameters(operation(doc, "get", "/camera"))
    for path in ("/state", "/devices", "/cell"):
        operation(doc, "get", path)
    operation(doc, "post", "/reset")


def test_vision_offers_what_the_estimate_and_analyze_steps_use() -> None:
    doc = openapi_of("labpour.vision.app")
    estimate = operation(doc, "post", "/estimate-volume")
    assert {"images_base64", "vessel", "return_masks"} <= request_fields(doc, estimate)
    assert {
        "volume_ml",
        "interval_low_ml",
        "interval_high_ml",
        "vessel_found",
        "vessel_confidence",
        "model_variant",
        "images",
    } <= response_fields(doc, estimate, "200")
    cells = operation(doc, "post", "/analyze-cells")
    assert "image_base64" in request_fields(doc, cells)
    assert {"confluence_pct", "cell_count", "method"} <= response_fields(doc, cells, "200")


@pytest.mark.sim  # the gateway app starts its twin
def test_gateway_has_every_device_operation_location_and_object_the_workflows_name(tmp_path) -> None:
    gateway_app = pytest.importorskip("labpour.gateway.app")
    from fastapi.testclient import TestClient

    from labpour.gateway.settings import GatewaySettings
    from labpour.orchestrator import layout
    from labpour.orchestrator.workflows import WORKFLOWS, CaptureArgs, DeviceArgs, MoveArgs, WeighArgs

    settings = GatewaySettings(state_dir=tmp_path, speed_factor="max", serve_ur_sockets=False, log_level="WARNING")
    with TestClient(gateway_app.create_app(settings)) as gateway:
        devices = gateway.get("/devices").json()
        cell = gateway.get("/cell").json()
        state = gateway.get("/state").json()
    for workflow in WORKFLOWS.values():
        for step in workflow.steps({}):
            args = step.args
            if isinstance(args, DeviceArgs | CaptureArgs):
                assert args.device in devices, (step.id, args.device)
                assert args.operation in devices[args.device]["operations"], (step.id, args.device, args.operation)
                for arg in devices[args.device]["operations"][args.operation]:
                    assert isinstance(args, DeviceArgs) and arg in args.args, (step.id, arg)
            if isinstance(args, WeighArgs):  # the balance the dose reads, under the holder the flask stands in
                assert args.operation in devices[layout.BALANCE]["operations"], step.id
                assert devices[layout.BALANCE]["under"] == layout.FLASK_HOLDER
            if isinstance(args, MoveArgs):
                for end in (args.source, args.to):
                    if isinstance(end, str):  # the others are resolved when the step runs
                        assert end in cell["locations"], (step.id, end)
    for name in (
        *layout.INCUBATOR_SLOTS,
        *layout.STORAGE_SLOTS,
        layout.MICROSCOPE_STAGE,
        layout.FLASK_HOLDER,
        layout.DECAPPER_SEAT,
        layout.HEATER_PLATE,
        layout.WASH_STATION,
        layout.WASTE_LOCATION,
    ):
        assert name in cell["locations"], name
    for name in (layout.MEDIA_BOTTLE, layout.WASH_BOTTLE, layout.WASTE):
        assert name in state["objects"], name
    assert "reservoir_ml" in devices[layout.TRYPSIN_DISPENSER]
