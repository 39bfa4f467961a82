"""Robot code people already have, run against the twin: ur_rtde's control, receive and IO interfaces and
python-urx, on UR's own port numbers; and the framing of the real-time stream under concurrent senders."""

from __future__ import annotations

import math
import os
import signal
import socket
import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pinocchio as pin
import pytest

from labpour.core.testing import eventually
from labpour.gateway import primary
from labpour.gateway.kinematics import pose_to_se3, se3_to_pose
from labpour.gateway.rtde import recv_exact
from labpour.gateway.ur_protocol import MessageType
from tests.gateway.live import LiveGateway, live_gateway, wait_idle

rtde_control = pytest.importorskip("rtde_control")
rtde_receive = pytest.importorskip("rtde_receive")
rtde_io = pytest.importorskip("rtde_io")
urrobot = pytest.importorskip("urx.urrobot")

SPEED_FACTOR = "4"


@pytest.fixture(scope="module")
def twin(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveGateway]:
    with live_gateway(tmp_path_factory.mktemp("ur-clients"), SPEED_FACTOR, standard_ports=True) as gw:
        yield gw


def close(a: list[float], b: list[float], tol: float = 1e-5) -> bool:
    return max(abs(x - y) for x, y in zip(a, b, strict=True)) < tol


def same_pose(a: list[float], b: list[float], tol: float = 1e-4) -> bool:
    """Same position and orientation (a rotation vector near a half turn may come with either sign)."""
    ma, mb = pose_to_se3(a), pose_to_se3(b)
    turned = float(np.linalg.norm(pin.log3(ma.rotation.T @ mb.rotation)))
    return bool(np.linalg.norm(ma.translation - mb.translation) < tol and turned < tol)


class MessageLog:
    """Robot messages from the primary interface, read in the background."""

    def __init__(self, gw: LiveGateway) -> None:
        self.sock = socket.create_connection((gw.ur_host, gw.ports["primary"]), timeout=5)
        self.buffer = b""
        # The first robot-state message comes after the connection listens for program messages.
        kind = None
        while kind != MessageType.ROBOT_STATE:
            length, kind = struct.unpack(">iB", recv_exact(self.sock, 5))
            recv_exact(self.sock, length - 5)

    def runtime_exceptions(self) -> list[tuple[str, int, int]]:
        self.sock.settimeout(0.05)
        try:
            while True:
                chunk = self.sock.recv(65536)
                if not chunk:
                    break
                self.buffer += chunk
        except TimeoutError:
            pass
        messages, self.buffer = primary.split_messages(self.buffer)
        return [e for kind, body in messages if (e := primary.read_runtime_exception(kind, body)) is not None]

    def close(self) -> None:
        self.sock.close()


# ---- real-time stream ------------------------------------------------------------------------------------


def test_realtime_stream_is_only_1220_byte_packets_under_concurrent_senders(twin: LiveGateway) -> None:
    with socket.create_connection((twin.ur_host, twin.ports["realtime"]), timeout=5) as s:  # noqa: SIM117 - the comment explains the second
        # Other senders on the same connection and the controller: programs with text, a runtime error,
        # a syntax error, and state streams on other ports, while 10 s of packets are read.
        with socket.create_connection((twin.ur_host, twin.ports["primary"]), timeout=5) as other:
            frames = 0
            started = time.monotonic()
            sent = 0
            while time.monotonic() - started < 10.0:
                if frames % 500 == 0 and sent < 8:
                    program = (
                        b'textmsg("framing")\n',
                        b"def bad():\n  x = [1]\n  y = x[4]\nend\n",
                        b"movej([0, 0, 0], a=)\n",
                        b"sleep(0.01)\n",
                    )[sent % 4]
                    s.sendall(program)
                    other.sendall(program)
                    sent += 1
                (size,) = struct.unpack(">i", recv_exact(s, 4))
                assert size == 1220, f"packet {frames} is {size} bytes"
                recv_exact(s, size - 4)
                frames += 1
    assert frames > 1000


