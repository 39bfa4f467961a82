"""The twin's UR sockets, accepted by real clients: ur_rtde's RTDEReceiveInterface and DashboardClient,
URScript on the secondary interface, primary/real-time state streams, RTDE protocol details, garbage input.

The gateway runs as its own process. ur_rtde always connects to RTDE on port 30004, so the twin's UR
sockets bind a loopback address of their own (127.x.y.z), which leaves 127.0.0.1:30004 alone.
"""

from __future__ import annotations

import re
import socket
import struct
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from labpour.core.testing import eventually, holds_throughout
from labpour.gateway import rtde
from labpour.gateway.rtde import recv_exact
from labpour.gateway.ur_protocol import RTDEMessage as M
from tests.gateway.live import LiveGateway, live_gateway
from tests.gateway.live import wait_idle as _wait_idle

dashboard_client = pytest.importorskip("dashboard_client")
rtde_receive = pytest.importorskip("rtde_receive")


@pytest.fixture(scope="module")
def gateway(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveGateway]:
    with live_gateway(tmp_path_factory.mktemp("gateway-state"), "1") as gw:
        yield gw


def test_rtde_receive_interface_reads_the_twins_joints_and_tcp_pose(gateway: LiveGateway) -> None:
    receiver = rtde_receive.RTDEReceiveInterface(gateway.ur_host)
    try:
        state = _wait_idle(gateway)
        q = receiver.getActualQ()
        tcp = receiver.getActualTCPPose()
        assert max(abs(a - b) for a, b in zip(q, state["robot"]["joints"], strict=True)) < 1e-6
        assert max(abs(a - b) for a, b in zip(tcp, state["robot"]["tcp_pose"], strict=True)) < 1e-6
        assert receiver.getRobotMode() == 7  # RUNNING
        assert receiver.getSafetyMode() == 1  # NORMAL
        t0 = receiver.getTimestamp()
        eventually(lambda: receiver.getTimestamp() > t0, what="the RTDE timestamp advancing")
    finally:
        receiver.disconnect()


def test_dashboard_client_powers_releases_plays_and_stops(gateway: LiveGateway) -> None:
    gateway.programs.mkdir(parents=True, exist_ok=True)
    (gateway.programs / "wave.script").write_text(
        "def wave():\n  q = get_actual_joint_positions()\n  q[5] = q[5] + 0.5\n  movej(q, a=0.5, v=0.2)\n"
        "  q[5] = q[5] - 0.5\n  movej(q, a=0.5, v=0.2)\nend\n"
    )
    client = dashboard_client.DashboardClient(gateway.ur_host, gateway.ports["dashboard"])
    client.connect()
    try:
        assert client.isConnected()
        client.powerOff()
        assert client.robotmode() == "Robotmode: POWER_OFF"
        client.powerOn()
        assert client.robotmode() == "Robotmode: IDLE"
        client.brakeRelease()
        assert client.robotmode() == "Robotmode: RUNNING"
        assert client.isInRemoteControl()
        assert client.polyscopeVersion().startswith("5.")
        client.loadURP("wave.script")
        client.play()
        eventually(client.running, what="the dashboard's program running")
        assert client.programState().startswith("PLAYING")
        client.stop()
        assert not client.running()
        assert client.programState().startswith("STOPPED")
        assert client.safetymode() == "Safetymode: NORMAL"
    finally:
        client.disconnect()


def test_dashboard_replies_to_bad_requests_as_ur_does(gateway: LiveGateway) -> None:
    with socket.create_connection((gateway.ur_host, gateway.ports["dashboard"]), timeout=5) as s:
        f = s.makefile("rwb")
        assert f.readline() == b"Connected: Universal Robots Dashboard Server\n"

        def ask(line: str) -> str:
            f.write(line.encode() + b"\n")
            f.flush()
            return f.readline().decode().rstrip("\n")

        assert ask("load nothing.urp") == "File not found: nothing.urp"
        assert ask("load ../../etc/passwd") == "File not found: ../../etc/passwd"
        assert ask("dance") == "could not understand: 'dance'"
        assert ask("running") == "Program running: false"
        assert ask("unlock protective stop") == "Protective stop releasing"
        assert ask("quit") == "Disconnected"


