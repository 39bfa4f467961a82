"""The cell's camera as an instrument: through the live gateway and vision services, and in a workflow."""

from __future__ import annotations

import json

import httpx
import pytest
from fastapi import FastAPI, Request, Response

from labpour.core.clients import SyncClient
from labpour.core.clients import gateway as gw
from labpour.core.clients import vision as vision_api
from labpour.core.containers import get_container
from labpour.core.contracts.vision import CameraIntrinsics, EstimateVolumeRequest
from labpour.core.problems import PROBLEM_MEDIA_TYPE
from labpour.core.testing import serve_app
from labpour.orchestrator.steps import CAMERA_VIEWS

from .conftest import TERMINAL, Cell, orchestrator_restarted_with
from .test_workflow_change_media import PARAMETERS

VISION_URL_SETTING = "LABPOUR_ORCHESTRATOR_VISION_URL"


def camera_estimate(cell: Cell, target: str) -> tuple[float, object]:
    """The target's four views from the cell's camera, read together by vision as the orchestrator asks."""
    with SyncClient(cell.stack.config.url("robot-gateway")) as gateway, SyncClient(cell.stack.config.url("vision")) as vision:
        shots = [gateway.send(gw.camera_view(target, view=view)) for view in CAMERA_VIEWS]
        assert all(shot.camera_pose is not None and shot.intrinsics is not None for shot in shots)
        estimate = vision.send(
            vision_api.estimate_volume(
                EstimateVolumeRequest(
                    images_base64=[vision_api.encode_image(shot.png) for shot in shots],
                    vessel=shots[0].container,
                    intrinsics=CameraIntrinsics(**shots[0].intrinsics),
                    camera_poses=[shot.camera_pose for shot in shots],
                )
            )
        )
    return float(shots[0].true_volume_ml or 0.0), estimate


def test_the_camera_tells_the_media_bottle_at_two_fills_apart(cell: Cell) -> None:
    readings = {}
    for volume_ml in (150.0, 450.0):
        reply = cell.gateway.post("/reset", json={"liquid_ml": {"media_bottle": volume_ml}})
        assert reply.status_code == 200, reply.text
        truth, estimate = camera_estimate(cell, "media_bottle")
        assert truth == pytest.approx(volume_ml) and estimate.method == "geometry"
        readings[volume_ml] = estimate
    for volume_ml, estimate in readings.items():
        assert estimate.volume_ml == pytest.approx(volume_ml, rel=0.10)
        assert 0.0 <= estimate.interval_low_ml <= estimate.volume_ml <= estimate.interval_high_ml
    # Told apart: the two 90 % intervals do not overlap. (How close the camera comes over many scenes and fills:
    # bench/results/vision_level_twin.md.)
    assert readings[150.0].interval_high_ml < readings[450.0].interval_low_ml
    assert readings[450.0].interval_high_ml <= get_container("Gibco_500mL").capacity_ml + 1e-6


def test_a_bottle_of_unknown_fill_is_read_by_the_camera_and_poured_from(cell: Cell) -> None:
    truth = cell.truth()["objects"]["media_bottle"]["liquid_ml"]
    entry = {
        "kind": "bottle",
        "container": "Gibco_500mL",
        "location": "heater",
        "contents": "media",
        "note": "new bottle, fill not read",
    }
    reply = cell.orchestrator.put("/inventory/media_bottle", json=entry)
    assert reply.status_code == 200, reply.text
    unknown = reply.json()
    assert unknown["volume_sd_ml"] > 100  # anything from empty to full
    run_id = cell.start("change-media", parameters=PARAMETERS)
    run = cell.wait(run_id, TERMINAL | {"waitingForOperator"})
    assert run["status"] == "finishedSuccessfully", run["reason"]
    media = [s for s in run["steps"] if s["kind"] == "estimate" and s["result"]["object"] == "media_bottle"][-1]["result"]
    assert media["method"] == "geometry" and media["camera_weight"] > 0.95
    # The start volume is the camera's (within its own uncertainty), not the unknown record's middle.
    assert abs(media["volume_ml"] - truth) < max(3 * media["volume_sd_ml"], 0.05 * truth)
    plans = [s for s in run["steps"] if s["kind"] == "plan" and s["id"].startswith("add-liquid-media")]
    assert plans and plans[0]["result"]["start_volume_ml"] == pytest.approx(media["volume_ml"], abs=1e-3)


class RefusesOneViewOfFour:
    """In front of the live vision service: a request with four views is refused with a 422 naming view 2 as
    unreadable, as vision answers a view whose level it cannot see; every other request goes through."""

    def __init__(self, vision_url: str) -> None:
        self.vision_url = vision_url
        self.views_asked: list[int] = []

    def app(self) -> FastAPI:
        app = FastAPI()

        @app.api_route("/{path:path}", methods=["GET", "POST"])
        async def forward(path: str, request: Request) -> Response:
            body = await request.body()
            if path == "estimate-volume":
                views = len(json.loads(body)["images_base64"])
                self.views_asked.append(views)
                if views == 4:
                    problem = {
                        "type": "urn:labpour:problem:level-not-visible",
                        "title": "Level Not Readable",
                        "status": 422,
                        "detail": "image 1: the camera looks at the vessel from above",
                        "field": "body.camera_poses[1]",
                        "image": 1,
                    }
                    return Response(json.dumps(problem), status_code=422, media_type=PROBLEM_MEDIA_TYPE)
            async with httpx.AsyncClient(base_url=self.vision_url, timeout=60.0) as vision:
                reply = await vision.request(
                    request.method,
                    f"/{path}",
                    content=body,
                    headers={"content-type": request.headers.get("content-type", "application/json")},
                )
            return Response(reply.content, status_code=reply.status_code, media_type=reply.headers.get("content-type"))

        return app


def test_a_view_vision_cannot_read_is_dropped_and_the_others_answer(cell: Cell) -> None:
    refusing = RefusesOneViewOfFour(cell.stack.config.url("vision"))
    with serve_app(refusing.app()) as proxy_url:
        orchestrator_restarted_with(cell.stack, VISION_URL_SETTING, proxy_url)
        try:
            run_id = cell.start("change-media", parameters=PARAMETERS)
            run = cell.wait(run_id, TERMINAL | {"waitingForOperator"})
        finally:
            orchestrator_restarted_with(cell.stack, VISION_URL_SETTING, cell.stack.config.url("vision"))
    assert run["status"] == "finishedSuccessfully", run["reason"]
    estimates = [s["result"] for s in run["steps"] if s["kind"] == "estimate"]
    assert estimates
    for estimate in estimates:
        images = [view["image"] for view in estimate["views"]]
        assert len(images) == 3 and not any(image.endswith("-camera-2.png") for image in images), images
    # Each estimate asked for four views once, then for the three readable ones.
    assert refusing.views_asked == [4, 3] * len(estimates)
