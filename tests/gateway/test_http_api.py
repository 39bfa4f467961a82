"""The gateway's HTTP API on the twin: jobs, idempotency, durability, queueing, safety, bad input."""

from __future__ import annotations

import base64
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from labpour.core.testing import holds_throughout
from labpour.gateway.app import create_app

from .conftest import make_settings, pour_plan, run, running, submit, wait

DOOR = {"kind": "device", "device": "incubator", "operation": "open_door"}
DOOR_CLOSE = {"kind": "device", "device": "incubator", "operation": "close_door"}
# A stop angle that pours from the cell's 400 mL bottle: about 10 degrees past its flow onset (5.2 degrees from
# the start tilt). Within a few degrees of the onset the twin, like the simulated pool, lets out nothing.
FLOWING_STOP_DEG = 15.0


def test_pick_place_moves_the_flask_and_records_a_timeline(client: TestClient) -> None:
    assert run(client, DOOR)["status"] == "succeeded"
    ex = run(
        client, {"kind": "pick_place", "object": "flask_1", "from_location": "incubator_shelf_1", "to_location": "flask_holder"}
    )
    assert ex["status"] == "succeeded", ex["error"]
    events = [e["event"] for e in ex["timeline"]]
    assert "grasped" in events and "released" in events
    assert ex["simulated_s"] > 5.0
    assert ex["final_state"]["objects"]["flask_1"]["location"] == "flask_holder"
    state = client.get("/state").json()
    assert state["objects"]["flask_1"]["location"] == "flask_holder"
    assert state["robot"]["held_object"] is None
    assert len(state["robot"]["joints"]) == 6 and len(state["robot"]["tcp_pose"]) == 6


def test_same_key_same_job_is_one_execution_and_a_different_job_is_409(client: TestClient) -> None:
    first = submit(client, DOOR, key="door-1")
    second = submit(client, DOOR, key="door-1")
    assert first.status_code == second.status_code == 202
    assert first.json()["id"] == second.json()["id"]
    wait(client, first.json()["id"])
    assert len(client.get("/executions").json()) == 1
    by_key = client.get("/executions", params={"idempotency_key": "door-1"}).json()
    assert by_key["id"] == first.json()["id"]
    other = submit(client, {"kind": "device", "device": "incubator", "operation": "close_door"}, key="door-1")
    assert other.status_code == 409
    assert client.get("/executions", params={"idempotency_key": "nope"}).status_code == 404


def test_executions_survive_a_restart_and_a_replayed_key_never_moves_again(tmp_path: Path) -> None:
    job = {"kind": "pick_place", "object": "media_bottle", "from_location": "heater", "to_location": "decapper"}
    with TestClient(create_app(make_settings(tmp_path))) as c1:
        ex = run(c1, job, key="move-bottle")
        assert ex["status"] == "succeeded"
    with TestClient(create_app(make_settings(tmp_path))) as c2:
        again = c2.get("/executions", params={"idempotency_key": "move-bottle"}).json()
        assert again["id"] == ex["id"] and again["status"] == "succeeded"
        at_start = c2.get("/state").json()
        replay = submit(c2, job, key="move-bottle")
        assert replay.status_code == 202 and replay.json()["id"] == ex["id"]

        # The new process's twin starts from the cell's start conditions, and the replay moves nothing: for a
        # while the arm stands where it started and the bottle stays on the heater.
        def nothing_moved() -> bool:
            now = c2.get("/state").json()
            return bool(
                now["robot"]["joints"] == at_start["robot"]["joints"] and now["objects"]["media_bottle"]["location"] == "heater"
            )

        holds_throughout(nothing_moved, 1.0, what="the replayed key moving nothing")
        assert len(c2.get("/executions").json()) == 1


def test_bad_requests_name_the_field_and_nothing_moves(client: TestClient) -> None:
    q_before = client.get("/state").json()["robot"]["joints"]
    assert client.post("/execute", json={"job": DOOR}).status_code == 400
    cases = [
        ({"kind": "pick_place", "object": "flask_9", "from_location": "heater", "to_location": "decapper"}, "body.job.object"),
        (
            {"kind": "pick_place", "object": "flask_1", "from_location": "shelf", "to_location": "decapper"},
            "body.job.from_location",
        ),
        (
            {"kind": "pick_place", "object": "flask_1", "from_location": "incubator_shelf_1", "to_location": "waste"},
            "body.job.to_location",
        ),
        ({"kind": "device", "device": "centrifuge", "operation": "spin"}, "body.job.device"),
        ({"kind": "device", "device": "incubator", "operation": "explode"}, "body.job.operation"),
        (
            {"kind": "device", "device": "trypsin_dispenser", "operation": "dose", "args": {"volume_ml": 20}},
            "body.job.args.volume_ml",
        ),
        (
            {"kind": "device", "device": "decapper", "operation": "write_register", "args": {"register": 259, "value": 0}},
            "body.job.args.value",
        ),
        ({"kind": "teleport"}, "body.job"),
    ]
    for job, field in cases:
        response = submit(client, job)
        assert response.status_code == 422, (job, response.text)
        assert response.headers["content-type"].startswith("application/problem+json")
        fields = [e["field"] for e in response.json()["errors"]]
        assert any(f.startswith(field) for f in fields), (job, fields)
    bad_json = client.post("/execute", content=b"{not json", headers={"Idempotency-Key": "x", "Content-Type": "application/json"})
    assert bad_json.status_code == 422
    assert client.get("/state").json()["robot"]["joints"] == q_before
    assert client.get("/executions").json() == []


