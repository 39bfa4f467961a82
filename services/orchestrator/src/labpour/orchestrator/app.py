"""The orchestrator's HTTP app: the LIMS API over the run store and the step engine."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.middleware import Middleware
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from labpour.core.app import create_app as create_service_app
from labpour.core.conditional import add_conditional_get
from labpour.orchestrator import __version__
from labpour.orchestrator.api.routes import inventory as inventory_routes
from labpour.orchestrator.api.routes import runs as runs_routes
from labpour.orchestrator.api.routes import workflows as workflow_routes
from labpour.orchestrator.api.routes.runs import RunViewCache, RunViewFastPath, current_run_etag, run_view
from labpour.orchestrator.console import router as console_router
from labpour.orchestrator.engine import Engine
from labpour.orchestrator.settings import OrchestratorSettings
from labpour.orchestrator.steps import StepHandlers
from labpour.orchestrator.store import (
    Store,
    default_database_url,
)
from labpour.orchestrator.webhooks import WebhookSender

SERVICE_NAME = "orchestrator"
# ---- app -------------------------------------------------------------------------------------------------


def create_app(settings: OrchestratorSettings | None = None) -> FastAPI:
    settings = settings or OrchestratorSettings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        store = Store(settings.database_url or default_database_url(settings.state_dir))
        handlers = StepHandlers(store, settings)
        webhooks = WebhookSender(store, settings, run_view=run_view)
        engine = Engine(store, settings, handlers, on_finished=webhooks.enqueue)
        app.state.store, app.state.handlers, app.state.engine = store, handlers, engine
        app.state.run_views = RunViewCache(store, engine)
        if settings.engine:
            engine.start()
        webhooks.start()
        try:
            yield
        finally:
            await engine.stop()
            await webhooks.stop()
            await handlers.aclose()
            store.close()

    def store_ready(app: FastAPI) -> str | None:
        store: Store | None = getattr(app.state, "store", None)
        if store is None:
            return "run store not open"
        with store.read() as session:
            session.execute(select(1))
        return None

    app = create_service_app(
        name=SERVICE_NAME,
        version=__version__,
        settings=settings,
        routers=[runs_routes.router, inventory_routes.router, workflow_routes.router, console_router],
        lifespan=lifespan,
        readiness=[store_ready],
        description="Cell-culture workflows for the LIMS: durable runs on one robot.",
    )
    # Appended: the innermost of the app's middleware, inside the kit's.
    app.user_middleware.append(Middleware(RunViewFastPath, fastapi_app=app))
    # A poll whose tag is current: 304 from the kit's fast path, outside the kit's middleware.
    add_conditional_get(app, "/runs/{run_id}", current_run_etag(app))
    return app


__all__ = ["IntegrityError", "create_app"]
