"""RTDE (Real-Time Data Exchange, port 30004) framing and message types, named once.

Every RTDE package is ``uint16 size`` (header included), ``uint8 type``, payload, big endian. The twin's
RTDE server (``ur_sockets``), the real-UR backend's reader (``ur_backend``) and the tests and benchmarks that
speak raw RTDE all frame packages with these helpers.
"""

from __future__ import annotations

import socket
import struct
from enum import IntEnum

HEADER = struct.Struct(">HB")


class RTDEMessage(IntEnum):
    REQUEST_PROTOCOL_VERSION = 86  # 'V'
    GET_URCONTROL_VERSION = 118  # 'v'
    TEXT_MESSAGE = 77  # 'M'
    DATA_PACKAGE = 85  # 'U'
    CONTROL_PACKAGE_SETUP_OUTPUTS = 79  # 'O'
    CONTROL_PACKAGE_SETUP_INPUTS = 73  # 'I'
    CONTROL_PACKAGE_START = 83  # 'S'
    CONTROL_PACKAGE_PAUSE = 80  # 'P'


def recv_exact(sock: socket.socket, n: int) -> bytes:
    """Exactly ``n`` bytes from a stream socket (UR's interfaces frame every message by a length prefix)."""
    data = b""
    while len(data) < n:
        chunk = sock.recv(n - len(data))
        if not chunk:
            raise ConnectionError("connection closed by the controller")
        data += chunk
    return data


def pack(kind: int, payload: bytes = b"") -> bytes:
    return HEADER.pack(len(payload) + HEADER.size, kind) + payload


def read_package(sock: socket.socket) -> tuple[int, bytes]:
    """The next package: (type, payload)."""
    size, kind = HEADER.unpack(recv_exact(sock, HEADER.size))
    return kind, recv_exact(sock, size - HEADER.size)


def request(sock: socket.socket, kind: int, payload: bytes = b"") -> bytes:
    """Send one package and return the payload of the first reply of the same type (data packages that
    arrive in between are skipped)."""
    sock.sendall(pack(kind, payload))
    while True:
        got, body = read_package(sock)
        if got == kind:
            return body


def setup_outputs_payload(frequency_hz: float, names: list[str] | tuple[str, ...]) -> bytes:
    """CONTROL_PACKAGE_SETUP_OUTPUTS in protocol 2: the frequency, then the variable names."""
    return struct.pack(">d", frequency_hz) + ",".join(names).encode()
