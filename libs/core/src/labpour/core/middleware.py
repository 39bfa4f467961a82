"""The kit's one ASGI middleware: request id, body limit, idempotent replay, metrics, request log.

Done as a single pure-ASGI layer so the order of these steps is visible in one place:
1. take or make the request id;
2. read the body, refusing it with 413 past the limit (by Content-Length or as it streams);
3. for a POST with ``Idempotency-Key``: replay, refuse (409) or run and remember;
4. record latency and status per route template, and log one line per request.

Steps 1 and 4 are functions (:func:`request_id_of`, :func:`record_request`) so that the one responder
outside this layer, the conditional-GET fast path (``labpour.core.conditional``), does them the same way.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

from labpour.core.idempotency import (
    IDEMPOTENCY_HEADER,
    IN_FLIGHT_PROBLEM_TYPE,
    MAX_KEY_LENGTH,
    IdempotencyStore,
    StoredResponse,
    request_fingerprint,
)
from labpour.core.observability import REQUEST_ID_HEADER, ServiceMetrics, new_request_id, request_id_var
from labpour.core.problems import PROBLEM_MEDIA_TYPE

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

log = logging.getLogger("labpour.http")


class BodyTooLarge(Exception):
    pass


def request_id_of(presented: str | None) -> str:
    """The request's id: the client's ``X-Request-ID`` (at most 128 characters), else a new one."""
    return (presented or new_request_id())[:128]


def request_id_header(request_id: str) -> tuple[bytes, bytes]:
    """The response header that echoes the request id."""
    return REQUEST_ID_HEADER.lower().encode(), request_id.encode()


def record_request(metrics: ServiceMetrics, route: str, method: str, path: str, status: int, elapsed: float) -> None:
    """Count and time one request under its route template; log one line for it (not for /health, /metrics)."""
    metrics.requests.record(route, method, status, elapsed)
    # Checked first: where INFO is off, building the line's fields would cost more than recording the request.
    if route not in ("/health", "/metrics") and log.isEnabledFor(logging.INFO):
        log.info("request", extra={"method": method, "path": path, "status": status, "duration_ms": round(elapsed * 1000, 2)})


def _header(scope: Scope, name: str) -> str | None:
    wanted = name.lower().encode()
    for key, value in scope.get("headers", []):
        if key.lower() == wanted:
            return str(value.decode("latin-1"))
    return None


async def _send_problem(
    send: Send, status: int, title: str, detail: str, request_id: str, path: str, type: str = "about:blank", **extra: Any
) -> None:
    body = json.dumps(
        {"type": type, "title": title, "status": status, "detail": detail, "instance": path, "request_id": request_id, **extra}
    ).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", PROBLEM_MEDIA_TYPE.encode()),
                (b"content-length", str(len(body)).encode()),
                (REQUEST_ID_HEADER.lower().encode(), request_id.encode()),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


class KitMiddleware:
    def __init__(
        self,
        app: ASGIApp,
        *,
        metrics: ServiceMetrics,
        max_body_bytes: int,
        idempotency: Callable[[], IdempotencyStore | None],
    ) -> None:
        self.app = app
        self.metrics = metrics
        self.max_body_bytes = max_body_bytes
        self.idempotency = idempotency

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        request_id = request_id_of(_header(scope, REQUEST_ID_HEADER))
        token = request_id_var.set(request_id)
        scope.setdefault("state", {})["request_id"] = request_id
        method, path = scope["method"], scope["path"]
        started = time.perf_counter()
        status_holder = {"status": 500, "started": False}

        async def send_tracked(message: Message) -> None:
            if message["type"] == "http.response.start":
                status_holder["status"] = message["status"]
                status_holder["started"] = True
                headers = list(message.get("headers", []))
                if not any(k.lower() == REQUEST_ID_HEADER.lower().encode() for k, _ in headers):
                    headers.append(request_id_header(request_id))
                message["headers"] = headers
            await send(message)

        try:
            try:
                body = await self._read_body(scope, receive)
            except BodyTooLarge:
                await _send_problem(
                    send_tracked,
                    413,
                    "Content Too Large",
                    f"Request body exceeds the limit of {self.max_body_bytes} bytes",
                    request_id,
                    path,
                    limit_bytes=self.max_body_bytes,
                )
                return
            replay_receive = _replaying_receive(body, receive)
            key = _header(scope, IDEMPOTENCY_HEADER)
            store = self.idempotency()
            if method == "POST" and key is not None and store is not None:
                await self._idempotent(scope, replay_receive, send_tracked, store, key, body, request_id)
            else:
                await self.app(scope, replay_receive, send_tracked)
        except Exception:
            # Answered here, inside the request's context, so the log line and the reply carry its id.
            log.exception("unhandled error", extra={"path": path})
            if not status_holder["started"]:
                await _send_problem(
                    send_tracked,
                    500,
                    "Internal Server Error",
                    "Internal error; quote the request id when reporting it.",
                    request_id,
                    path,
                )
        finally:
            elapsed = time.perf_counter() - started
            # The route template (set by the router) keeps the label set small: /runs/{run_id}, not ids.
            matched = scope.get("route")
            route = getattr(matched, "path", None) or "unmatched"
            record_request(self.metrics, route, method, path, int(status_holder["status"]), elapsed)
            request_id_var.reset(token)

    async def _read_body(self, scope: Scope, receive: Receive) -> bytes:
        declared = _header(scope, "content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_body_bytes:
            raise BodyTooLarge
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                break
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_body_bytes:
                raise BodyTooLarge
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        return b"".join(chunks)

    async def _idempotent(
        self, scope: Scope, receive: Receive, send: Send, store: IdempotencyStore, key: str, body: bytes, request_id: str
    ) -> None:
        path = scope["path"]
        if not key or len(key) > MAX_KEY_LENGTH:
            await _send_problem(
                send,
                400,
                "Bad Request",
                f"{IDEMPOTENCY_HEADER} must be 1 to {MAX_KEY_LENGTH} characters",
                request_id,
                path,
                errors=[{"field": f"header.{IDEMPOTENCY_HEADER}", "reason": "bad length"}],
            )
            return
        scope_id, fingerprint = request_fingerprint(scope["method"], path, body, _header(scope, "authorization"))
        lookup = store.begin(scope_id, key, fingerprint)
        if lookup.outcome == "mismatch":
            await _send_problem(
                send,
                409,
                "Conflict",
                f"{IDEMPOTENCY_HEADER} was already used with a different request",
                request_id,
                path,
                errors=[{"field": f"header.{IDEMPOTENCY_HEADER}", "reason": "reused with another body"}],
            )
            return
        if lookup.outcome == "in_flight":
            await _send_problem(
                send,
                409,
                "Conflict",
                f"A request with this {IDEMPOTENCY_HEADER} is still being processed; retry later",
                request_id,
                path,
                type=IN_FLIGHT_PROBLEM_TYPE,
            )
            return
        if lookup.outcome == "replay" and lookup.response is not None:
            stored = lookup.response
            headers = [
                (k.encode("latin-1"), v.encode("latin-1"))
                for k, v in stored.headers
                if k.lower() not in ("content-length", REQUEST_ID_HEADER.lower())
            ]
            headers += [(b"content-length", str(len(stored.body)).encode()), (b"idempotent-replayed", b"true")]
            await send({"type": "http.response.start", "status": stored.status, "headers": headers})
            await send({"type": "http.response.body", "body": stored.body})
            return
        captured: dict[str, Any] = {"status": 500, "headers": [], "body": []}

        async def capture(message: Message) -> None:
            if message["type"] == "http.response.start":
                captured["status"] = message["status"]
                captured["headers"] = [(k.decode("latin-1"), v.decode("latin-1")) for k, v in message.get("headers", [])]
            elif message["type"] == "http.response.body":
                captured["body"].append(message.get("body", b""))
            await send(message)

        try:
            await self.app(scope, receive, capture)
        except BaseException:
            store.abandon(scope_id, key)
            raise
        store.finish(scope_id, key, StoredResponse(captured["status"], captured["headers"], b"".join(captured["body"])))


def _replaying_receive(body: bytes, receive: Receive) -> Receive:
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay
