"""Conditional GETs (RFC 9110 §8.8.3, §13.1.2): an entity tag per representation, 304 on a match.

A poller that sends back the ``ETag`` it got as ``If-None-Match`` gets ``304 Not Modified`` with no
body while the representation is unchanged. The tag is a digest of the exact bytes served, so two
equal bodies have the same tag, also across restarts of the service.

A route's 304 costs what its 200 costs but the body: FastAPI's routing, the route's dependencies
and the kit's middleware are most of it. A service whose route already knows the current tag of a
resource without building it (a cache of encoded views) registers a lookup with
:func:`add_conditional_get`; :class:`ConditionalGets` then answers the matching conditional GETs
with 304 before any of that runs. Every request it does not answer goes on unchanged.
"""

from __future__ import annotations

import hashlib
import logging
import re
import time
from collections.abc import Callable
from dataclasses import dataclass

from fastapi import FastAPI, Response
from fastapi.routing import iter_route_contexts
from starlette.convertors import StringConvertor
from starlette.routing import Match

from labpour.core.auth import request_authorized, require_token_for_mutations
from labpour.core.middleware import Scope, Send, record_request, request_id_header, request_id_of
from labpour.core.observability import REQUEST_ID_HEADER, ServiceMetrics, request_id_var
from labpour.core.settings import ServiceSettings

IF_NONE_MATCH = "If-None-Match"
# Caches may keep the body but must ask again before using it: a run or a robot changes any time.
REVALIDATE = "no-cache"

log = logging.getLogger("labpour.http")


def etag_of(body: bytes) -> str:
    """A strong entity tag of ``body`` (quoted, as the header carries it)."""
    return '"' + hashlib.blake2b(body, digest_size=12).hexdigest() + '"'


def none_match(if_none_match: str | None, etag: str) -> bool:
    """True when ``If-None-Match`` names ``etag`` (weak comparison, as the RFC asks for this header)
    or is ``*``: the client's copy is current."""
    if not if_none_match:
        return False
    if if_none_match == etag:  # the usual poll: the one tag it was sent, as sent
        return True
    if if_none_match.strip() == "*":
        return True
    bare = etag.removeprefix("W/")
    return any(tag.strip().removeprefix("W/") == bare for tag in if_none_match.split(","))


def conditional_json(body: bytes, etag: str, if_none_match: str | None, status_code: int = 200) -> Response:
    """``body`` (JSON bytes) with its ``ETag``, or an empty 304 when the client already has it."""
    headers = {"ETag": etag, "Cache-Control": REVALIDATE}
    if none_match(if_none_match, etag):
        return Response(status_code=304, headers=headers)
    return Response(body, status_code=status_code, media_type="application/json", headers=headers)


NOT_MODIFIED_RESPONSE: dict[int | str, dict[str, str]] = {
    304: {"description": "Not Modified: the If-None-Match tag is the current ETag (no body)"},
}

# ---- the conditional-GET fast path ----------------------------------------------------------------------

CurrentETag = Callable[[str], "str | None"]
"""A service's lookup: given the route's one path parameter, the ``ETag`` its 200 would carry now, or None
when it does not know it without building the response (not cached, out of date, no such resource)."""

# Request headers the fast path leaves to the route: the other preconditions (RFC 9110 §13.2.2 evaluates
# them before If-None-Match), ranges, and a body.
_LEFT_TO_THE_ROUTE = frozenset(
    {b"if-match", b"if-unmodified-since", b"if-modified-since", b"if-range", b"range", b"content-length", b"transfer-encoding"}
)
# The dependencies a registered route may have: the ones the fast path applies itself.
_APPLIED_HERE = frozenset({require_token_for_mutations})
_REQUEST_ID = REQUEST_ID_HEADER.lower().encode()
_NO_CACHE = REVALIDATE.encode()


@dataclass(frozen=True)
class ConditionalRoute:
    template: str  # the route's path template: the metrics' route label, as for the route itself
    pattern: re.Pattern[str]  # the route's own path regex
    current_etag: CurrentETag


