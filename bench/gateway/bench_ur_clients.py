"""ur_rtde's RTDEControlInterface against the twin, side by side with the twin's own /execute, one gateway
process at real-time speed on UR's port numbers:

- moveL command latency: from the call (ur_rtde ``moveL(..., asynchronous=True)``, or ``POST /execute``
  of a one-line ``movel``) to motion start, seen by one RTDEReceiveInterface as the first non-zero joint
  speed (so both include its 500 Hz sampling);
- servoJ at 500 Hz for 5 s (a 0.1 rad, 0.5 Hz sine on the base joint): ur_rtde sends each set point
  with ``initPeriod``/``waitPeriod``; the achieved command rate and the tracking error (set point minus
  the actual joint read on receive in the same cycle); /execute runs the same set points as a URScript
  ``servoj`` loop, its error against the script's trajectory at the controller timestamps on receive.

Results are printed and written to bench/results/gateway_ur_clients.json with date, commit and machine.
Run: ``python -m bench.gateway.bench_ur_clients``.
"""

from __future__ import annotations

import json
import math
import time
import uuid
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from bench.gateway.common import state_dir
from bench.results import write_json
from labpour.core.provenance import commit, date, machine, machine_facts
from tests.gateway.live import LiveGateway, live_gateway, wait_idle

ROOT = Path(__file__).resolve().parents[2]
MOVES = 20
SERVO_S = 5.0
SERVO_DT = 0.002
AMPLITUDE_RAD = 0.1
FREQUENCY_HZ = 0.5


def _moving(receive: Any) -> bool:
    return max(abs(v) for v in receive.getActualQd()) > 1e-6


