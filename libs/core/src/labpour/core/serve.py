"""Run a service app with uvicorn on the host and port from its settings."""

from __future__ import annotations

import gc
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

import uvicorn
from fastapi import FastAPI

from labpour.core.settings import ServiceSettings

# How every service runs on uvicorn (also the tests' servers and the benchmarks' bare floor). The kit logs each
# request itself. No proxy sits in front of a service, so X-Forwarded-* headers are not a client's address, and
# a reply does not name the server software; both cost time on every request.
UVICORN_OPTIONS: dict[str, Any] = {"log_config": None, "access_log": False, "proxy_headers": False, "server_header": False}
GRACEFUL_SHUTDOWN_S = 5


def freeze_after_startup(app: FastAPI) -> None:
    """Once the app's lifespan has started, move every object alive then out of the cyclic collector's reach.

    What start-up builds (the framework, the models, the stores) lives as long as the process, yet each full
    collection would walk all of it with the event loop stopped: the tail of a busy route's latency (measured in
    bench/results/orchestrator-get-run*.md). Frozen objects are still freed by reference counting;
    only cycles among them are left uncollected. For a serving process only: tests build many apps in one process.
    """
    started = app.router.lifespan_context

    @asynccontextmanager
    async def lifespan(served: FastAPI) -> AsyncIterator[Any]:
        async with started(served) as state:
            gc.collect()
            gc.freeze()
            yield state

    app.router.lifespan_context = lifespan


def serve(factory: Callable[[], FastAPI], settings: ServiceSettings) -> None:
    app = factory()
    freeze_after_startup(app)
    uvicorn.run(app, host=settings.host, port=settings.port, timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S, **UVICORN_OPTIONS)
