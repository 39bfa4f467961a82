"""The geometry method of ``POST /estimate-volume``: the camera model it rests on, and every bad pose answered 422."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from labpour.core.containers import get_container
from labpour.core.problems import PROBLEM_MEDIA_TYPE
from labpour.render import CameraPose, render_container_view
from labpour.vision.app import create_app
from labpour.vision.level.estimator import MIN_OUTLINE_CONTRAST, silhouette
from labpour.vision.settings import VisionSettings

VESSEL = "Gibco_500mL"


@pytest.fixture(scope="module")
def view():
    """The media bottle as the cell's camera sees it (45° above the table, 0.3 m from its opening)."""
    rim = get_container(VESSEL).rim_height_m
    return render_container_view(
        VESSEL, 400.0, seed=11, distance_m=0.3, elevation_deg=45.0, width=320, height=240, spp=4, look_at=(0.0, 0.0, 0.5 * rim)
    )


def png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


def problem(reply, status: int) -> dict:
    assert reply.status_code == status, (reply.status_code, reply.text[:400])
    assert reply.headers["content-type"].startswith(PROBLEM_MEDIA_TYPE)
    return reply.json()


def intrinsics_of(view) -> dict[str, float]:
    i = view.intrinsics
    return {"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy}


def post(client: TestClient, view, pose, vessel: str | None = VESSEL, **extra):
    body = {
        "images_base64": [__import__("base64").b64encode(png(view.rgb)).decode()],
        "intrinsics": intrinsics_of(view),
        "camera_pose": pose,
        **extra,
    }
    if vessel is not None:
        body["vessel"] = vessel
    return client.post("/estimate-volume", content=json.dumps(body, allow_nan=True), headers={"content-type": "application/json"})


@pytest.mark.parametrize(
    ("name", "volume", "seed", "elevation"),
    [("Gibco_500mL", 300.0, 3, 40.0), ("Cell_Flask_160mL", 80.0, 5, 60.0), ("Tube_50mL", 20.0, 8, 50.0)],
)
def test_the_pose_projects_the_catalogue_vessel_onto_its_rendered_silhouette(name, volume, seed, elevation):
    container = get_container(name)
    r = render_container_view(
        name,
        volume,
        seed=seed,
        distance_m=2.0 * container.outer_height_m,
        elevation_deg=elevation,
        width=320,
        height=240,
        spp=1,
        look_at=(0.0, 0.0, 0.5 * container.rim_height_m),
    )
    projected, in_view = silhouette(container, r.camera_pose, r.intrinsics)
    rendered = r.masks["vessel"]
    assert in_view == 1.0
    assert (projected & rendered).sum() / (projected | rendered).sum() > 0.9


def test_rendered_depths_are_measured_from_the_camera_not_from_its_near_plane(view):
    opening = np.array(get_container(VESSEL).opening.centre)
    uv, z = view.camera_pose.project(opening[None], view.intrinsics)
    col, row = (int(c) for c in uv[0])
    # The opening disc is tilted, so one pixel spans a fraction of a millimetre of depth; the near plane is 5 mm.
    assert view.depths["opening"][row, col] == pytest.approx(z[0], abs=1e-3)


def test_a_pose_reads_the_level_with_the_vessel_geometry(client, view):
    reply = post(client, view, view.camera_pose.to_list())
    assert reply.status_code == 200, reply.text[:400]
    body = reply.json()
    assert body["method"] == "geometry" and body["model_variant"] == "level" and body["vessel"] == VESSEL
    image = body["images"][0]
    container = get_container(VESSEL)
    assert 0 < image["fill_height_mm"] <= container.fill_line_height_m * 1000
    # The volume is the catalogue's volume below the fill height it reports.
    assert body["volume_ml"] == pytest.approx(container.interior_volume_ml(image["fill_height_mm"] / 1000), rel=1e-6)
    assert body["interval_low_ml"] <= body["volume_ml"] <= body["interval_high_ml"]
    middle = np.array([0.0, 0.0, 0.5 * container.fill_line_height_m])  # seen from the level's middle
    assert image["camera_elevation_deg"] == pytest.approx(view.camera_pose.elevation_deg(middle), abs=1e-6)
    assert image["timings"]["level_ms"] > 0


def test_a_reading_near_the_floor_is_flagged_and_its_interval_reaches_empty(client, view):
    """Low fills are read too high on held-out renders, so a reading in the strip's bottom rows says so."""
    rim = get_container(VESSEL).rim_height_m
    low_fill = render_container_view(
        VESSEL, 30.0, seed=11, distance_m=0.3, elevation_deg=45.0, width=320, height=240, spp=4, look_at=(0.0, 0.0, 0.5 * rim)
    )
    body = post(client, low_fill, low_fill.camera_pose.to_list()).json()
    image = body["images"][0]
    assert body["low_confidence"] and image["low_confidence"]
    assert any("near the floor" in w for w in image["warnings"])
    assert body["interval_low_ml"] == 0.0 <= body["volume_ml"] <= body["interval_high_ml"]
    # The 400 mL view reads well above the floor: no such warning, an interval above empty.
    mid = post(client, view, view.camera_pose.to_list()).json()
    assert not any("near the floor" in w for w in mid["images"][0]["warnings"]) and mid["interval_low_ml"] > 0.0


def test_the_pose_travels_as_a_multipart_field_too(client, view):
    reply = client.post(
        "/estimate-volume",
        files={"image": ("view.png", png(view.rgb), "image/png")},
        data={
            "vessel": VESSEL,
            "camera_pose": json.dumps(view.camera_pose.to_list()),
            **{k: str(v) for k, v in intrinsics_of(view).items()},
        },
    )
    assert reply.status_code == 200, reply.text[:400]
    assert reply.json()["method"] == "geometry"
    bad = client.post(
        "/estimate-volume",
        files={"image": ("view.png", png(view.rgb), "image/png")},
        data={"vessel": VESSEL, "camera_pose": "[[1, 0, 0"},
    )
    assert problem(bad, 422)["errors"][0]["field"] == "body.camera_pose"


def _scaled(pose: list[list[float]]) -> list[list[float]]:
    m = np.array(pose)
    m[:3, :3] *= 2.0
    return m.tolist()


def _nan(pose: list[list[float]]) -> list[list[float]]:
    m = [row[:] for row in pose]
    m[0][3] = float("nan")
    return m


@pytest.mark.parametrize(
    ("label", "make"),
    [
        ("not a rigid transform", _scaled),
        ("NaN", _nan),
        ("3×4", lambda pose: pose[:3]),
        ("last row", lambda pose: pose[:3] + [[0.0, 0.0, 1.0, 1.0]]),
    ],
)
def test_a_pose_that_is_not_a_rigid_transform_is_refused(client, view, label, make):
    body = problem(post(client, view, make(view.camera_pose.to_list())), 422)
    assert body["errors"][0]["field"].startswith("body.camera_pose"), (label, body)


def test_a_pose_needs_a_known_vessel(client, view):
    assert problem(post(client, view, view.camera_pose.to_list(), vessel=None), 422)["errors"][0]["field"] == "body.vessel"
    unknown = problem(post(client, view, view.camera_pose.to_list(), vessel="Bucket_10L"), 422)
    assert unknown["errors"][0]["field"] == "body.vessel" and VESSEL in unknown["known_vessels"]


def test_a_pose_that_puts_the_vessel_behind_the_camera_is_refused(client, view):
    turned = np.array(view.camera_pose.camera_to_container)
    turned[:3, :3] = turned[:3, :3] @ np.diag([-1.0, 1.0, -1.0])  # a half turn about the camera's y axis
    body = problem(post(client, view, turned.tolist()), 422)
    assert body["type"].endswith("vessel-out-of-view") and body["errors"][0]["field"] == "body.camera_pose"


def test_a_view_from_straight_above_cannot_show_the_level(client, view):
    container = get_container(VESSEL)
    above = np.eye(4)
    above[:3, :3] = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # columns: camera x, y, z
    above[:3, 3] = [0.0, 0.0, container.rim_height_m + 0.45]
    body = problem(post(client, view, above.tolist()), 422)
    assert body["type"].endswith("level-not-visible") and body["elevation_deg"] > 75


def test_the_wrong_vessel_name_for_the_image_is_refused(client, view):
    body = problem(post(client, view, view.camera_pose.to_list(), vessel="Tube_15mL"), 422)
    assert body["type"].endswith("vessel-mismatch") and body["outline_contrast"] < MIN_OUTLINE_CONTRAST
    assert body["silhouette_iou"] < 0.5


def test_one_pose_per_image(client, view):
    pose = view.camera_pose.to_list()
    assert problem(post(client, view, None, camera_poses=[pose, pose]), 422)["errors"][0]["field"] == "body.camera_poses"
    assert problem(post(client, view, pose, camera_poses=[pose]), 422)["errors"][0]["field"] == "body.camera_poses"


def test_camera_pose_round_trips_through_the_renderer_convention(view):
    pose = CameraPose(np.array(view.camera_pose.to_list()))
    assert np.allclose(pose.container_to_camera @ pose.camera_to_container, np.eye(4), atol=1e-9)


def test_a_calibrated_cell_reads_the_level_without_a_pose_in_the_request(tmp_path, view):
    from labpour.vision.calibration import SCHEMA_VERSION

    i = view.intrinsics
    calibration = {
        "version": SCHEMA_VERSION,
        "date": "2026-12-17T00:00:00Z",
        "images": ["a.png"],
        "rms_px": 0.1,
        "intrinsics": {
            "fx_px": i.fx,
            "fy_px": i.fy,
            "cx_px": i.cx,
            "cy_px": i.cy,
            "width_px": i.width,
            "height_px": i.height,
            "distortion": [0.0, 0.0, 0.0, 0.0, 0.0],
        },
        # The vessel stands in the holder with its frame on the holder's.
        "camera_to_holder_m": view.camera_pose.to_list(),
        "holder": {"rms_px": 0.1},
    }
    path = tmp_path / "camera_calibration.json"
    path.write_text(json.dumps(calibration))
    settings = VisionSettings(state_dir=tmp_path / "state", port=0, camera_calibration=path)
    with TestClient(create_app(settings), raise_server_exceptions=False) as calibrated:
        reply = calibrated.post(
            "/estimate-volume", files={"image": ("view.png", png(view.rgb), "image/png")}, data={"vessel": VESSEL}
        )
        assert reply.status_code == 200, reply.text[:400]
        assert reply.json()["method"] == "geometry"
        pose_given = post(calibrated, view, view.camera_pose.to_list())
        assert pose_given.json()["volume_ml"] == pytest.approx(reply.json()["volume_ml"], rel=1e-6)
        half = cv2.resize(view.rgb, (view.rgb.shape[1], view.rgb.shape[0] // 2))
        wrong = calibrated.post(
            "/estimate-volume", files={"image": ("view.png", png(half), "image/png")}, data={"vessel": VESSEL}
        )
        assert problem(wrong, 422)["errors"][0]["field"] == "body.image"


def post_views(client: TestClient, views) -> dict:
    body = {
        "images_base64": [__import__("base64").b64encode(png(v.rgb)).decode() for v in views],
        "intrinsics": intrinsics_of(views[0]),
        "camera_poses": [v.camera_pose.to_list() for v in views],
        "vessel": VESSEL,
    }
    reply = client.post("/estimate-volume", json=body)
    assert reply.status_code == 200, reply.text[:400]
    return dict(reply.json())


def test_views_that_disagree_are_flagged_and_their_interval_spans_both(client, view):
    """Two views of one container whose intervals do not overlap: one of them is wrong, and the answer says so."""
    rim = get_container(VESSEL).rim_height_m
    other = render_container_view(
        VESSEL, 150.0, seed=11, distance_m=0.3, elevation_deg=45.0, width=320, height=240, spp=4, look_at=(0.0, 0.0, 0.5 * rim)
    )
    body = post_views(client, [view, other])
    first, second = body["images"]
    assert first["interval_low_ml"] > second["interval_high_ml"]  # 400 mL and 150 mL, read apart
    assert body["low_confidence"] and any(w.startswith("views-disagree") for w in body["warnings"])
    assert body["interval_low_ml"] == second["interval_low_ml"] and body["interval_high_ml"] == first["interval_high_ml"]
    assert body["volume_ml"] == pytest.approx((first["volume_ml"] + second["volume_ml"]) / 2)

    agreeing = post_views(client, [view, view])
    assert not agreeing["warnings"] and not agreeing["low_confidence"]
    assert agreeing["interval_low_ml"] == pytest.approx(agreeing["images"][0]["interval_low_ml"])
    assert agreeing["interval_high_ml"] == pytest.approx(agreeing["images"][0]["interval_high_ml"])


def test_three_views_answer_their_median_and_leave_the_outlier_out_of_the_interval(client, view):
    """One misread view of three cannot move the answer: the median stays with the two that agree."""
    rim = get_container(VESSEL).rim_height_m
    other = render_container_view(
        VESSEL, 150.0, seed=11, distance_m=0.3, elevation_deg=45.0, width=320, height=240, spp=4, look_at=(0.0, 0.0, 0.5 * rim)
    )
    body = post_views(client, [view, view, other])
    first, _, outlier = body["images"]
    assert body["volume_ml"] == pytest.approx(first["volume_ml"])
    assert not body["low_confidence"]
    assert body["interval_low_ml"] == pytest.approx(first["interval_low_ml"])
    assert body["interval_high_ml"] == pytest.approx(first["interval_high_ml"])
    assert any(w.startswith("views-outlying") and "view 3" in w for w in body["warnings"])
    assert outlier["interval_high_ml"] < body["interval_low_ml"]
