"""Run a service app with uvicorn on the host and port from its settings."""

from __future__ import annotations

import gc
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

import uvicorn
from fastapi import FastAPI

from labpour.core.settings import ServiceSettings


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
    uvicorn.run(app, host=settings.host, port=settings.port, log_config=None, access_log=False, timeout_graceful_shutdown=5)