def test_a_program_nested_too_deeply_is_a_runtime_exception_not_a_dropped_connection(twin: LiveGateway) -> None:
    log = MessageLog(twin)
    try:
        with socket.create_connection((twin.ur_host, twin.ports["secondary"]), timeout=5) as s:
            s.sendall(b"x = " + b"(" * 200 + b"1" + b")" * 200 + b"\n")
            eventually(log.runtime_exceptions, what="runtime exception")
            s.sendall(b"set_digital_out(7, True)\n")  # the connection still takes programs
            eventually(lambda: twin.state()["robot"]["digital_out"][7], what="digital out 7")
            s.sendall(b"set_digital_out(7, False)\n")
            eventually(lambda: not twin.state()["robot"]["digital_out"][7], what="digital out 7 off")
    finally:
        log.close()


# ---- python-urx ------------------------------------------------------------------------------------------


def test_urx_moves_with_wait_return_when_the_move_ends_and_io_reads_the_masterboard(twin: LiveGateway) -> None:
    robot = urrobot.URRobot(twin.ur_host)
    try:
        start = wait_idle(twin)["robot"]["tcp_pose"]
        assert close(robot.getl(), start)
        target = list(start)
        target[2] += 0.04
        robot.movel(target, acc=0.5, vel=0.2, wait=True)
        assert close(twin.state()["robot"]["tcp_pose"][:3], target[:3], 1e-4)
        robot.translate((0.03, 0.0, 0.0), acc=0.5, vel=0.2, wait=True)
        assert abs(twin.state()["robot"]["tcp_pose"][0] - (target[0] + 0.03)) < 1e-4
        q = robot.getj()
        q[5] += 0.3
        robot.movej(q, acc=1.0, vel=1.0, wait=True)
        assert abs(twin.state()["robot"]["joints"][5] - q[5]) < 1e-4
        robot.movel(start, acc=0.5, vel=0.2, wait=True)
        robot.movej(wait_idle(twin)["robot"]["joints"][:5] + [q[5] - 0.3], acc=1.0, vel=1.0, wait=True)

        assert robot.get_digital_out(2) == 0
        robot.send_program("set_digital_out(2, True)")
        eventually(lambda: robot.get_digital_out(2) == 1, what="urx sees digital out 2")
        assert twin.state()["robot"]["digital_out"][2] is True
        assert robot.get_analog_inputs() == (0.0, 0.0)  # nothing in the cell drives the analog inputs
        robot.send_program("set_digital_out(2, False)")
        eventually(lambda: robot.get_digital_out(2) == 0, what="urx sees digital out 2 off")
    finally:
        robot.close()


# ---- ur_rtde ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rtde(twin: LiveGateway) -> Iterator[tuple[Any, Any, Any]]:
    control = rtde_control.RTDEControlInterface(twin.ur_host)
    receive = rtde_receive.RTDEReceiveInterface(twin.ur_host)
    io = rtde_io.RTDEIOInterface(twin.ur_host)
    try:
        yield control, receive, io
    finally:
        control.disconnect()
        receive.disconnect()
        io.disconnect()


def settled(gw: LiveGateway) -> dict[str, Any]:
    """The twin's robot state once the arm stands still (the control script keeps running)."""

    def still() -> dict[str, Any] | None:
        first = gw.state()["robot"]
        time.sleep(0.02)
        second = gw.state()["robot"]
        return second if close(first["joints"], second["joints"], 1e-9) else None

    return eventually(still, what="arm at rest")  # type: ignore[no-any-return]