class ConditionalGets:
    """Answers ``GET`` with ``If-None-Match`` on a registered route with 304 when the service's lookup
    says the tag is current, before anything else in the app runs (:class:`labpour.core.app.KitApp`
    asks it first).

    It answers a request only when all of these hold, and leaves every other request to the app
    unchanged: method GET; no query string and no ``root_path``; one ``If-None-Match`` field and none
    of If-Match, If-Unmodified-Since, If-Modified-Since, If-Range, Range, Content-Length or
    Transfer-Encoding; the path matches a registered route's regex; the kit's auth policy
    (:func:`labpour.core.auth.request_authorized`) passes the request's ``Authorization``; the lookup
    knows the current tag and ``If-None-Match`` names it (:func:`none_match`: weak comparison, ``*``,
    lists). What it skips, and why that is safe:

    - the route's dependencies: registration accepts only a route whose dependencies are the kit's
      auth, which this applies itself with the same function, and the route itself ignores the
      headers and the query this leaves to it;
    - routing: the path is matched by the route's own regex, and registration refuses a route that
      a route before it could take the request from;
    - the kit's middleware: a GET it answers has no body (so no limit) and no idempotent replay (POST
      only); the request id is taken or made, echoed and set for the log line, and the request is
      counted, timed and logged under the route's template, by the kit's own functions
      (:mod:`labpour.core.middleware`);
    - Starlette's and FastAPI's outer layers (the 500 page, the body limit): it answers no error; a
      lookup that raises leaves the request to the app, and a send that raises (the client gone) reaches
      the server as it would through those layers, which re-raise it once a response has started.

    The 304 carries what the route's 304 carries: ``ETag``, ``Cache-Control: no-cache`` and
    ``X-Request-ID`` (the server adds ``Date``).
    """

    def __init__(self, *, metrics: ServiceMetrics, settings: ServiceSettings) -> None:
        self.routes: list[ConditionalRoute] = []  # add_conditional_get appends to it
        self.metrics = metrics
        self.settings = settings

    async def answer(self, scope: Scope, send: Send) -> bool:
        """Answer 304 and return True, or return False having sent nothing."""
        if not self.routes:
            return False
        started = time.perf_counter()
        if scope.get("query_string") or scope.get("root_path"):
            return False
        if_none_match = authorization = presented_id = None
        for key, value in scope["headers"]:
            name = key.lower()
            if name == b"if-none-match":
                if if_none_match is not None:
                    return False  # several fields: the route reads them as it reads them
                if_none_match = value.decode("latin-1")
            elif name == b"authorization":
                authorization = authorization or value.decode("latin-1")
            elif name == _REQUEST_ID:
                presented_id = presented_id or value.decode("latin-1")
            elif name in _LEFT_TO_THE_ROUTE:
                return False
        if if_none_match is None:
            return False
        path: str = scope["path"]
        for route in self.routes:
            match = route.pattern.match(path)
            if match is not None:
                break
        else:
            return False
        if not request_authorized("GET", authorization, self.settings.auth_tokens):
            return False
        try:
            etag = route.current_etag(match.group(1))
        except Exception:
            log.exception("conditional GET lookup failed; the route answers", extra={"path": path})
            return False
        if etag is None or not none_match(if_none_match, etag):
            return False
        request_id = request_id_of(presented_id)
        token = request_id_var.set(request_id)
        try:
            headers = [(b"etag", etag.encode("latin-1")), (b"cache-control", _NO_CACHE), request_id_header(request_id)]
            await send({"type": "http.response.start", "status": 304, "headers": headers})
            await send({"type": "http.response.body", "body": b""})
            record_request(self.metrics, route.template, "GET", path, 304, time.perf_counter() - started)
        finally:
            request_id_var.reset(token)
        return True


def _probe_scope(path: str) -> Scope:
    return {"type": "http", "method": "GET", "path": path, "root_path": "", "headers": []}


def add_conditional_get(app: FastAPI, path: str, current_etag: CurrentETag) -> None:
    """Let :class:`ConditionalGets` answer conditional GETs of the app's ``GET path`` route with 304
    whenever ``current_etag(<its path parameter>)`` names the tag the client sent.

    The route must be in the app (its router included), have one string path parameter, no required
    query, header or cookie parameter, and no dependency but the kit's auth; no route before it may
    take its requests (a static path its pattern matches, or a route that takes a probe of its
    path). ``current_etag`` runs on the event loop for every conditional GET of the route: it must
    answer from memory, and return a tag only while it is the one the route would send."""
    routes = list(iter_route_contexts(app.router.routes))
    index = next((i for i, r in enumerate(routes) if r.path == path and "GET" in (r.methods or ())), None)
    if index is None:
        raise ValueError(f"no GET {path} route in the app")
    route = routes[index]
    convertors = list(route.param_convertors.values())
    if len(convertors) != 1 or not isinstance(convertors[0], StringConvertor):
        raise ValueError(f"GET {path}: a conditional GET route has one string path parameter")
    dependant = route.dependant
    skipped = {d.call for d in dependant.dependencies} - _APPLIED_HERE
    if skipped:
        names = ", ".join(sorted(getattr(call, "__name__", repr(call)) for call in skipped))
        raise ValueError(f"GET {path} has dependencies the fast path would skip: {names}")
    required = [
        p.name
        for p in (*dependant.query_params, *dependant.header_params, *dependant.cookie_params)
        if p.field_info.is_required()
    ]
    if required:
        raise ValueError(f"GET {path} has required parameters the fast path would not check: {', '.join(required)}")
    pattern: re.Pattern[str] = route.path_regex
    probe = {"type": "http", "method": "GET", "path": re.sub(r"\{[^}]*\}", "probe", path), "root_path": "", "headers": []}
    for earlier in routes[:index]:
        if earlier.methods is not None and "GET" not in earlier.methods:
            continue  # the router goes on past a route whose method differs
        other = earlier.path or ""
        if "{" not in other and pattern.match(other):
            raise ValueError(f"GET {path} also matches {other}, a route before it")
        if earlier.matches(dict(probe))[0] == Match.FULL:
            raise ValueError(f"GET {path}: the route {other} before it takes its requests")
    conditional_gets: ConditionalGets = app.state.conditional_gets
    conditional_gets.routes.append(ConditionalRoute(path, pattern, current_etag))
