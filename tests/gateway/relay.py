"""A TCP relay in front of one of a controller's sockets, for tests that cut the network between a client and
the controller: it can hold back what the controller sends (a link that goes silent, connections left open),
or go away altogether (connections closed, the port refusing) and come back on the same port."""

from __future__ import annotations

import contextlib
import socket
import threading
from types import TracebackType


class Relay:
    """Listens on ``(host, port)`` (a free port when 0) and forwards each connection to ``upstream``."""

    def __init__(self, host: str, upstream: tuple[str, int], port: int = 0) -> None:
        self.upstream = upstream
        self.flowing = threading.Event()  # cleared: the controller's bytes are held back (the link is silent)
        self.flowing.set()
        self._lock = threading.Lock()
        self._sockets: list[socket.socket] = []
        self._threads: list[threading.Thread] = []
        self._listener: socket.socket | None = None
        self._stopping = threading.Event()
        self.host = host
        self.port = port
        self.start()

    @property
    def listening(self) -> bool:
        return self._listener is not None

    # ---- what a test does to the link ---------------------------------------------------------------
    def hold(self) -> None:
        """The controller's bytes stop arriving; every connection stays open."""
        self.flowing.clear()

    def release(self) -> None:
        self.flowing.set()

    def start(self) -> None:
        """Listen (again, on the same port)."""
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind((self.host, self.port))
        listener.listen()
        listener.settimeout(0.1)
        self.port = int(listener.getsockname()[1])
        self._stopping.clear()
        self._listener = listener
        self._spawn(self._accept, listener)

    def kill(self) -> None:
        """Stop listening and close every connection: the controller's socket is gone."""
        self._stopping.set()
        with self._lock:
            sockets, self._sockets = self._sockets, []
            threads, self._threads = self._threads, []
            listener, self._listener = self._listener, None
        for sock in sockets:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            sock.close()
        if listener is not None:
            listener.close()
        for thread in threads:
            thread.join(5)

    def __enter__(self) -> Relay:
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.flowing.set()
        self.kill()

    # ---- inside ---------------------------------------------------------------------------------------
    def _spawn(self, target: object, *args: object) -> None:
        thread = threading.Thread(target=target, args=args, daemon=True, name="test-relay")  # type: ignore[arg-type]
        with self._lock:
            self._threads.append(thread)
        thread.start()

    def _accept(self, listener: socket.socket) -> None:
        while not self._stopping.is_set():
            try:
                client, _ = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            try:
                controller = socket.create_connection(self.upstream, timeout=5)
            except OSError:
                client.close()
                continue
            for sock in (client, controller):
                sock.settimeout(0.1)
            with self._lock:
                self._sockets += [client, controller]
            self._spawn(self._pump, client, controller, None)
            self._spawn(self._pump, controller, client, self.flowing)

    def _pump(self, source: socket.socket, sink: socket.socket, gate: threading.Event | None) -> None:
        while not self._stopping.is_set():
            if gate is not None and not gate.wait(0.1):
                continue  # held back: nothing is read, so nothing is lost; it all arrives once released
            try:
                chunk = source.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                break
            if not chunk:
                break
            try:
                sink.sendall(chunk)
            except OSError:
                break
        for sock in (source, sink):
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