# UR's documented reply to each dashboard command (5.x e-Series), walked through in an order that gives each
# command the state it acts on: (the command's usage as documented, the line sent, the reply as a pattern).
DOCUMENTED_DASHBOARD = [
    ("load <program.urp>", "load hold.script", r"Loading program: hold\.script"),
    ("get loaded program", "get loaded program", r"Loaded program: .*hold\.script"),
    ("programState", "programState", r"STOPPED hold\.script"),
    ("isProgramSaved", "isProgramSaved", r"(true|false) hold\.script"),
    ("play", "play", r"Starting program"),
    ("running", "running", r"Program running: true"),
    ("pause", "pause", r"Pausing program"),
    ("programState", "programstate", r"PAUSED hold\.script"),
    ("running", "running", r"Program running: false"),
    ("play", "play", r"Starting program"),
    ("programState", "programState", r"PLAYING hold\.script"),
    ("stop", "stop", r"Stopped"),
    ("pause", "pause", r"Failed to execute: pause"),
    ("power off", "power off", r"Powering off"),
    ("robotmode", "robotmode", r"Robotmode: POWER_OFF"),
    ("play", "play", r"Failed to execute: play"),
    ("power on", "power on", r"Powering on"),
    ("robotmode", "ROBOTMODE", r"Robotmode: IDLE"),
    ("brake release", "brake release", r"Brake releasing"),
    ("robotmode", "robotmode", r"Robotmode: RUNNING"),
    ("safetymode", "safetymode", r"Safetymode: NORMAL"),
    ("safetystatus", "safetystatus", r"Safetystatus: NORMAL"),
    ("popup <popup-text>", "popup Media bottle low", r"showing popup"),
    ("close popup", "close popup", r"closing popup"),
    ("close safety popup", "close safety popup", r"closing safety popup"),
    ("addToLog <log-message>", "addToLog pour 3 done", r"Added log message"),
    ("addToLog <log-message>", "addToLog", r"No log message to add"),
    ("PolyscopeVersion", "PolyscopeVersion", r"URSoftware 5\.\d+\.\d+\.\d+ \(.+\)"),
    ("version", "version", r"5\.\d+\.\d+\.\d+"),
    ("is in remote control", "is in remote control", r"true|false"),
    ("get serial number", "get serial number", r"20\d+"),
    ("get robot model", "get robot model", r"UR\d+"),
    ("get operational mode", "get operational mode", r"NONE|MANUAL|AUTOMATIC"),
    (
        "clear operational mode",
        "clear operational mode",
        r"No longer controlling the operational mode\. Current operational mode: '(NONE|MANUAL|AUTOMATIC)'\.",
    ),
    ("restart safety", "restart safety", r"Restarting safety"),
    ("robotmode", "robotmode", r"Robotmode: POWER_OFF"),  # the safety system restarts with the arm powered off
    ("power on", "power on", r"Powering on"),
    ("brake release", "brake release", r"Brake releasing"),
    ("unlock protective stop", "unlock protective stop", r"Protective stop releasing"),
    ("shutdown", "shutdown", r"Shutting down"),
    ("quit", "quit", r"Disconnected"),
]


def test_every_dashboard_command_answers_as_ur_documents_it(gateway: LiveGateway) -> None:
    from labpour.gateway.ur_sockets.dashboard import DASHBOARD_COMMANDS

    assert {usage for usage, _, _ in DOCUMENTED_DASHBOARD} == {c.usage for c in DASHBOARD_COMMANDS}
    gateway.programs.mkdir(parents=True, exist_ok=True)
    (gateway.programs / "hold.script").write_text("def hold():\n  sleep(30)\nend\n")
    with socket.create_connection((gateway.ur_host, gateway.ports["dashboard"]), timeout=5) as s:
        f = s.makefile("rwb")
        assert f.readline() == b"Connected: Universal Robots Dashboard Server\n"
        for _, line, reply in DOCUMENTED_DASHBOARD:
            f.write(line.encode() + b"\n")
            f.flush()
            answer = f.readline().decode().rstrip("\n")
            assert re.fullmatch(reply, answer), f"{line!r} answered {answer!r}, UR documents {reply!r}"
        assert f.readline() == b""  # quit closes the connection