def test_malformed_urscript_is_422_with_line_and_column(client: TestClient) -> None:
    response = submit(client, {"kind": "urscript", "script": "def p():\n  x = 1\n  movej([0, 1, 2,, 3])\nend\n"})
    assert response.status_code == 422
    body = response.json()
    assert (body["line"], body["column"]) == (3, 18)
    assert body["errors"][0]["field"] == "body.job.script"
    unknown = submit(client, {"kind": "urscript", "script": "def p():\n  sleep(0.1)\n  fly_to(1)\nend\n"})
    assert unknown.status_code == 422
    assert (unknown.json()["line"], unknown.json()["column"]) == (3, 3)
    assert "fly_to" in unknown.json()["detail"]


def test_urscript_moves_the_arm_and_a_runtime_error_aborts_with_line_and_column(client: TestClient) -> None:
    script = (
        "def lab():\n"
        "  q = get_actual_joint_positions()\n"
        "  q[0] = q[0] - 0.2\n"
        "  movej(q, a=1.4, v=1.05)\n"
        "  p = get_actual_tcp_pose()\n"
        "  movel(pose_trans(p, p[0, 0, -0.03, 0, 0, 0]), a=1.2, v=0.1)\n"
        "  set_digital_out(1, True)\n"
        '  textmsg("done ", q[0])\n'
        "end\n"
    )
    before = client.get("/state").json()["robot"]["joints"]
    ex = run(client, {"kind": "urscript", "script": script})
    assert ex["status"] == "succeeded", ex["error"]
    after = client.get("/state").json()["robot"]
    assert abs(after["joints"][0] - (before[0] - 0.2)) < 1e-3
    assert after["digital_out"][1] is True
    assert ex["result"]["messages"][0].startswith("done ")
    failing = run(
        client, {"kind": "urscript", "script": "def f():\n  l = [1, 2]\n  movej(get_actual_joint_positions())\n  x = l[5]\nend\n"}
    )
    assert failing["status"] == "failed"
    assert (failing["error"]["line"], failing["error"]["column"]) == (4, 9)  # the index
    assert client.get("/state").json()["robot"]["program_running"] is False


def test_safety_limit_is_a_protective_stop_that_refuses_motion_until_unlocked(client: TestClient) -> None:
    # servoj to a far target in one 2 ms step demands far more than 180°/s.
    ex = run(client, {"kind": "urscript", "script": "q = get_actual_joint_positions()\nq[0] = q[0] + 1.0\nservoj(q, t=0.002)\n"})
    assert ex["status"] == "aborted"
    assert "speed limit" in ex["error"]["message"]
    state = client.get("/state").json()["robot"]
    assert state["safety_mode"] == "PROTECTIVE_STOP"
    refused = submit(client, DOOR)
    assert refused.status_code == 409
    assert client.post("/unlock").json()["released"] is True
    assert run(client, DOOR)["status"] == "succeeded"


def test_collision_with_the_cell_is_refused_before_motion(client: TestClient) -> None:
    before = client.get("/state").json()["robot"]["joints"]
    # Reaching into the closed incubator: the gripper would go through its shelf.
    ex = run(client, {"kind": "urscript", "script": "movej([0.7, -1.0, 0.9, -1.4, -1.57, 0.0])\n"})
    assert ex["status"] == "failed"
    assert "collision" in ex["error"]["message"] and "incubator" in ex["error"]["message"]
    low = run(client, {"kind": "urscript", "script": "movej([3.1416, 0.3, 0.0, -1.57, -1.57, 0.0])\n"})
    assert low["status"] == "failed" and "workspace" in low["error"]["message"]
    assert client.get("/state").json()["robot"]["joints"] == before