def _wait(condition: Any, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise RuntimeError("benchmark step timed out")
        time.sleep(0.0002)


def _execute(gw: LiveGateway, script: str) -> str:
    response = httpx.post(
        f"{gw.http}/execute",
        json={"job": {"kind": "urscript", "script": script}},
        headers={"Idempotency-Key": uuid.uuid4().hex},
        timeout=10,
    )
    response.raise_for_status()
    return str(response.json()["id"])


def _finished(gw: LiveGateway, execution_id: str) -> bool:
    status = httpx.get(f"{gw.http}/executions/{execution_id}", timeout=10).json()["status"]
    if status in ("failed", "aborted"):
        raise RuntimeError(f"execution {execution_id} {status}")
    return status == "succeeded"


def _stats_ms(values: list[float]) -> dict[str, float]:
    a = np.asarray(values) * 1000
    return {
        "median_ms": round(float(np.median(a)), 2),
        "p90_ms": round(float(np.percentile(a, 90)), 2),
        "max_ms": round(float(a.max()), 2),
    }


def movel_latency_rtde(control: Any, receive: Any) -> list[float]:
    home = receive.getActualTCPPose()
    out = []
    for _ in range(MOVES):
        target = list(home)
        target[2] += 0.03
        t0 = time.perf_counter()
        control.moveL(target, 0.25, 1.2, True)
        _wait(lambda: _moving(receive))
        out.append(time.perf_counter() - t0)
        _wait(lambda: control.getAsyncOperationProgress() < 0)
        control.moveL(home, 0.25, 1.2)
        _wait(lambda: not _moving(receive))
    return out


def movel_latency_execute(gw: LiveGateway, receive: Any) -> list[float]:
    home = wait_idle(gw)["robot"]["tcp_pose"]
    out = []
    for _ in range(MOVES):
        target = list(home)
        target[2] += 0.03
        t0 = time.perf_counter()
        up = _execute(gw, f"movel(p{target}, a=1.2, v=0.25)\n")
        _wait(lambda: _moving(receive))
        out.append(time.perf_counter() - t0)
        _wait(lambda up=up: _finished(gw, up))
        down = _execute(gw, f"movel(p{home}, a=1.2, v=0.25)\n")
        _wait(lambda down=down: _finished(gw, down))
    return out


def servoj_rtde(control: Any, receive: Any) -> dict[str, float]:
    q0 = receive.getActualQ()
    cycles = int(SERVO_S / SERVO_DT)
    errors = []
    start = time.perf_counter()
    for i in range(cycles):
        t_start = control.initPeriod()
        q = list(q0)
        q[0] = q0[0] + AMPLITUDE_RAD * math.sin(2 * math.pi * FREQUENCY_HZ * i * SERVO_DT)
        control.servoJ(q, 0.5, 0.5, SERVO_DT, 0.1, 300)
        errors.append(q[0] - receive.getActualQ()[0])
        control.waitPeriod(t_start)
    elapsed = time.perf_counter() - start
    control.servoStop()
    e = np.abs(np.asarray(errors[50:]))  # after the first 0.1 s
    return {
        "rate_hz": round(cycles / elapsed, 1),
        "error_rms_mrad": round(float(np.sqrt((e**2).mean())) * 1000, 3),
        "error_max_mrad": round(float(e.max()) * 1000, 3),
    }


def servoj_execute(gw: LiveGateway, receive: Any) -> dict[str, float]:
    q0 = wait_idle(gw)["robot"]["joints"]
    cycles = int(SERVO_S / SERVO_DT)
    script = (
        "def servo_sine():\n  q = get_actual_joint_positions()\n  i = 0\n"
        f"  while i < {cycles}:\n"
        f"    q[0] = {q0[0]!r} + {AMPLITUDE_RAD} * sin(2 * {math.pi!r} * {FREQUENCY_HZ} * i * {SERVO_DT})\n"
        f"    servoj(q, t={SERVO_DT})\n    i = i + 1\n  end\nend\n"
    )
    samples: list[tuple[float, float, float]] = []
    execution = _execute(gw, script)
    _wait(lambda: _moving(receive))
    while not _finished(gw, execution):
        samples.append((time.perf_counter(), receive.getTimestamp(), receive.getActualQ()[0]))
        time.sleep(SERVO_DT)
    wall = np.array([s[0] for s in samples])
    stamp = np.array([s[1] for s in samples])
    q = np.array([s[2] for s in samples])
    # Where on its trajectory the first sample that moved lies gives the program's start in controller time.
    moved = np.flatnonzero(np.abs(q - q0[0]) > 1e-9)
    first = int(moved[0])
    phase = math.asin(max(-1.0, min(1.0, (q[first] - q0[0]) / AMPLITUDE_RAD)))
    t_first = stamp[first] - phase / (2 * math.pi * FREQUENCY_HZ)
    steady = stamp - t_first > 0.1
    planned = q0[0] + AMPLITUDE_RAD * np.sin(2 * math.pi * FREQUENCY_HZ * (stamp - t_first))
    e = np.abs(planned - q)[steady & (stamp - t_first < SERVO_S)]
    motion_wall = wall[-1] - wall[first]
    return {
        "rate_hz": round(cycles / motion_wall, 1),
        "error_rms_mrad": round(float(np.sqrt((e**2).mean())) * 1000, 3),
        "error_max_mrad": round(float(e.max()) * 1000, 3),
    }


def main() -> None:
    import dashboard_client
    import rtde_control
    import rtde_receive

    started_on = machine()
    with live_gateway(state_dir(), "1", standard_ports=True) as gw:
        receive = rtde_receive.RTDEReceiveInterface(gw.ur_host)
        try:
            control = rtde_control.RTDEControlInterface(gw.ur_host)
            try:
                rtde_latency = movel_latency_rtde(control, receive)
                rtde_servo = servoj_rtde(control, receive)
            finally:
                control.disconnect()
            dashboard = dashboard_client.DashboardClient(gw.ur_host)
            dashboard.connect()
            dashboard.stop()  # the control script keeps running after the client disconnects, as on a UR
            dashboard.disconnect()
            execute_latency = movel_latency_execute(gw, receive)
            execute_servo = servoj_execute(gw, receive)
        finally:
            receive.disconnect()
    result = {
        "date": date(),
        "commit": commit(ROOT),
        "machine": machine_facts(),
        "speed_factor": 1,
        "movel_latency": {
            "ur_rtde": _stats_ms(rtde_latency),
            "execute": _stats_ms(execute_latency),
            "moves": MOVES,
            "median_ratio_ur_rtde_to_execute": round(float(np.median(rtde_latency)) / float(np.median(execute_latency)), 2),
        },
        "servoj_500hz": {
            "ur_rtde": rtde_servo,
            "execute": execute_servo,
            "seconds": SERVO_S,
            "rate_ratio_ur_rtde_to_execute": round(rtde_servo["rate_hz"] / execute_servo["rate_hz"], 2),
            "trajectory": f"{AMPLITUDE_RAD} rad, {FREQUENCY_HZ} Hz sine on joint 0",
        },
    }
    print(json.dumps(result, indent=2))
    write_json("gateway_ur_clients", result, started_on=started_on)


if __name__ == "__main__":
    main()