def test_dashboard_reports_a_protective_stop_and_unlocks_it(gateway: LiveGateway) -> None:
    with socket.create_connection((gateway.ur_host, gateway.ports["dashboard"]), timeout=5) as s:
        f = s.makefile("rwb")
        f.readline()

        def ask(line: str) -> str:
            f.write(line.encode() + b"\n")
            f.flush()
            return f.readline().decode().rstrip("\n")

        assert ask("load hold.script") == "Loading program: hold.script"
        assert httpx.post(f"{gateway.http}/stop", timeout=10).status_code == 200
        assert ask("safetymode") == "Safetymode: PROTECTIVE_STOP"
        assert ask("safetystatus") == "Safetystatus: PROTECTIVE_STOP"
        assert ask("play") == "Failed to execute: play"
        assert ask("unlock protective stop") == "Protective stop releasing"
        assert ask("safetymode") == "Safetymode: NORMAL"


def test_urscript_on_the_secondary_port_moves_the_twin_and_rtde_shows_the_motion(gateway: LiveGateway) -> None:
    receiver = rtde_receive.RTDEReceiveInterface(gateway.ur_host)
    try:
        start = _wait_idle(gateway)["robot"]["joints"]
        target = list(start)
        target[0] -= 0.3
        program = f"def move():\n  movej({target}, a=1.4, v=1.05)\nend\n"
        with socket.create_connection((gateway.ur_host, gateway.ports["secondary"]), timeout=5) as s:
            s.sendall(program.encode())
            seen_moving: list[bool] = []

            def moved_to_target() -> bool:
                if max(abs(v) for v in receiver.getActualQd()) > 0.05:
                    seen_moving.append(True)
                return bool(seen_moving) and abs(receiver.getActualQ()[0] - target[0]) < 1e-6

            eventually(moved_to_target, 10, what="RTDE showing the arm move, then at the target", interval_s=0.005)
        assert abs(receiver.getActualQ()[0] - target[0]) < 1e-6
        assert abs(_wait_idle(gateway)["robot"]["joints"][0] - target[0]) < 1e-6
    finally:
        receiver.disconnect()


def test_a_new_program_aborts_the_running_one(gateway: LiveGateway) -> None:
    start = _wait_idle(gateway)["robot"]["joints"]
    target = list(start)
    target[4] += 0.2
    with socket.create_connection((gateway.ur_host, gateway.ports["secondary"]), timeout=5) as s:
        s.sendall(b"def waiting():\n  sleep(30)\nend\n")
        eventually(lambda: gateway.state()["robot"]["program_running"], what="the waiting program running")
        s.sendall(f"movej({target}, a=1.4, v=1.05)\n".encode())
        state = _wait_idle(gateway, timeout_s=10)
    assert abs(state["robot"]["joints"][4] - target[4]) < 1e-6


def test_a_secondary_program_runs_beside_the_main_one(gateway: LiveGateway) -> None:
    with socket.create_connection((gateway.ur_host, gateway.ports["secondary"]), timeout=5) as s:
        s.sendall(b"def waiting():\n  sleep(5)\nend\n")
        eventually(lambda: gateway.state()["robot"]["program_running"], what="the waiting program running")
        s.sendall(b"sec io():\n  set_digital_out(6, True)\nend\n")
        state = eventually(
            lambda: (robot := gateway.state()["robot"])["digital_out"][6] and robot,
            what="digital out 6 set by the secondary program",
        )
        assert state["program_running"] is True  # the main program was not aborted
        s.sendall(b"stopj(2.0)\n")  # a main program: ends the waiting one
    _wait_idle(gateway)


def _read_message(sock: socket.socket) -> tuple[int, bytes]:
    head = recv_exact(sock, 5)
    length, kind = struct.unpack(">iB", head)
    return kind, recv_exact(sock, length - 5)


