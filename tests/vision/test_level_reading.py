"""From the level reader's row logits to a reading: the rules that flag what the wall cannot tell."""

from __future__ import annotations

import base64
import json

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from labpour.core.containers import get_container
from labpour.render import render_container_view
from labpour.vision.level.reading import EMPTY_OR_FULL_MASS, NEAR_FLOOR_ROWS, read_rows
from labpour.vision.level.strips import ROWS

VESSEL = "Cell_Flask_160mL"


def logits_with(peak_row: int, top_mass: float) -> np.ndarray:
    """Log-probabilities: most mass on ``peak_row``, ``top_mass`` spread over the top eight rows."""
    p = np.full(ROWS, 1e-9)
    p[ROWS - 8 :] += top_mass / 8
    p[peak_row] += 1.0 - p.sum()
    return np.log(p)


def test_a_mode_near_the_floor_with_mass_on_the_top_rows_is_empty_or_full():
    reading = read_rows(logits_with(5, 20 * EMPTY_OR_FULL_MASS))
    assert reading.near_floor and reading.empty_or_full
    assert reading.row == pytest.approx(5.0, abs=0.1)


def test_a_mode_near_the_floor_with_an_empty_top_is_a_low_fill():
    reading = read_rows(logits_with(5, EMPTY_OR_FULL_MASS / 100))
    assert reading.near_floor and not reading.empty_or_full


def test_a_mode_above_the_floor_is_neither_whatever_the_top_holds():
    reading = read_rows(logits_with(NEAR_FLOOR_ROWS + 10, 20 * EMPTY_OR_FULL_MASS))
    assert not reading.near_floor and not reading.empty_or_full


class FixedLogits:
    """Stands in for the ONNX session: answers ``logits`` for the first ``calls`` views, then as ``then`` does."""

    def __init__(self, logits: np.ndarray, calls: int | None = None, then=None) -> None:
        self.logits = logits.astype(np.float32)
        self.calls, self.then = calls, then

    def run(self, outputs, feeds):
        if self.calls is not None:
            if self.calls == 0:
                return self.then.run(outputs, feeds)
            self.calls -= 1
        return [np.repeat(self.logits[None], len(feeds["strips"]), axis=0)]


@pytest.fixture(scope="module")
def flask_view():
    container = get_container(VESSEL)
    return render_container_view(
        VESSEL, 200.0, seed=3, distance_m=0.35, elevation_deg=45.0, width=320, height=240, spp=2,
        look_at=(0.0, 0.0, 0.5 * container.rim_height_m),
    )  # fmt: skip


def estimate_with(client: TestClient, session, view, views: int = 1) -> dict:
    """``views`` copies of ``view`` through the service, its level model replaced by ``session``."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(view.rgb, cv2.COLOR_RGB2BGR))
    assert ok
    i = view.intrinsics
    body = {
        "images_base64": [base64.b64encode(buf.tobytes()).decode()] * views,
        "intrinsics": {"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy},
        "camera_pose": view.camera_pose.to_list(),
        "vessel": VESSEL,
    }
    level = client.app.state.level_estimator
    real_session = level._session
    try:
        level._session = session(real_session)
        answer = client.post("/estimate-volume", content=json.dumps(body), headers={"content-type": "application/json"})
    finally:
        level._session = real_session
    assert answer.status_code == 200, answer.text[:400]
    reply: dict = answer.json()
    return reply


def test_a_view_that_may_be_empty_or_full_answers_the_whole_vessel(client, flask_view):
    container = get_container(VESSEL)
    reply = estimate_with(client, lambda _real: FixedLogits(logits_with(5, 0.02)), flask_view)
    full_ml = container.interior_volume_ml(container.fill_line_height_m)
    assert reply["low_confidence"]
    assert reply["volume_ml"] < 0.1 * full_ml  # the mode, near the floor
    assert reply["interval_low_ml"] == 0.0 and reply["interval_high_ml"] == pytest.approx(full_ml)
    assert any("may be full" in w for w in reply["images"][0]["warnings"])


def test_a_view_that_shows_no_line_is_left_out_while_others_show_one(client, flask_view):
    reply = estimate_with(client, lambda real: FixedLogits(logits_with(5, 0.02), calls=1, then=real), flask_view, views=3)
    blank, first, second = reply["images"]
    assert blank["interval_high_ml"] > first["interval_high_ml"]
    assert reply["volume_ml"] == pytest.approx((first["volume_ml"] + second["volume_ml"]) / 2)
    assert reply["interval_low_ml"] == pytest.approx(first["interval_low_ml"])
    assert reply["interval_high_ml"] == pytest.approx(first["interval_high_ml"])
    assert any(w.startswith("views-empty-or-full: view 1 ") for w in reply["warnings"])