def test_stop_aborts_the_running_execution_and_the_queue(tmp_path: Path) -> None:
    with TestClient(create_app(make_settings(tmp_path, speed_factor="1"))) as c:
        long_job = submit(c, {"kind": "urscript", "script": "sleep(30)\n"}).json()
        running(c, long_job["id"])
        queued = submit(c, DOOR).json()
        assert queued["status"] == "queued" and queued["queue_position"] == 1  # next to run
        behind = submit(c, DOOR_CLOSE).json()
        assert behind["queue_position"] == 2
        assert c.post("/stop").status_code == 200
        assert wait(c, long_job["id"])["status"] == "aborted"
        assert wait(c, queued["id"])["status"] == "aborted"
        assert submit(c, DOOR).status_code == 409
        c.post("/unlock")
        assert c.get("/devices").json()["incubator"]["door_open"] is False


def test_queued_executions_run_one_after_another(tmp_path: Path) -> None:
    with TestClient(create_app(make_settings(tmp_path, speed_factor="10"))) as c:
        a = submit(c, {"kind": "urscript", "script": "sleep(2)\n"}).json()
        b = submit(c, DOOR).json()
        assert b["status"] == "queued"
        done_a, done_b = wait(c, a["id"]), wait(c, b["id"])
        assert done_a["status"] == done_b["status"] == "succeeded"
        assert done_a["finished_at"] <= done_b["started_at"]
        assert c.post("/reset").status_code == 200
        assert c.get("/devices").json()["incubator"]["door_open"] is False


def _prepare_pour(client: TestClient) -> None:
    for job in (
        DOOR,
        {"kind": "pick_place", "object": "flask_1", "from_location": "incubator_shelf_1", "to_location": "decapper"},
        {"kind": "device", "device": "decapper", "operation": "open"},
        {"kind": "pick_place", "object": "flask_1", "from_location": "decapper", "to_location": "flask_holder"},
        {"kind": "pick_place", "object": "media_bottle", "from_location": "heater", "to_location": "decapper"},
        {"kind": "device", "device": "decapper", "operation": "open"},
    ):
        ex = run(client, job)
        assert ex["status"] == "succeeded", (job, ex["error"])


def test_pour_follows_the_plan_and_reports_volumes_from_the_pour_model(client: TestClient) -> None:
    _prepare_pour(client)
    cell = client.get("/cell").json()
    before = client.get("/state").json()["objects"]
    plan = pour_plan(cell, stop_deg=FLOWING_STOP_DEG, speed_deg_s=2.0, hold_s=1.0)
    ex = run(client, {"kind": "pour", "plan": plan, "source": "media_bottle", "receiver": "flask_1"})
    assert ex["status"] == "succeeded", ex["error"]
    after = client.get("/state").json()["objects"]
    poured, spilled = ex["poured_ml"], ex["spilled_ml"]
    assert poured > 1.0 and spilled >= 0.0
    left = before["media_bottle"]["liquid_ml"] - after["media_bottle"]["liquid_ml"]
    assert abs(left - (poured + spilled)) < 1e-3
    assert abs(after["flask_1"]["liquid_ml"] - before["flask_1"]["liquid_ml"] - poured) < 1e-3
    assert after["media_bottle"]["location"] == "decapper"  # put back where it was picked
    assert set(ex["result"]["pour_model"]) >= {"discharge_coefficient", "stream_spread_m"}
    assert ex["result"]["plan_alignment"]["exit_point_offset_mm"] < 1e-3  # the plan used GET /cell's pose
    # A plan made for a receiver somewhere else (here 100 mm off in y) is carried over to the flask.
    moved = pour_plan(cell, stop_deg=FLOWING_STOP_DEG, speed_deg_s=2.0, hold_s=1.0)
    moved["trajectory"]["exit_point"][1] += 0.1
    for w in moved["trajectory"]["waypoints"]:
        w["tcp_pose"][1] += 0.1
    again = run(client, {"kind": "pour", "plan": moved, "source": "media_bottle", "receiver": "flask_1"})
    assert again["status"] == "succeeded", again["error"]
    assert abs(again["result"]["plan_alignment"]["exit_point_offset_mm"] - 100.0) < 1e-3
    assert again["poured_ml"] > 1.0
    # A capped receiver is refused.
    capped = run(client, {"kind": "pour", "plan": plan, "source": "media_bottle", "receiver": "flask_2"})
    assert capped["status"] == "failed" and "capped" in capped["error"]["message"]


BALANCE_TARE = {"kind": "device", "device": "balance", "operation": "tare"}
BALANCE_WEIGH = {"kind": "device", "device": "balance", "operation": "weigh"}


