"""The gateway client's camera call against the real robot gateway (the twin's camera)."""

from __future__ import annotations

from labpour.core.clients import SyncClient
from labpour.core.clients import gateway as gw
from labpour.core.stack import Stack


def test_camera_view_reads_the_image_and_its_annotations_from_the_gateway(orchestrated_stack: Stack) -> None:
    with SyncClient(orchestrated_stack.config.url("robot-gateway")) as client:
        truth = client.send(gw.state())["objects"]["wash_bottle"]
        view = client.send(gw.camera_view("wash_bottle"))
    assert view.png.startswith(b"\x89PNG\r\n\x1a\n")
    assert view.target == "wash_bottle" and view.container == truth["container"]
    assert view.location == truth["location"]
    assert view.true_volume_ml is not None and abs(view.true_volume_ml - truth["liquid_ml"]) < 1e-3
    assert view.intrinsics is not None and set(view.intrinsics) == {"fx", "fy", "cx", "cy"}
    assert view.intrinsics["fx"] > 0 and view.intrinsics["cx"] > 0 and view.distance_m is not None
