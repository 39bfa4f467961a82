"""Contract tests of ``POST /estimate-volume`` and ``POST /analyze-cells``, every bad input included."""

from __future__ import annotations

import base64
import io

import cv2
import numpy as np
import pytest
from PIL import Image

from labpour.core.containers import CONTAINERS
from labpour.core.problems import PROBLEM_MEDIA_TYPE
from labpour.render import render_container_view, render_microscope_image


def png(array: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(array, cv2.COLOR_RGB2BGR) if array.ndim == 3 else array)
    assert ok
    return buf.tobytes()


@pytest.fixture(scope="module")
def camera_png() -> bytes:
    """A camera view from the shared renderer at the gateway camera's size."""
    r = render_container_view("Gibco_500mL", 300.0, seed=7, distance_m=0.2, width=640, height=480, spp=4, elevation_deg=80)
    return png(r.rgb)


def problem(reply, status: int) -> dict:
    assert reply.status_code == status, (reply.status_code, reply.text[:400])
    assert reply.headers["content-type"].startswith(PROBLEM_MEDIA_TYPE)
    return reply.json()


def test_ready_reports_the_loaded_models(client):
    assert client.get("/ready").status_code == 200


def test_estimate_volume_multipart_with_vessel_uses_the_vessel_volume_model(client, camera_png):
    reply = client.post(
        "/estimate-volume",
        files={"image": ("view.png", camera_png, "image/png")},
        data={"vessel": "Gibco_500mL", "return_masks": "true", "return_depth": "true"},
    )
    assert reply.status_code == 200, reply.text[:400]
    body = reply.json()
    assert body["model_variant"] == "depth_volume" and body["vessel"] == "Gibco_500mL"
    assert body["vessel_volume_ml"] > 500 and body["vessel_found"] is True
    assert 0 <= body["vessel_confidence"] <= 1
    assert body["interval_low_ml"] <= body["volume_ml"] <= body["interval_high_ml"]
    image = body["images"][0]
    assert (image["width"], image["height"]) == (640, 480)
    assert set(image["masks_png"]) == {"vessel", "liquid", "opening"}
    mask = cv2.imdecode(np.frombuffer(base64.b64decode(image["masks_png"]["vessel"]), np.uint8), cv2.IMREAD_UNCHANGED)
    depth = cv2.imdecode(np.frombuffer(base64.b64decode(image["depth_png"]["liquid"]), np.uint8), cv2.IMREAD_UNCHANGED)
    assert mask.dtype == np.uint8 and depth.dtype == np.uint16 and mask.max() == 255
    assert body["model_version"] and body["backend"] == "onnxruntime"
    assert image["timings"]["total_ms"] > 0


def test_estimate_volume_json_batch_without_vessel_averages_the_views(client, camera_png):
    encoded = base64.b64encode(camera_png).decode()
    reply = client.post(
        "/estimate-volume",
        json={"images_base64": [encoded, encoded], "intrinsics": {"fx": 608.25, "fy": 608.25, "cx": 320, "cy": 240}},
    )
    assert reply.status_code == 200, reply.text[:400]
    body = reply.json()
    assert body["model_variant"] == "depth" and len(body["images"]) == 2
    assert body["volume_ml"] == pytest.approx(np.mean([i["volume_ml"] for i in body["images"]]))
    assert body["images"][0]["masks_png"] is None


def test_vessel_volume_ml_selects_the_vessel_volume_variant(client, camera_png):
    reply = client.post("/estimate-volume", files={"image": ("v.png", camera_png, "image/png")}, data={"vessel_volume_ml": "755"})
    assert reply.status_code == 200 and reply.json()["model_variant"] == "depth_volume"


def test_not_an_image_is_415(client):
    body = problem(client.post("/estimate-volume", files={"image": ("a.txt", b"hello, not an image", "text/plain")}), 415)
    assert body["errors"][0]["field"] == "body.image[0]"


def test_wrong_content_type_is_415(client):
    problem(client.post("/estimate-volume", content=b"raw bytes", headers={"content-type": "application/octet-stream"}), 415)