def test_the_balance_under_the_flask_holder_weighs_what_a_pour_delivered(client: TestClient) -> None:
    from labpour.core.liquids import density_g_per_ml

    empty_pan = run(client, BALANCE_WEIGH)
    assert empty_pan["status"] == "succeeded" and empty_pan["result"]["on_pan"] is None
    _prepare_pour(client)
    tare = run(client, BALANCE_TARE)
    assert tare["result"]["on_pan"] == "flask_1" and tare["result"]["net_g"] == 0.0
    # The tared flask with its 50 mL of spent media, the holder and the flask's own mass lie on the pan.
    assert tare["result"]["gross_g"] > empty_pan["result"]["gross_g"] + 50.0
    assert tare["simulated_s"] >= 2.0  # a stable reading waits for the pan to settle
    before = client.get("/state").json()["objects"]["flask_1"]["liquid_ml"]
    plan = pour_plan(client.get("/cell").json(), stop_deg=FLOWING_STOP_DEG, speed_deg_s=2.0, hold_s=1.0)
    assert run(client, {"kind": "pour", "plan": plan, "source": "media_bottle", "receiver": "flask_1"})["status"] == "succeeded"
    received = client.get("/state").json()["objects"]["flask_1"]["liquid_ml"] - before
    assert received > 1.0
    weighed = run(client, BALANCE_WEIGH)["result"]
    assert weighed["unit"] == "g" and weighed["stable"] is True
    # 0.01 g readability, 0.01 g repeatability: the net reading is the media's mass to a few hundredths.
    assert abs(weighed["net_g"] - received * density_g_per_ml("media")) < 0.06
    assert round(weighed["net_g"] * 100) == weighed["net_g"] * 100
    assert client.get("/devices").json()["balance"]["on_pan"] == "flask_1"


def test_the_same_seed_gives_the_same_pour_after_a_reset(client: TestClient) -> None:
    results = []
    for _ in range(2):
        _prepare_pour(client)
        plan = pour_plan(client.get("/cell").json(), stop_deg=FLOWING_STOP_DEG, speed_deg_s=2.0, hold_s=0.5)
        ex = run(client, {"kind": "pour", "plan": plan, "source": "media_bottle", "receiver": "flask_1"})
        assert ex["status"] == "succeeded", ex["error"]
        results.append((ex["poured_ml"], ex["spilled_ml"]))
        assert client.post("/reset").status_code == 200
    assert results[0][0] > 1.0  # something was poured
    assert results[0] == results[1]
    # a reset with another seed draws other per-pour variations; a bad seed is a 422 naming it
    reseeded = client.post("/reset", json={"seed": 12345})
    assert reseeded.status_code == 200 and reseeded.json()["seed"] == 12345
    _prepare_pour(client)
    plan = pour_plan(client.get("/cell").json(), stop_deg=FLOWING_STOP_DEG, speed_deg_s=2.0, hold_s=0.5)
    ex = run(client, {"kind": "pour", "plan": plan, "source": "media_bottle", "receiver": "flask_1"})
    assert ex["status"] == "succeeded" and (ex["poured_ml"], ex["spilled_ml"]) != results[0]
    bad = client.post("/reset", json={"seed": -1})
    assert bad.status_code == 422 and "seed" in bad.text


def test_reset_can_start_containers_at_other_volumes(client: TestClient) -> None:
    reply = client.post("/reset", json={"liquid_ml": {"media_bottle": 500.0, "flask_1": 0.0}})
    assert reply.status_code == 200, reply.text
    objects = client.get("/state").json()["objects"]
    assert objects["media_bottle"]["liquid_ml"] == 500.0 and objects["flask_1"]["liquid_ml"] == 0.0
    for body, field in (
        ({"liquid_ml": {"teapot": 1.0}}, "body.liquid_ml.teapot"),
        ({"liquid_ml": {"media_bottle": 5000.0}}, "body.liquid_ml.media_bottle"),
    ):
        bad = client.post("/reset", json=body)
        assert bad.status_code == 422 and bad.json()["errors"][0]["field"] == field, bad.text
    assert client.post("/reset").status_code == 200  # and back to the cell file's volumes
    assert client.get("/state").json()["objects"]["media_bottle"]["liquid_ml"] == 400.0


def test_unreachable_pour_plan_is_422_before_any_motion(client: TestClient) -> None:
    plan = pour_plan(client.get("/cell").json())
    for w in plan["trajectory"]["waypoints"][5:]:
        w["tcp_pose"][0] += 0.8  # half-way through, the container would have to be 0.8 m further out
    response = submit(client, {"kind": "pour", "plan": plan, "source": "media_bottle", "receiver": "flask_1"})
    assert response.status_code == 422
    assert "not reachable" in response.json()["detail"]
    wrong = pour_plan(client.get("/cell").json(), container="Cell_Flask_160mL")
    response = submit(client, {"kind": "pour", "plan": wrong, "source": "media_bottle", "receiver": "flask_1"})
    assert response.status_code == 422
    assert response.json()["errors"][0]["field"] == "body.job.plan.container"