def test_rtde_control_moves_j_l_fk_and_a_blended_path(twin: LiveGateway, rtde: tuple[Any, Any, Any]) -> None:
    control, receive, _ = rtde
    assert control.isProgramRunning()
    q0 = receive.getActualQ()
    q1 = list(q0)
    q1[0] += 0.3
    assert control.moveJ(q1, 1.0, 1.0)
    assert close(twin.state()["robot"]["joints"], q1)
    eventually(lambda: close(receive.getActualQ(), q1), what="receive shows moveJ's target")

    pose = twin.state()["robot"]["tcp_pose"]
    up = list(pose)
    up[2] += 0.05
    assert control.moveL(up, 0.25, 1.2)
    assert same_pose(twin.state()["robot"]["tcp_pose"], up)
    assert control.moveL_FK(q1, 0.25, 1.2)
    assert close(twin.state()["robot"]["joints"], q1, 1e-4)

    side = list(pose)
    side[1] += 0.05
    path = [up + [0.25, 1.2, 0.0], side + [0.25, 1.2, 0.02], pose + [0.25, 1.2, 0.0]]
    assert control.moveL(path)
    assert same_pose(twin.state()["robot"]["tcp_pose"], pose)
    assert control.isSteady()
    assert control.moveJ(q0, 1.0, 1.0)


def test_rtde_control_asynchronous_move_reports_progress_and_stops(twin: LiveGateway, rtde: tuple[Any, Any, Any]) -> None:
    control, receive, _ = rtde
    start = settled(twin)
    far = list(start["tcp_pose"])
    far[2] += 0.15
    assert control.moveL(far, 0.01, 0.5, True)  # 15 s of the twin's time, 3.75 s at its speed factor
    eventually(lambda: control.getAsyncOperationProgress() >= 0, what="async operation running")
    eventually(lambda: max(abs(v) for v in receive.getActualQd()) > 1e-4, what="arm moving")
    assert not control.isSteady()
    control.stopL(2.0)
    eventually(lambda: control.getAsyncOperationProgress() < 0, what="async operation finished")
    stopped = settled(twin)
    assert start["tcp_pose"][2] < stopped["tcp_pose"][2] < far[2] - 0.01  # stopped on the way
    assert control.isSteady()

    assert control.moveJ(start["joints"], 1.0, 1.0, True)
    eventually(lambda: control.getAsyncOperationProgress() < 0, what="async moveJ finished")
    assert close(settled(twin)["joints"], start["joints"])
    q = list(start["joints"])
    q[5] += 0.8
    assert control.moveJ(q, 0.05, 0.3, True)  # 16 s of the twin's time, 4 s at its speed factor
    eventually(lambda: max(abs(v) for v in receive.getActualQd()) > 0.01, what="arm moving")
    control.stopJ(1.0)
    eventually(lambda: control.getAsyncOperationProgress() < 0, what="stopJ ended the move")
    assert start["joints"][5] < settled(twin)["joints"][5] < q[5]
    assert control.moveJ(start["joints"], 1.0, 1.0)


def servo_j_ramp(
    control: Any, twin: LiveGateway, q0: list[float], before_period: Callable[[int], None] = lambda i: None
) -> list[float]:
    """Joint 0 ramped 0.1 rad over 100 servoJ periods of 8 ms, as a client streams them; ``before_period(i)``
    runs before the i-th target is sent. Returns the last target."""
    target = list(q0)
    for i in range(1, 101):
        t0 = control.initPeriod()
        target[0] = q0[0] + 0.1 * i / 100
        before_period(i)
        assert control.servoJ(target, 0.5, 0.5, 0.008, 0.1, 300), (i, twin.state()["robot"])
        control.waitPeriod(t0)
    return target


