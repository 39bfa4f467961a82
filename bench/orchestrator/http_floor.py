"""A bare ASGI app that replays recorded answers: what the HTTP server alone costs per request.

``python -m bench.orchestrator.http_floor PORT ANSWERS_JSON`` serves each recorded path with its recorded
headers and body (status 200) and answers an ``If-None-Match`` that names the recorded ETag with 304 and no
body, through uvicorn with the options ``labpour.core.serve`` gives a service. No routing, validation,
middleware or encoding runs, so its requests per second bound what any application code on this server can
reach, and its 304-to-200 ratio is the most a conditional GET can gain over a full one of the same bytes.

ANSWERS_JSON: ``{path: {"headers": [[name, value], ...], "body": text}}``.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Awaitable, Callable, MutableMapping
from pathlib import Path
from typing import Any

import uvicorn

from labpour.core.serve import GRACEFUL_SHUTDOWN_S, UVICORN_OPTIONS

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]


def replay_app(answers: dict[str, dict[str, Any]]) -> Callable[..., Awaitable[None]]:
    prepared = {}
    for path, answer in answers.items():
        headers = [(k.lower().encode(), v.encode()) for k, v in answer["headers"] if k.lower() not in ("date", "server")]
        etag = next((v for k, v in headers if k == b"etag"), None)
        kept = [(k, v) for k, v in headers if k not in (b"content-length", b"content-type")]
        prepared[path] = (headers, answer["body"].encode(), etag, kept)

    async def app(scope: Scope, receive: Callable[[], Awaitable[Message]], send: Callable[[Message], Awaitable[None]]) -> None:
        if scope["type"] == "lifespan":
            await receive()  # lifespan.startup
            await send({"type": "lifespan.startup.complete"})
            await receive()  # lifespan.shutdown
            await send({"type": "lifespan.shutdown.complete"})
            return
        found = prepared.get(scope["path"])
        if found is None:
            await send({"type": "http.response.start", "status": 404, "headers": [(b"content-length", b"0")]})
            await send({"type": "http.response.body", "body": b""})
            return
        headers, body, etag, kept = found
        if etag is not None and any(k == b"if-none-match" and v == etag for k, v in scope["headers"]):
            await send({"type": "http.response.start", "status": 304, "headers": kept})
            await send({"type": "http.response.body", "body": b""})
            return
        await send({"type": "http.response.start", "status": 200, "headers": headers})
        await send({"type": "http.response.body", "body": body})

    return app


def main() -> None:
    port, answers = int(sys.argv[1]), json.loads(Path(sys.argv[2]).read_text())
    app = replay_app(answers)
    uvicorn.run(app, host="127.0.0.1", port=port, timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S, **UVICORN_OPTIONS)


if __name__ == "__main__":
    main()
