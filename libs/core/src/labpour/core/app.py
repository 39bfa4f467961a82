"""The app factory every LabPour service is built with.

``create_app`` gives each service the same shape: lifespan start-up/shut-down, ``/health``
(liveness, touches nothing), ``/ready`` (the service's own dependency checks; 503 with the
reasons), ``/metrics`` (Prometheus text), problem+json errors, request ids and JSON logs,
bearer auth on mutating routes, ``Idempotency-Key`` replay and a request body limit; and, for the
routes a service registers with ``labpour.core.conditional.add_conditional_get``, 304s answered
before anything else in the app (:class:`KitApp`).
"""

from __future__ import annotations

import inspect
import logging
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from contextlib import AbstractAsyncContextManager, asynccontextmanager
from typing import Any

from fastapi import APIRouter, Depends, FastAPI, Request, Response
from fastapi.responses import JSONResponse
from fastapi.telemetry import TelemetryConfig
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import BaseModel

from labpour.core.auth import require_token_for_mutations
from labpour.core.conditional import ConditionalGets
from labpour.core.idempotency import IdempotencyStore
from labpour.core.middleware import KitMiddleware, Receive, Scope, Send
from labpour.core.observability import ServiceMetrics, configure_logging
from labpour.core.problems import PROBLEM_MEDIA_TYPE, Problem, install_problem_handlers
from labpour.core.settings import ServiceSettings

# A readiness check returns None when ready, or a human-readable reason why not.
ReadinessCheck = Callable[[FastAPI], "str | Awaitable[str | None] | None"]
ServiceLifespan = Callable[[FastAPI], AbstractAsyncContextManager[None]]

log = logging.getLogger("labpour.app")

PROBLEM_DESCRIPTIONS: dict[int, str] = {
    400: "Malformed request: a body that is not UTF-8 or not JSON, or a required header missing or malformed",
    401: "Missing or invalid bearer token",
    404: "Not found: the body names the path or query parameter",
    409: "Conflict (e.g. Idempotency-Key reused with another body, or the resource's state forbids the action)",
    413: "Body too large",
    415: "Unsupported media type (e.g. a body or an image of a type the route does not take)",
    422: "Validation error naming the field",
    503: "A service or store this one depends on is unavailable",
}


def problem_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` for problem+json statuses a route answers besides the kit's (PROBLEM_RESPONSES)."""
    return {status: {"model": Problem, "description": PROBLEM_DESCRIPTIONS[status]} for status in statuses}


# Every route of a service's routers can answer these (body parsing, auth, idempotency, body limit, validation).
PROBLEM_RESPONSES = problem_responses(400, 401, 409, 413, 422)


def _problems_as_problem_json(app: FastAPI) -> None:
    """Document problem responses under application/problem+json (the media type they are sent with), with the
    Problem schema; FastAPI would list them under the route's media type (application/json, or text/event-stream
    for an SSE route)."""
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = generate()
        for operations in schema.get("paths", {}).values():
            for operation in operations.values():
                for response in operation.get("responses", {}).values():
                    content = response.get("content", {})
                    for media_type, body in list(content.items()):
                        if body.get("schema", {}).get("$ref", "").endswith("/Problem"):
                            content.pop(media_type)
                            content[PROBLEM_MEDIA_TYPE] = body
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


class Health(BaseModel):
    status: str
    service: str
    version: str


class Readiness(BaseModel):
    status: str
    service: str
    reasons: list[str] = []


class KitApp(FastAPI):
    """FastAPI whose registered conditional GETs (:class:`ConditionalGets`) are answered first.

    Starlette's and FastAPI's own layers around the middleware (the 500 page, the body limit) cost as much as
    such a 304 itself; what the fast path answers needs none of them (see :class:`ConditionalGets`)."""

    conditional_gets: ConditionalGets

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] == "GET" and await self.conditional_gets.answer(scope, send):
            return
        await super().__call__(scope, receive, send)


def create_app(
    *,
    name: str,
    version: str,
    settings: ServiceSettings,
    description: str = "",
    routers: Sequence[APIRouter] = (),
    lifespan: ServiceLifespan | None = None,
    readiness: Sequence[ReadinessCheck] = (),
    idempotency: bool = True,
) -> FastAPI:
    """Build a service app. ``app.state`` holds ``settings``, ``metrics``, ``idempotency`` and
    ``conditional_gets`` (the routes registered with ``add_conditional_get``)."""

    @asynccontextmanager
    async def kit_lifespan(app: FastAPI) -> AsyncIterator[None]:
        configure_logging(name, settings.log_level)
        if not settings.auth_tokens:
            log.warning("no auth_tokens configured: mutating endpoints are open (development mode)")
        if idempotency:
            app.state.idempotency = IdempotencyStore(
                settings.state_dir / f"{name}-idempotency.sqlite3", settings.idempotency_ttl_s
            )
        try:
            if lifespan is not None:
                async with lifespan(app):
                    log.info("started", extra={"host": settings.host, "port": settings.port, "version": version})
                    yield
            else:
                log.info("started", extra={"host": settings.host, "port": settings.port, "version": version})
                yield
        finally:
            if app.state.idempotency is not None:
                app.state.idempotency.close()
                app.state.idempotency = None
            log.info("stopped")

    # The kit's own metrics and logs serve; FastAPI's OpenTelemetry bridge, with no provider configured, still
    # looked the global providers up on every request.
    no_telemetry: TelemetryConfig = {"tracing": False, "metrics": False, "logs": False}
    app = KitApp(title=f"LabPour {name}", version=version, description=description, lifespan=kit_lifespan, telemetry=no_telemetry)
    app.state.settings = settings
    app.state.service_name = name
    app.state.metrics = ServiceMetrics(name)
    app.state.idempotency = None
    app.state.readiness = list(readiness)
    app.conditional_gets = app.state.conditional_gets = ConditionalGets(metrics=app.state.metrics, settings=settings)
    install_problem_handlers(app)

    @app.get("/health", tags=["kit"], response_model=Health, summary="Liveness: answers while the process serves")
    async def health() -> Health:
        return Health(status="ok", service=name, version=version)

    @app.get(
        "/ready",
        tags=["kit"],
        response_model=Readiness,
        summary="Readiness: the service's own dependencies",
        responses={503: {"model": Readiness, "description": "Not ready, with the reasons"}},
    )
    async def ready(request: Request) -> Response:
        reasons: list[str] = []
        for check in request.app.state.readiness:
            try:
                result = check(request.app)
                if inspect.isawaitable(result):
                    result = await result
            except Exception as exc:  # a failing check means not ready, never a 500
                result = f"{getattr(check, '__name__', 'check')} raised {type(exc).__name__}"
            if result:
                reasons.append(str(result))
        body = Readiness(status="not ready" if reasons else "ready", service=name, reasons=reasons)
        return JSONResponse(body.model_dump(), status_code=503 if reasons else 200)

    @app.get("/metrics", tags=["kit"], summary="Prometheus metrics", response_class=Response)
    async def metrics(request: Request) -> Response:
        return Response(generate_latest(request.app.state.metrics.registry), media_type=CONTENT_TYPE_LATEST)

    for router in routers:
        app.include_router(router, dependencies=[Depends(require_token_for_mutations)], responses=PROBLEM_RESPONSES)

    _problems_as_problem_json(app)
    app.add_middleware(
        KitMiddleware,
        metrics=app.state.metrics,
        max_body_bytes=settings.max_body_bytes,
        idempotency=lambda: app.state.idempotency,
    )
    return app