def test_devices_microscope_decapper_trypsin_heater(client: TestClient) -> None:
    devices = client.get("/devices").json()
    assert set(devices) == {"incubator", "microscope", "decapper", "trypsin_dispenser", "heater", "balance"}
    assert run(client, {"kind": "device", "device": "microscope", "operation": "capture"})["status"] == "failed"
    run(client, DOOR)
    run(
        client,
        {"kind": "pick_place", "object": "flask_1", "from_location": "incubator_shelf_1", "to_location": "microscope_stage"},
    )
    shot = run(client, {"kind": "device", "device": "microscope", "operation": "capture"})
    assert shot["status"] == "succeeded", shot["error"]
    png = base64.b64decode(shot["result"]["image_png_base64"])
    assert png[:8] == b"\x89PNG\r\n\x1a\n"

    def register(reg: int, value: int) -> dict:
        return run(
            client,
            {"kind": "device", "device": "decapper", "operation": "write_register", "args": {"register": reg, "value": value}},
        )

    assert register(259, 1)["status"] == "failed"  # not initialised
    assert register(256, 1)["status"] == "succeeded"
    run(
        client, {"kind": "pick_place", "object": "wash_bottle", "from_location": "wash_bottle_station", "to_location": "decapper"}
    )
    grip = register(259, 1)
    assert grip["result"]["registers"]["259"] == 1 and grip["result"]["registers"]["220"] == 2
    unscrew = register(261, -720)
    assert unscrew["result"]["uncapped"] == "wash_bottle"
    assert client.get("/state").json()["objects"]["wash_bottle"]["capped"] is False
    assert register(261, 720)["result"]["capped"] == "wash_bottle"
    register(259, 1000)
    heat = run(client, {"kind": "device", "device": "heater", "operation": "set_temperature", "args": {"celsius": 37}})
    assert heat["status"] == "succeeded"
    waited = run(client, {"kind": "device", "device": "heater", "operation": "wait", "args": {"seconds": 240}})
    assert waited["result"]["object"] == "media_bottle"
    assert 33.0 < waited["result"]["temperature_c"] < 37.0  # two time constants towards 37 °C from 21 °C
    dose = run(client, {"kind": "device", "device": "trypsin_dispenser", "operation": "dose", "args": {"volume_ml": 5}})
    assert dose["status"] == "failed"  # nothing in the flask holder


def test_cell_description_lists_locations_objects_and_pour_starts(client: TestClient) -> None:
    cell = client.get("/cell").json()
    for name in (
        "flask_holder",
        "decapper",
        "heater",
        "microscope_stage",
        "waste",
        "incubator_shelf_1",
        "storage_slot_5",
        "wash_bottle_station",
    ):
        assert name in cell["locations"]
    assert cell["objects"]["media_bottle"]["container"] == "Gibco_500mL"
    assert len(cell["pour_start_tcp_pose"]["Gibco_500mL"]["flask_holder"]) == 6
    assert client.get("/ready").status_code == 200


def test_camera_renders_the_named_container_with_the_shared_renderer(client: TestClient) -> None:
    import io

    import numpy as np
    from PIL import Image

    rgb = client.get("/camera")
    assert rgb.status_code == 200 and rgb.headers["content-type"] == "image/png"
    assert rgb.headers["x-target"] == "media_bottle"  # nothing in the flask holder yet
    assert float(rgb.headers["x-true-volume-ml"]) == 400.0
    image = np.asarray(Image.open(io.BytesIO(rgb.content)))
    assert image.shape == (480, 640, 3) and image.std() > 1.0
    depth = client.get("/camera", params={"target": "flask_1", "depth": "true"})
    assert depth.status_code == 200 and depth.headers["x-depth-units"] == "mm"
    depth_mm = np.asarray(Image.open(io.BytesIO(depth.content)))
    assert depth_mm.dtype == np.uint16 and depth_mm.max() > 0
    assert client.get("/camera", params={"target": "waste"}).status_code == 422
    assert client.get("/camera", params={"target": "nothing"}).status_code == 422


def test_a_second_camera_view_sees_the_container_from_another_side(client: TestClient) -> None:
    first = client.get("/camera", params={"target": "media_bottle"})
    again = client.get("/camera", params={"target": "media_bottle", "view": 1})
    second = client.get("/camera", params={"target": "media_bottle", "view": 2})
    assert first.status_code == again.status_code == second.status_code == 200
    assert first.content == again.content  # the same view of the same scene is the same image
    assert second.content != first.content and second.headers["x-view"] == "2"
    assert second.headers["x-true-volume-ml"] == first.headers["x-true-volume-ml"]
    bad = client.get("/camera", params={"view": 0})
    assert bad.status_code == 422 and bad.headers["content-type"].startswith("application/problem+json")
    assert "view" in bad.text


def test_the_fixed_camera_sees_each_container_in_the_same_scene_whatever_its_fill(client: TestClient) -> None:
    """The bench, lamp and glass are the object's, not the photo's: between two fills only the liquid changes."""
    import io

    import numpy as np
    from PIL import Image

    def far_corner(name: str, fill_ml: float) -> np.ndarray:
        assert client.post("/reset", json={"liquid_ml": {name: fill_ml}}).status_code == 200
        shot = client.get("/camera", params={"target": name})
        assert shot.status_code == 200 and float(shot.headers["x-true-volume-ml"]) == fill_ml
        # The table's far corner, well away from the container in the middle of the picture.
        return np.asarray(Image.open(io.BytesIO(shot.content)), dtype=np.float64)[:80, :80]

    low, high = far_corner("media_bottle", 100.0), far_corner("media_bottle", 400.0)
    other_bottle = far_corner("wash_bottle", 100.0)
    assert np.abs(low - high).mean() < 2.0
    assert np.abs(low - other_bottle).mean() > 10.0


def test_the_camera_sends_its_pose_relative_to_the_container_it_shows(client: TestClient) -> None:
    import json

    import numpy as np
    import pytest

    from labpour.core.containers import get_container
    from labpour.render import CameraPose, Intrinsics

    reply = client.get("/camera", params={"target": "media_bottle"})
    assert reply.status_code == 200
    pose = CameraPose(np.array(json.loads(reply.headers["x-camera-pose"])))  # a rigid transform, or this raises
    container = get_container(reply.headers["x-container"])
    middle = np.array([0.0, 0.0, 0.5 * container.rim_height_m])
    # The mount of cell.toml: 45° above the table, 0.30 m from the opening, aimed at the container's middle.
    assert pose.elevation_deg(np.array(container.opening.centre)) == pytest.approx(45.0, abs=0.5)
    assert np.linalg.norm(pose.position_m - np.array(container.opening.centre)) == pytest.approx(0.30, abs=1e-3)
    fx, fy, cx, cy = (float(v) for v in reply.headers["x-intrinsics"].split(","))
    uv, z = pose.project(middle[None], Intrinsics(fx, fy, cx, cy, 640, 480))
    assert z[0] > 0 and np.allclose(uv[0], [cx, cy], atol=1.0)


def test_urscript_language_subset(client: TestClient) -> None:
    script = """def check():
  global total = 0
  i = 0
  while i < 5:
    i = i + 1
    if i % 2 == 0:
      total = total + i
    elif i == 5:
      total = total + 100
    else:
      total = total - 1
    end
  end
  a = p[0.1, 0.2, 0.3, 0, 0, 0.5]
  b = pose_trans(a, pose_inv(a))
  c = pose_add(p[0.1, 0, 0, 0, 0, 0], p[0, 0.1, 0, 0, 0, 0])
  m = interpolate_pose(p[0, 0, 0, 0, 0, 0], p[1, 0, 0, 0, 0, 0], 0.25)
  fk = get_forward_kin()
  tcp = get_actual_tcp_pose()
  textmsg(total)
  textmsg(norm([b[0], b[1], b[2], b[5]]) < 0.000001)
  textmsg(c[1] * 10)
  textmsg(m[0] * 4)
  textmsg(point_dist(fk, tcp) < 0.000001)
  set_tool_digital_out(0, True)
  textmsg(get_digital_out(3) or True)
  rq_activate()
  rq_set_force(10)
  rq_set_speed(10)
  rq_open()
  textmsg(rq_current_pos())
end
"""
    ex = run(client, {"kind": "urscript", "script": script})
    assert ex["status"] == "succeeded", ex["error"]
    assert ex["result"]["messages"] == ["104", "True", "1", "1", "True", "True", "0"]


def test_speedl_and_stopl_move_the_tool_at_the_commanded_speed(client: TestClient) -> None:
    before = client.get("/state").json()["robot"]["tcp_pose"]
    ex = run(client, {"kind": "urscript", "script": "speedl([0, 0, 0.05, 0, 0, 0], a=0.5, t=1.0)\nstopl(1.0)\n"})
    assert ex["status"] == "succeeded", ex["error"]
    after = client.get("/state").json()["robot"]["tcp_pose"]
    rise = after[2] - before[2]
    # 0.1 s ramp to 0.05 m/s, 0.9 s at speed, then 0.05 s to stop: about 0.0475 m
    assert 0.04 < rise < 0.055
    assert abs(after[0] - before[0]) < 1e-3 and abs(after[1] - before[1]) < 1e-3