def test_rtde_control_servo_and_speed(twin: LiveGateway, rtde: tuple[Any, Any, Any]) -> None:
    control, receive, _ = rtde
    q0 = settled(twin)["joints"]
    target = servo_j_ramp(control, twin, q0)
    eventually(lambda: close(receive.getActualQ(), target, 1e-4), what="servoJ target reached")
    assert control.servoStop()

    pose = settled(twin)["tcp_pose"]
    goal = list(pose)
    for i in range(1, 51):
        t0 = control.initPeriod()
        goal[2] = pose[2] + 0.01 * i / 50
        assert control.servoL(goal, 0.5, 0.5, 0.008, 0.1, 300)
        control.waitPeriod(t0)
    eventually(lambda: close(twin.state()["robot"]["tcp_pose"][:3], goal[:3], 1e-4), what="servoL target reached")
    assert control.servoStop()

    assert control.speedJ([0, 0, 0, 0, 0, 0.3], 2.0, 0.002)
    eventually(lambda: abs(receive.getActualQd()[5] - 0.3) < 1e-3, what="joint speed reached")
    assert control.speedStop(5.0)
    after_j = settled(twin)["joints"]
    assert after_j[5] > q0[5] + 0.01
    assert control.speedL([0, 0, 0.02, 0, 0, 0], 0.5, 0.002)
    eventually(lambda: abs(receive.getActualTCPSpeed()[2] - 0.02) < 1e-3, what="tool speed reached")
    assert control.speedStop(5.0)
    assert settled(twin)["tcp_pose"][2] > pose[2]
    assert control.moveJ(q0, 1.0, 1.0)


def test_rtde_control_servo_stream_survives_the_host_stalling_the_twin(twin: LiveGateway, rtde: tuple[Any, Any, Any]) -> None:
    """A loaded host may stop the twin's process while a client streams servo targets. The twin then sees the
    stream's latest target far ahead; it follows the stream there instead of jumping (a protective stop)."""
    control, receive, _ = rtde
    q0 = settled(twin)["joints"]

    def stall(i: int) -> None:
        if i == 30:
            twin.process.send_signal(signal.SIGSTOP)  # 60 periods of the stream (0.48 s) sent to a stopped twin
        elif i == 90:
            twin.process.send_signal(signal.SIGCONT)

    target = servo_j_ramp(control, twin, q0, stall)
    eventually(lambda: close(receive.getActualQ(), target, 1e-4), what="servoJ target reached after the stall")
    robot = twin.state()["robot"]
    assert robot["safety_mode"] == "NORMAL", robot["stop_reason"]
    assert control.servoStop()
    assert control.moveJ(q0, 1.0, 1.0)


def test_rtde_control_settings_io_and_protective_stop(twin: LiveGateway, rtde: tuple[Any, Any, Any]) -> None:
    control, receive, io = rtde
    pose = settled(twin)["tcp_pose"]
    cell_tcp = twin_tcp_offset(twin)
    assert control.setTcp([0, 0, 0.1, 0, 0, 0])
    eventually(lambda: abs(receive.getActualTCPPose()[2] - pose[2]) > 0.01, what="TCP offset applied")
    assert control.getTCPOffset() == [0, 0, 0.1, 0, 0, 0]
    assert control.setPayload(1.5, [0, 0, 0.02])
    eventually(lambda: receive.getPayload() == 1.5 and receive.getPayloadCog() == [0, 0, 0.02], what="payload")
    assert control.teachMode() and control.endTeachMode()
    assert control.isSteady()

    assert io.setStandardDigitalOut(3, True) and io.setToolDigitalOut(1, True)
    eventually(lambda: receive.getDigitalOutState(3) and receive.getDigitalOutState(17), what="outputs on receive")
    robot = twin.state()["robot"]
    assert robot["digital_out"][3] is True and robot["tool_digital_out"][1] is True
    assert io.setStandardDigitalOut(3, False) and io.setToolDigitalOut(1, False)
    assert io.setAnalogOutputVoltage(0, 0.5)  # half of the 0-10 V range
    eventually(lambda: abs(receive.getStandardAnalogOutput0() - 5.0) < 1e-9, what="analog output on receive")
    eventually(lambda: not twin.state()["robot"]["digital_out"][3], what="output 3 off")

    log = MessageLog(twin)
    try:
        assert control.forceModeSetDamping(0.1) is False  # not modelled: fails at once, with a reason
        assert any("force_mode_set_damping" in text for text, _, _ in eventually(log.runtime_exceptions))
    finally:
        log.close()
    assert not control.isProgramRunning()
    log = MessageLog(twin)
    try:
        assert control.reuploadScript()
        try:
            eventually(control.isProgramRunning, what="control script running again")
        except AssertionError:
            raise AssertionError((log.runtime_exceptions(), twin.state()["robot"])) from None
    finally:
        log.close()

    assert control.triggerProtectiveStop() is False  # the program stops with the arm
    eventually(lambda: receive.getSafetyMode() == 3, what="protective stop on receive")
    assert twin.state()["robot"]["safety_mode"] == "PROTECTIVE_STOP"
    import dashboard_client

    dashboard = dashboard_client.DashboardClient(twin.ur_host)
    dashboard.connect()
    try:
        dashboard.unlockProtectiveStop()
    finally:
        dashboard.disconnect()
    eventually(lambda: receive.getSafetyMode() == 1, what="protective stop released")
    assert control.reuploadScript()
    eventually(control.isProgramRunning, what="control script running again")
    assert control.setTcp(cell_tcp)
    control.disconnect()
    assert control.reconnect()
    assert control.isProgramRunning()
    q = settled(twin)["joints"]
    q2 = list(q)
    q2[4] += 0.1
    assert control.moveJ(q2, 1.0, 1.0) and control.moveJ(q, 1.0, 1.0)