def test_corrupt_and_truncated_images_are_422(client, camera_png):
    corrupt = camera_png[:16] + b"\x00" * 200
    body = problem(client.post("/estimate-volume", files={"image": ("c.png", corrupt, "image/png")}), 422)
    assert body["errors"][0]["field"] == "body.image[0]"
    truncated = camera_png[: len(camera_png) // 2]
    body = problem(client.post("/estimate-volume", files={"image": ("t.png", truncated, "image/png")}), 422)
    assert "truncated" in body["detail"] or "corrupt" in body["detail"]
    jpeg = io.BytesIO()
    Image.new("RGB", (320, 240), (10, 20, 30)).save(jpeg, "JPEG")
    problem(client.post("/estimate-volume", files={"image": ("t.jpg", jpeg.getvalue()[:300], "image/jpeg")}), 422)


def test_image_over_10_mb_is_413(client):
    big = b"\x89PNG\r\n\x1a\n" + b"\x00" * (10 * 1024 * 1024 + 10)
    body = problem(client.post("/estimate-volume", files={"image": ("big.png", big, "image/png")}), 413)
    assert body["errors"][0]["field"].startswith("body.image")
    body = problem(client.post("/estimate-volume", json={"images_base64": [base64.b64encode(big).decode()]}), 413)


def test_image_over_20_megapixels_is_413(client):
    buf = io.BytesIO()
    Image.new("L", (5000, 4001)).save(buf, "PNG")  # 20.005 MP, a few kB compressed
    body = problem(client.post("/estimate-volume", files={"image": ("huge.png", buf.getvalue(), "image/png")}), 413)
    assert "20 MP" in body["detail"]
    problem(client.post("/analyze-cells", files={"image": ("huge.png", buf.getvalue(), "image/png")}), 413)


def test_no_vessel_found_is_422_with_the_confidence(client):
    empty_table = np.full((480, 640, 3), 128, np.uint8)
    body = problem(client.post("/estimate-volume", files={"image": ("e.png", png(empty_table), "image/png")}), 422)
    assert body["vessel_found"] is False and 0 <= body["vessel_confidence"] <= 1
    assert "no vessel" in body["detail"]


def test_unknown_vessel_is_422_listing_the_known_ones(client, camera_png):
    body = problem(
        client.post("/estimate-volume", files={"image": ("v.png", camera_png, "image/png")}, data={"vessel": "Erlenmeyer_9L"}),
        422,
    )
    assert body["errors"][0]["field"] == "body.vessel"
    assert set(body["known_vessels"]) == set(CONTAINERS)
    assert "Gibco_500mL" in body["detail"]


@pytest.mark.parametrize(
    ("payload", "field"),
    [
        ({}, "body.images_base64"),
        ({"images_base64": []}, "body.images_base64"),
        ({"images_base64": ["!!!not base64!!!"]}, "body.images_base64[0]"),
        ({"images_base64": ["aGVsbG8="] * 5}, "body.images_base64"),
        ({"images_base64": ["aGVsbG8="], "vessel_volume_ml": -5}, "body.vessel_volume_ml"),
        ({"images_base64": ["aGVsbG8="], "intrinsics": {"fx": 0, "fy": 1, "cx": 1, "cy": 1}}, "body.intrinsics.fx"),
    ],
)
def test_invalid_json_fields_are_422_naming_the_field(client, payload, field):
    body = problem(client.post("/estimate-volume", json=payload), 422)
    assert body["errors"][0]["field"] == field


def test_principal_point_outside_the_image_is_422(client, camera_png):
    body = problem(
        client.post(
            "/estimate-volume",
            files={"image": ("v.png", camera_png, "image/png")},
            data={"fx": "600", "fy": "600", "cx": "5000", "cy": "240"},
        ),
        422,
    )
    assert body["errors"][0]["field"] == "body.intrinsics"


def test_missing_image_and_bad_json_are_422(client):
    problem(client.post("/estimate-volume", files={"other": ("x.png", b"123", "image/png")}), 422)
    problem(client.post("/estimate-volume", content=b"{not json", headers={"content-type": "application/json"}), 422)
    problem(client.post("/analyze-cells", json={"cell_size_px": 40}), 422)


@pytest.mark.parametrize("confluence", [0.1, 0.35, 0.6, 0.85])
def test_analyze_cells_measures_the_confluence_of_a_twin_microscope_image(client, confluence):
    truth = render_microscope_image(confluence, seed=21, size=(480, 640))
    reply = client.post("/analyze-cells", files={"image": ("m.png", png(truth.image), "image/png")}, data={"return_mask": "true"})
    assert reply.status_code == 200, reply.text[:300]
    body = reply.json()
    assert abs(body["confluence_pct"] - truth.confluence * 100) < 12
    assert body["cell_count"] > 0 and body["mask_png"]


def test_analyze_cells_json_and_bad_inputs(client):
    truth = render_microscope_image(0.4, seed=3, size=(240, 320))
    reply = client.post("/analyze-cells", json={"image_base64": base64.b64encode(png(truth.image)).decode()})
    assert reply.status_code == 200
    problem(client.post("/analyze-cells", files={"image": ("a.txt", b"plain text", "text/plain")}), 415)
    problem(client.post("/analyze-cells", json={"image_base64": "%%%"}), 422)
    problem(
        client.post("/analyze-cells", json={"image_base64": base64.b64encode(png(truth.image)).decode(), "cell_size_px": -1}), 422
    )