def test_unreachable_constant_pose_in_urscript_is_422_before_any_motion(client: TestClient) -> None:
    response = submit(
        client,
        {
            "kind": "urscript",
            "script": "def f():\n  movej([3.14, -1.57, 1.57, -1.57, -1.57, 0])\n"
            "  movel(p[1.5, 0.0, 0.3, 0, 3.14, 0], a=1, v=0.1)\nend\n",
        },
    )
    assert response.status_code == 422
    assert (response.json()["line"], response.json()["column"]) == (3, 9)
    assert "not reachable" in response.json()["detail"]
    assert client.get("/executions").json() == []


def test_blend_radius_rounds_the_corner_without_stopping(client: TestClient) -> None:
    def corner(r: float) -> tuple[float, list[float]]:
        script = (
            "def corner():\n  p = get_actual_tcp_pose()\n"
            f"  movel(pose_trans(p, p[0.08, 0, 0, 0, 0, 0]), a=1.2, v=0.1, r={r})\n"
            f"  movep(pose_trans(p, p[0.08, 0.08, 0, 0, 0, 0]), a=1.2, v=0.1, r={r})\n"
            "  movel(p, a=1.2, v=0.1)\nend\n"
        )
        ex = run(client, {"kind": "urscript", "script": script})
        assert ex["status"] == "succeeded", ex["error"]
        return ex["simulated_s"], client.get("/state").json()["robot"]["tcp_pose"]

    t_stop, end_stop = corner(0.0)
    t_blend, end_blend = corner(0.02)
    assert t_blend < t_stop - 0.2  # two corners rounded instead of two stops
    assert max(abs(a - b) for a, b in zip(end_stop, end_blend, strict=True)) < 1e-6


def test_passaging_trypsin_detaches_cells_that_move_with_the_liquid(client: TestClient) -> None:
    for job in (
        DOOR,
        {"kind": "pick_place", "object": "flask_1", "from_location": "incubator_shelf_1", "to_location": "decapper"},
        {"kind": "device", "device": "decapper", "operation": "open"},
        {"kind": "pick_place", "object": "flask_1", "from_location": "decapper", "to_location": "flask_holder"},
        {"kind": "empty", "source": "flask_1"},
        {"kind": "device", "device": "trypsin_dispenser", "operation": "dose", "args": {"volume_ml": 5}},
        {"kind": "pick_place", "object": "flask_1", "from_location": "flask_holder", "to_location": "decapper"},
        {"kind": "pick_place", "object": "flask_2", "from_location": "storage_slot_1", "to_location": "flask_holder"},
    ):
        ex = run(client, job)
        assert ex["status"] == "succeeded", (job, ex["error"])
    objects = client.get("/state").json()["objects"]
    assert objects["flask_1"]["liquid"] == "trypsin" and abs(objects["flask_1"]["liquid_ml"] - 5.0) < 0.5
    assert objects["waste"]["liquid_ml"] > 40.0
    assert client.get("/devices").json()["trypsin_dispenser"]["reservoir_ml"] == 95.0


def test_movej_timing_follows_ur_semantics(client: TestClient) -> None:
    def duration(call: str, delta: float) -> float:
        script = f"q = get_actual_joint_positions()\nq[0] = q[0] + {delta}\n{call}\n"
        ex = run(client, {"kind": "urscript", "script": script})
        assert ex["status"] == "succeeded", ex["error"]
        return float(ex["simulated_s"])

    # Leading axis moves 1 rad: trapezoid with a = 1.4 rad/s², v = 1.05 rad/s lasts 1/1.05 + 1.05/1.4 s.
    assert abs(duration("movej(q, a=1.4, v=1.05)", -1.0) - (1 / 1.05 + 1.05 / 1.4)) < 0.01
    # Too short to reach v: triangular, 2·sqrt(d/a).
    assert abs(duration("movej(q, a=0.5, v=3.0)", 1.0) - 2 * (1.0 / 0.5) ** 0.5) < 0.01
    # t overrides a and v.
    assert abs(duration("movej(q, a=1.4, v=1.05, t=3.0)", -1.0) - 3.0) < 0.01


def _floats(values: object) -> list[float]:
    return [float(v) for v in values]  # type: ignore[attr-defined]


def test_urscript_pour_with_an_open_bottle_in_the_gripper_moves_liquid(client: TestClient) -> None:
    """A URScript program that picks the open bottle and pours with timed movel segments (the planner's
    program style): the twin's liquid model moves the liquid. The program text is built with the gateway's
    own cell planner (set-up only); the behaviour is checked over HTTP."""
    _prepare_pour(client)
    cell = client.get("/cell").json()
    plan = pour_plan(cell, stop_deg=FLOWING_STOP_DEG, speed_deg_s=2.0, hold_s=1.0)
    planner = client.app.state.gateway.planner  # type: ignore[attr-defined]
    plan_grasp = planner.cell.plan_grasp(planner.cell.objects["media_bottle"], "decapper")
    to_pose = planner.cell.kin.forward
    lines = [
        "def pick_and_pour():",
        "  rq_activate()",
        "  rq_open()",
        f"  movej({_floats(planner.transit_q(plan_grasp['far']))}, a=1.5, v=0.8)",
        f"  movej({_floats(plan_grasp['far'])}, a=1.5, v=0.8)",
    ]
    for name in ("pre", "pre_low", "grasp"):
        lines.append(f"  movel(p{to_pose(plan_grasp[name])}, a=0.5, v=0.1)")
    lines.append("  rq_close()")
    for name in ("lifted", "pre", "far"):
        lines.append(f"  movel(p{to_pose(plan_grasp[name])}, a=0.5, v=0.1)")
    from labpour.core.contracts.gateway import ExecuteRequest

    pour_job = ExecuteRequest.model_validate(
        {"job": {"kind": "pour", "plan": plan, "source": "media_bottle", "receiver": "flask_1"}}
    ).job
    path, _ = planner.pour_tcp_poses(pour_job, planner.cell.objects["media_bottle"])
    start_q = planner.validation_kin.inverse(path[0], planner.transit_q(plan_grasp["far"])).q
    lines.append(f"  movej({_floats(planner.transit_q(start_q))}, a=1.5, v=0.8)")
    lines.append(f"  movej({_floats(start_q)}, a=1.0, v=0.5)")
    for k, w in enumerate(plan["trajectory"]["waypoints"][1:], start=1):
        pose = path[min(round(w["t_s"] / 0.002), len(path) - 1)]
        dt = w["t_s"] - plan["trajectory"]["waypoints"][k - 1]["t_s"]
        lines.append(f"  movel(p{pose}, a=1.2, v=0.25, t={dt:.4f}, r=0)")
    lines.append("end")
    before = client.get("/state").json()["objects"]
    ex = run(client, {"kind": "urscript", "script": "\n".join(lines) + "\n"})
    assert ex["status"] == "succeeded", ex["error"]
    after = client.get("/state").json()["objects"]
    assert after["media_bottle"]["location"] == "gripper"
    assert ex["poured_ml"] > 1.0
    received = after["flask_1"]["liquid_ml"] - before["flask_1"]["liquid_ml"]
    left = before["media_bottle"]["liquid_ml"] - after["media_bottle"]["liquid_ml"]
    assert abs(received - ex["poured_ml"]) < 1e-3
    assert abs(left - ex["poured_ml"] - ex["spilled_ml"]) < 1e-3


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_change_medias_moves_run_whatever_the_twins_seed(tmp_path: Path, seed: int) -> None:
    """Change media's moves, as the orchestrator sends them, up to the wash pour. The seed draws the twin's
    per-pour variations and the IK solver's random restarts; the arm's grasps, and so its motions, must not depend
    on it. With seed 1 the transit to the decapper went past joint 4's -360° limit, and then the wash bottle was
    grasped elbow-down at the decapper, from where the pour's approach swept the upper arm through the table."""
    with TestClient(create_app(make_settings(tmp_path, seed=seed))) as client:
        reply = client.post("/reset", json={"liquid_ml": {"wash_bottle": 450.0}})
        assert reply.status_code == 200, reply.text
        for job in (
            DOOR,
            {"kind": "pick_place", "object": "flask_1", "from_location": "incubator_shelf_1", "to_location": "microscope_stage"},
            DOOR_CLOSE,
            {"kind": "device", "device": "microscope", "operation": "capture"},
            {"kind": "pick_place", "object": "flask_1", "from_location": "microscope_stage", "to_location": "decapper"},
            {"kind": "device", "device": "decapper", "operation": "open"},
            {"kind": "pick_place", "object": "flask_1", "from_location": "decapper", "to_location": "flask_holder"},
            {"kind": "empty", "source": "flask_1", "receiver": "waste", "angle_deg": 135.0},
            {"kind": "pick_place", "object": "wash_bottle", "from_location": "wash_bottle_station", "to_location": "decapper"},
            {"kind": "device", "device": "decapper", "operation": "open"},
        ):
            ex = run(client, job)
            assert ex["status"] == "succeeded", (job, ex["error"])
        before = client.get("/state").json()["objects"]
        plan = pour_plan(client.get("/cell").json(), stop_deg=FLOWING_STOP_DEG, speed_deg_s=2.0, hold_s=1.0)
        ex = run(client, {"kind": "pour", "plan": plan, "source": "wash_bottle", "receiver": "flask_1"})
        assert ex["status"] == "succeeded", ex["error"]
        after = client.get("/state").json()["objects"]
        received = after["flask_1"]["liquid_ml"] - before["flask_1"]["liquid_ml"]
        assert received == pytest.approx(ex["poured_ml"], abs=1e-3) and received > 10.0