def test_rtde_control_watchdog_stops_the_program_when_the_client_goes_quiet(
    twin: LiveGateway, rtde: tuple[Any, Any, Any]
) -> None:
    control, _, _ = rtde
    eventually(control.isProgramRunning, what="control script running")
    log = MessageLog(twin)
    try:
        assert control.setWatchdog(20.0)  # the client must write its command register at 20 Hz or more
        eventually(lambda: not control.isProgramRunning(), what="watchdog stopped the program")
        assert any("watchdog" in text for text, _, _ in eventually(log.runtime_exceptions))
    finally:
        log.close()
    assert twin.state()["robot"]["safety_mode"] == "NORMAL"
    assert control.reuploadScript()
    eventually(control.isProgramRunning, what="control script running again")


def twin_tcp_offset(gw: LiveGateway) -> list[float]:
    import httpx

    return list(httpx.get(f"{gw.http}/cell", timeout=10).json()["tcp_offset"])


# ---- the paper's pour, as its ur_rtde code sends it -------------------------------------------------------


def _run_job(gw: LiveGateway, job: dict[str, Any]) -> dict[str, Any]:
    response = httpx.post(f"{gw.http}/execute", json={"job": job}, headers={"Idempotency-Key": os.urandom(8).hex()}, timeout=10)
    assert response.status_code == 202, response.text
    return eventually(
        lambda: (
            (ex := httpx.get(f"{gw.http}/executions/{response.json()['id']}", timeout=10).json())["status"]
            in ("succeeded", "failed", "aborted")
            and ex
        ),
        timeout_s=120,
        what="job done",
    )


def _raised(q: list[float]) -> list[float]:
    """The arm folded up above ``q``'s place, the tool's orientation kept: a lab's taught transit pose."""
    return [q[0], -2.2, 2.4, q[1] + q[2] + q[3] - 0.2, q[4], q[5]]


def _script_list(values: Any) -> str:
    return "[" + ", ".join(f"{float(v):.9f}" for v in values) + "]"


def _tool_frame_pour(start_tcp: list[float], lip: np.ndarray, tilt_deg: float, steps: int) -> list[list[float]]:
    """The pour as a tool-frame path (a rotation about tool z through the bottle's lip) turned into base-frame
    poses, each ``[x, y, z, rx, ry, rz, v, a, blend]`` as ur_rtde's moveL(path) takes them."""
    tcp = pose_to_se3(start_tcp)
    lip_tool = tcp.actInv(lip)
    path = []
    for i in range(1, steps + 1):
        turn = pin.exp3(np.array([0.0, 0.0, math.radians(tilt_deg) * i / steps]))
        tool = pin.SE3(turn, lip_tool - turn @ lip_tool)
        path.append(se3_to_pose(tcp * tool) + [0.05, 0.5, 0.015 if i < steps else 0.0])
    return path


