"""RTDE stream from the gateway process at 500 Hz: achieved rate and jitter of packet arrival and of
the controller timestamps in the packets, over 10 s, with a raw RTDE protocol-2 client.
Written, with date, commit and machine, to bench/results/gateway_rtde_stream.md.
"""

from __future__ import annotations

import os
import socket
import struct
import subprocess
import sys
import time

import httpx
import numpy as np

from bench.gateway.common import state_dir
from bench.results import ResultLog
from labpour.gateway import rtde
from labpour.gateway.ur_protocol import RTDEMessage


def _free(host: str) -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def main() -> None:
    log = ResultLog("gateway_rtde_stream", "Gateway: RTDE stream at 500 Hz from the gateway process, raw client, 10 s")
    host = "127.0.77.1"
    http_port = _free("127.0.0.1")
    rtde_port = _free(host)
    env = dict(
        os.environ,
        LABPOUR_GATEWAY_PORT=str(http_port),
        LABPOUR_GATEWAY_STATE_DIR=str(state_dir()),
        LABPOUR_GATEWAY_UR_BIND_HOST=host,
        LABPOUR_GATEWAY_RTDE_PORT=str(rtde_port),
        LABPOUR_GATEWAY_DASHBOARD_PORT=str(_free(host)),
        LABPOUR_GATEWAY_PRIMARY_PORT=str(_free(host)),
        LABPOUR_GATEWAY_SECONDARY_PORT=str(_free(host)),
        LABPOUR_GATEWAY_REALTIME_PORT=str(_free(host)),
        LABPOUR_GATEWAY_LOG_LEVEL="WARNING",
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "labpour.gateway"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        for _ in range(300):
            try:
                if httpx.get(f"http://127.0.0.1:{http_port}/ready", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        with socket.create_connection((host, rtde_port)) as s:
            rtde.request(s, RTDEMessage.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2))
            rtde.request(
                s,
                RTDEMessage.CONTROL_PACKAGE_SETUP_OUTPUTS,
                rtde.setup_outputs_payload(500.0, ["timestamp", "actual_q", "actual_qd", "actual_TCP_pose", "robot_mode"]),
            )
            rtde.request(s, RTDEMessage.CONTROL_PACKAGE_START)
            arrivals, stamps = [], []
            end = time.perf_counter() + 10.0
            while time.perf_counter() < end:
                kind, body = rtde.read_package(s)
                if kind == RTDEMessage.DATA_PACKAGE:
                    arrivals.append(time.perf_counter())
                    stamps.append(struct.unpack_from(">d", body, 1)[0])
        a = np.diff(arrivals) * 1000
        log.print(f"packets: {len(arrivals)} in 10 s = {len(arrivals) / (arrivals[-1] - arrivals[0]):.1f} Hz (requested 500 Hz)")
        log.print(
            f"arrival interval: mean {a.mean():.3f} ms, std {a.std():.3f} ms, p99 {np.percentile(a, 99):.3f} ms, "
            f"max {a.max():.3f} ms"
        )
        st = np.diff(stamps) * 1000
        log.print(f"controller timestamp step: mean {st.mean():.3f} ms, std {st.std():.3f} ms")
        log.write()
    finally:
        proc.terminate()
        proc.wait(15)


if __name__ == "__main__":
    main()