def test_primary_interface_sends_version_then_robot_state(gateway: LiveGateway) -> None:
    with socket.create_connection((gateway.ur_host, gateway.ports["primary"]), timeout=5) as s:
        kind, body = _read_message(s)
        assert kind == 20 and body[9] == 3  # robot message, version sub-type
        assert b"URControl" in body
        kind, body = _read_message(s)
        assert kind == 16
        subs: dict[int, bytes] = {}
        i = 0
        while i < len(body):
            length, sub = struct.unpack_from(">iB", body, i)
            subs[sub] = body[i + 5 : i + length]
            i += length
        assert {0, 1, 4} <= set(subs)
        q = [struct.unpack_from(">d", subs[1], 41 * j)[0] for j in range(6)]
        state = _wait_idle(gateway)
        assert max(abs(a - b) for a, b in zip(q, state["robot"]["joints"], strict=True)) < 1e-6
        tcp = struct.unpack_from(">6d", subs[4])
        assert max(abs(a - b) for a, b in zip(tcp, state["robot"]["tcp_pose"], strict=True)) < 1e-6


def test_secondary_reports_a_script_error_with_line_and_column(gateway: LiveGateway) -> None:
    with socket.create_connection((gateway.ur_host, gateway.ports["secondary"]), timeout=5) as s:
        _read_message(s)  # version
        s.sendall(b"def bad():\n  x = 1\n  movej([0, 0, 0, 0, 0, 0], a=)\nend\n")
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            kind, body = _read_message(s)
            if kind == 20 and body[9] == 10:  # runtime exception
                line, column = struct.unpack_from(">ii", body, 10)
                assert (line, column) == (3, 31)
                break
        else:
            raise AssertionError("no runtime exception message")


def test_realtime_interface_streams_fixed_packets(gateway: LiveGateway) -> None:
    with socket.create_connection((gateway.ur_host, gateway.ports["realtime"]), timeout=5) as s:
        head = recv_exact(s, 4)
        (length,) = struct.unpack(">i", head)
        assert length == 1220
        values = struct.unpack(">152d", recv_exact(s, length - 4))
        state = _wait_idle(gateway)
        assert max(abs(a - b) for a, b in zip(values[31:37], state["robot"]["joints"], strict=True)) < 1e-6
        assert values[94] == 7  # robot mode RUNNING


def test_a_realtime_client_that_never_reads_the_stream_still_sends_programs(gateway: LiveGateway) -> None:
    # ur_rtde's script client writes its control script to 30003 and never reads the 500 Hz stream. Once the
    # kernel's buffers are full the twin must hold the connection and still run what comes on it.
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # small buffers fill in a fraction of a second
        s.settimeout(5)
        s.connect((gateway.ur_host, gateway.ports["realtime"]))
        time.sleep(2.0)  # the client's behaviour, not a wait for a condition: 1000 packets, about 1.2 MB, not read
        for on in (True, False):
            s.sendall(f"set_standard_digital_out(6, {on})\n".encode())
            eventually(lambda on=on: gateway.state()["robot"]["digital_out"][6] is on, what=f"output 6 {on}")