def test_the_papers_pour_sent_as_movel_paths_fills_the_flask(tmp_path: Path) -> None:
    from labpour.gateway.backends.twin import TwinBackend

    with live_gateway(tmp_path, SPEED_FACTOR, standard_ports=True) as gw:
        for job in (
            {"kind": "device", "device": "incubator", "operation": "open_door"},
            {"kind": "pick_place", "object": "flask_1", "from_location": "incubator_shelf_1", "to_location": "decapper"},
            {"kind": "device", "device": "decapper", "operation": "open"},
            {"kind": "pick_place", "object": "flask_1", "from_location": "decapper", "to_location": "flask_holder"},
            {"kind": "pick_place", "object": "media_bottle", "from_location": "heater", "to_location": "decapper"},
            {"kind": "device", "device": "decapper", "operation": "open"},
        ):
            assert _run_job(gw, job)["status"] == "succeeded", job
        # The lab's pick program (URScript on the secondary port), from the cell model's grasp plan.
        model = TwinBackend(speed_factor=None)
        try:
            plan = model.cell.plan_grasp(model.cell.objects["media_bottle"], "decapper")
            k = model.cell.kin
            lines = [
                "def pick():",
                "  rq_activate()",
                "  rq_open()",
                f"  movej({_script_list(_raised(list(plan['far'])))}, a=1.5, v=0.8)",
                f"  movej({_script_list(plan['far'])}, a=1.5, v=0.8)",
            ]
            lines += [f"  movel(p{_script_list(k.forward(plan[n]))}, a=0.5, v=0.1)" for n in ("pre", "pre_low", "grasp")]
            lines.append("  rq_close()")
            lines += [f"  movel(p{_script_list(k.forward(plan[n]))}, a=0.5, v=0.1)" for n in ("lifted", "pre", "far")]
            lines += [f"  movej({_script_list(_raised(list(plan['far'])))}, a=1.5, v=0.8)", "end", ""]
        finally:
            model.close()
        with socket.create_connection((gw.ur_host, gw.ports["secondary"]), timeout=5) as s:
            s.sendall("\n".join(lines).encode())
            eventually(lambda: gw.state()["robot"]["held_object"] == "media_bottle", timeout_s=60, what="bottle held")
        before = wait_idle(gw, 60)
        cell = httpx.get(f"{gw.http}/cell", timeout=10).json()
        start = cell["pour_start"][cell["objects"]["media_bottle"]["container"]]["flask_holder"]

        control = rtde_control.RTDEControlInterface(gw.ur_host)
        try:
            q_start = control.getInverseKinematics(start["tcp_pose"], _raised(before["robot"]["joints"]))
            assert control.moveJ(_raised(q_start), 1.0, 1.0) and control.moveJ(q_start, 0.5, 0.5)
            pour = _tool_frame_pour(start["tcp_pose"], np.array(start["exit_point"]), 25.0, 8)
            assert control.moveL(pour)
            time.sleep(1.0)  # the hold (4 s of the twin's time at its speed factor)
            back = [p[:6] + [0.05, 0.5, 0.015] for p in reversed(pour[:-1])] + [start["tcp_pose"] + [0.05, 0.5, 0.0]]
            assert control.moveL(back)
            assert same_pose(gw.state()["robot"]["tcp_pose"], start["tcp_pose"])
        finally:
            control.disconnect()
        after = gw.state()["objects"]
        received = after["flask_1"]["liquid_ml"] - before["objects"]["flask_1"]["liquid_ml"]
        poured = before["objects"]["media_bottle"]["liquid_ml"] - after["media_bottle"]["liquid_ml"]
        assert received > 5.0
        assert poured >= received