def test_rtde_protocol_setup_and_not_found(gateway: LiveGateway) -> None:
    # The package types are the RTDE guide's character codes: 'V', 'v', 'O', 'I', 'S', 'U', 'P'.
    assert [
        int(m)
        for m in (
            M.REQUEST_PROTOCOL_VERSION,
            M.GET_URCONTROL_VERSION,
            M.CONTROL_PACKAGE_SETUP_OUTPUTS,
            M.CONTROL_PACKAGE_SETUP_INPUTS,
            M.CONTROL_PACKAGE_START,
            M.DATA_PACKAGE,
            M.CONTROL_PACKAGE_PAUSE,
        )
    ] == [ord(c) for c in "VvOISUP"]
    with socket.create_connection((gateway.ur_host, 30004), timeout=5) as s:
        assert rtde.request(s, M.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2)) == b"\x01"
        major, _minor, _, _ = struct.unpack(">IIII", rtde.request(s, M.GET_URCONTROL_VERSION))
        assert major >= 5
        reply = rtde.request(
            s, M.CONTROL_PACKAGE_SETUP_OUTPUTS, rtde.setup_outputs_payload(125.0, ["actual_q", "no_such_variable"])
        )
        assert reply[0] == 0 and reply[1:].decode() == "VECTOR6D,NOT_FOUND"
        reply = rtde.request(
            s,
            M.CONTROL_PACKAGE_SETUP_OUTPUTS,
            rtde.setup_outputs_payload(125.0, ["timestamp", "actual_q", "output_int_register_12"]),
        )
        assert reply[1:].decode() == "DOUBLE,VECTOR6D,INT32"
        reply = rtde.request(
            s, M.CONTROL_PACKAGE_SETUP_INPUTS, b"input_int_register_30,standard_digital_output_mask,standard_digital_output"
        )
        assert reply[0] >= 1 and reply[1:].decode() == "INT32,UINT8,UINT8"
        with socket.create_connection((gateway.ur_host, 30004), timeout=5) as other:
            assert rtde.request(other, M.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2)) == b"\x01"
            taken = rtde.request(other, M.CONTROL_PACKAGE_SETUP_INPUTS, b"input_int_register_30")
            assert taken[0] == 0 and taken[1:].decode() == "IN_USE"
        assert rtde.request(s, M.CONTROL_PACKAGE_START) == b"\x01"
        # An input data package written out byte by byte: size 10, 'U', recipe, int32 register, mask, outputs.
        s.sendall(struct.pack(">HBBiBB", 3 + 1 + 4 + 1 + 1, 85, reply[0], 7, 0b100, 0b100))
        kind, body = rtde.read_package(s)
        assert kind == M.DATA_PACKAGE and len(body) == 1 + 8 + 48 + 4
        eventually(lambda: gateway.state()["robot"]["digital_out"][2] is True, what="digital out 2 set over RTDE")
        assert rtde.request(s, M.CONTROL_PACKAGE_PAUSE) == b"\x01"


@pytest.mark.parametrize("port_name", ["dashboard", "primary", "secondary", "realtime", "rtde"])
def test_garbage_closes_only_that_connection(gateway: LiveGateway, port_name: str) -> None:
    with socket.create_connection((gateway.ur_host, gateway.ports["dashboard"]), timeout=5) as keeper:
        keeper.recv(100)
        with socket.create_connection((gateway.ur_host, gateway.ports[port_name]), timeout=5) as s:
            s.sendall(b"\x00\x01\xff\xfe garbage \x80\x81\n" * 4)
            deadline = time.monotonic() + 5
            closed = False
            while time.monotonic() < deadline:
                try:
                    if s.recv(65536) == b"":
                        closed = True
                        break
                except (ConnectionResetError, TimeoutError):
                    closed = True
                    break
            assert closed
        keeper.sendall(b"robotmode\n")
        assert keeper.recv(100).startswith(b"Robotmode: ")
    assert gateway.state()["robot"]["safety_mode"] == "NORMAL"


def test_an_execution_cut_off_by_a_crash_is_aborted_on_restart_and_never_rerun(tmp_path: Path) -> None:
    job = {"job": {"kind": "urscript", "script": "def slow():\n  sleep(30)\n  set_digital_out(5, True)\nend\n"}}
    with live_gateway(tmp_path, "1") as first:
        response = httpx.post(f"{first.http}/execute", json=job, headers={"Idempotency-Key": "crash-1"}, timeout=10)
        assert response.status_code == 202
        execution_id = response.json()["id"]
        eventually(
            lambda: httpx.get(f"{first.http}/executions/{execution_id}", timeout=5).json()["status"] == "running",
            what="the execution running",
        )
        first.process.kill()  # no shutdown: the process dies mid-execution
        first.process.wait(10)
    with live_gateway(tmp_path, "1") as second:
        found = httpx.get(f"{second.http}/executions", params={"idempotency_key": "crash-1"}, timeout=10).json()
        assert found["id"] == execution_id and found["status"] == "aborted"
        assert "restarted" in found["error"]["message"]
        again = httpx.post(f"{second.http}/execute", json=job, headers={"Idempotency-Key": "crash-1"}, timeout=10)
        assert again.status_code == 202 and again.json()["id"] == execution_id
        # The replay started nothing: for a while no program runs and the slow script's output stays off.
        holds_throughout(
            lambda: (robot := second.state()["robot"])["program_running"] is False and robot["digital_out"][5] is False,
            1.0,
            what="the replayed key starting nothing",
        )
