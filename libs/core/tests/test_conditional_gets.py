"""The kit's conditional-GET fast path, through a small app whose route serves views it caches."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import pytest
from fastapi import APIRouter, Depends, FastAPI, Header, Request, Response
from fastapi.testclient import TestClient

from labpour.core.app import create_app
from labpour.core.conditional import IF_NONE_MATCH, CurrentETag, add_conditional_get, conditional_json, etag_of
from labpour.core.problems import PROBLEM_MEDIA_TYPE, ProblemError
from labpour.core.settings import ServiceSettings

TOKEN = "s3cret"


class Shelf:
    """What the test app serves: an item's body and tag, and how often the route itself answered."""

    def __init__(self) -> None:
        self.bodies: dict[str, bytes] = {}
        self.route_calls = 0

    def put(self, name: str, text: str) -> str:
        self.bodies[name] = f'{{"name":"{name}","text":"{text}"}}'.encode()
        return etag_of(self.bodies[name])

    def current_etag(self, name: str) -> str | None:
        body = self.bodies.get(name)
        return etag_of(body) if body is not None else None


def make_app(tmp_path: Path, tokens: list[str] | None = None, lookup: CurrentETag | None = None) -> tuple[FastAPI, Shelf]:
    shelf = Shelf()
    router = APIRouter()

    @router.get("/items/{name}")
    def get_item(name: str, if_none_match: Annotated[str | None, Header(alias=IF_NONE_MATCH)] = None) -> Response:
        shelf.route_calls += 1
        body = shelf.bodies.get(name)
        if body is None:
            raise ProblemError(404, f"No item {name}", field="path.name")
        return conditional_json(body, etag_of(body), if_none_match)

    settings = ServiceSettings(state_dir=tmp_path, auth_tokens=tokens or [])
    app = create_app(name="kit-test", version="9.9", settings=settings, routers=[router])
    add_conditional_get(app, "/items/{name}", lookup or shelf.current_etag)
    return app, shelf


def test_a_current_tag_gets_304_before_the_route_with_the_routes_headers(tmp_path):
    app, shelf = make_app(tmp_path)
    with TestClient(app) as client:
        tag = shelf.put("flask", "a")
        # Left to the route (If-Modified-Since is one of the headers the fast path does not take): its 304.
        by_route = client.get("/items/flask", headers={IF_NONE_MATCH: tag, "If-Modified-Since": "x"})
        assert by_route.status_code == 304 and shelf.route_calls == 1
        fast = client.get("/items/flask", headers={IF_NONE_MATCH: tag})
        assert fast.status_code == 304 and fast.content == b"" and shelf.route_calls == 1
        assert set(fast.headers) == set(by_route.headers)
        assert fast.headers["etag"] == by_route.headers["etag"] == tag and fast.headers["cache-control"] == "no-cache"
        assert len(fast.headers["x-request-id"]) == 32
        assert client.get("/items/flask", headers={IF_NONE_MATCH: tag, "X-Request-ID": "poll-7"}).headers["x-request-id"] == (
            "poll-7"
        )
        metrics = client.get("/metrics").text
        assert 'labpour_http_requests_total{method="GET",route="/items/{name}",status="304"} 3.0' in metrics


@pytest.mark.parametrize("form", ["{tag}", "W/{tag}", '"other", {tag}', '"a",W/{tag} , "b"', "*", " * "])
def test_weak_comparison_star_and_lists_match(tmp_path, form):
    app, shelf = make_app(tmp_path)
    with TestClient(app) as client:
        tag = shelf.put("flask", "a")
        reply = client.get("/items/flask", headers={IF_NONE_MATCH: form.format(tag=tag)})
        assert reply.status_code == 304 and reply.headers["etag"] == tag and shelf.route_calls == 0


def test_a_changed_item_falls_through_to_a_200_with_its_new_tag(tmp_path):
    app, shelf = make_app(tmp_path)
    with TestClient(app) as client:
        old = shelf.put("flask", "a")
        assert client.get("/items/flask", headers={IF_NONE_MATCH: old}).status_code == 304
        new = shelf.put("flask", "b")
        changed = client.get("/items/flask", headers={IF_NONE_MATCH: old})
        assert changed.status_code == 200 and changed.json()["text"] == "b" and changed.headers["etag"] == new != old
        assert client.get("/items/flask", headers={IF_NONE_MATCH: new}).status_code == 304
        assert client.get("/items/flask", headers={IF_NONE_MATCH: '"nope"'}).status_code == 200


def test_what_it_does_not_handle_goes_to_the_route_unchanged(tmp_path):
    app, shelf = make_app(tmp_path)
    with TestClient(app) as client:
        tag = shelf.put("flask", "a")
        for path, headers in (
            ("/items/flask", {}),
            ("/items/flask?x=1", {IF_NONE_MATCH: tag}),
            ("/items/flask", {IF_NONE_MATCH: tag, "If-Match": tag}),
            ("/items/flask", {IF_NONE_MATCH: tag, "Range": "bytes=0-1"}),
            ("/items/flask", {IF_NONE_MATCH: tag, "Content-Length": "0"}),
        ):
            calls = shelf.route_calls
            client.get(path, headers=headers)
            assert shelf.route_calls == calls + 1, (path, headers)
        # A path the route's pattern does not match: the router's answer (a redirect to /items/flask).
        assert client.get("/items/flask/", headers={IF_NONE_MATCH: tag}, follow_redirects=False).status_code == 307
        # An unknown item: the lookup knows no tag, the route answers its 404 problem.
        missing = client.get("/items/nothing", headers={IF_NONE_MATCH: "*"})
        assert missing.status_code == 404 and missing.headers["content-type"].startswith(PROBLEM_MEDIA_TYPE)
        assert missing.json()["errors"][0]["field"] == "path.name"


def test_a_lookup_that_fails_leaves_the_request_to_the_route(tmp_path):
    def broken(name: str) -> str | None:
        raise RuntimeError("cache gone")

    app, shelf = make_app(tmp_path, lookup=broken)
    with TestClient(app) as client:
        tag = shelf.put("flask", "a")
        assert client.get("/items/flask", headers={IF_NONE_MATCH: tag}).status_code == 304 and shelf.route_calls == 1


def test_reads_pass_the_kits_auth_on_the_fast_path_as_on_the_route(tmp_path):
    app, shelf = make_app(tmp_path, tokens=[TOKEN])
    with TestClient(app) as client:
        tag = shelf.put("flask", "a")
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": f"Bearer {TOKEN}"}):
            by_route = client.get("/items/flask", headers={IF_NONE_MATCH: tag, "If-Modified-Since": "x", **headers})
            fast = client.get("/items/flask", headers={IF_NONE_MATCH: tag, **headers})
            assert fast.status_code == by_route.status_code == 304, headers


def test_only_a_route_whose_checks_it_applies_can_be_registered(tmp_path):
    def reader_token(request: Request) -> None:
        if request.headers.get("Authorization") != f"Bearer {TOKEN}":
            raise ProblemError(401, "A reader's token is required", field="header.Authorization")

    router = APIRouter()

    @router.get("/items/static")
    def static() -> dict[str, str]:
        return {}

    @router.get("/items/{name}")
    def item(name: str) -> dict[str, str]:
        return {}

    @router.get("/guarded/{name}", dependencies=[Depends(reader_token)])
    def guarded(name: str) -> dict[str, str]:
        return {}

    @router.get("/needs/{name}")
    def needs(name: str, version: int) -> dict[str, str]:
        return {}

    @router.get("/pairs/{a}/{b}")
    def pairs(a: str, b: str) -> dict[str, str]:
        return {}

    app = create_app(name="kit-test", version="9.9", settings=ServiceSettings(state_dir=tmp_path), routers=[router])
    for path, reason in (
        ("/guarded/{name}", "reader_token"),  # its own auth: a 401 must not become a 304
        ("/items/{name}", "/items/static"),  # a route before it takes one of its paths
        ("/needs/{name}", "version"),  # a required query parameter the route would 422 without
        ("/pairs/{a}/{b}", "one string path parameter"),
        ("/absent/{name}", "no GET"),
    ):
        with pytest.raises(ValueError, match=reason):
            add_conditional_get(app, path, lambda name: None)
    assert app.state.conditional_gets.routes == []
    with TestClient(app) as client:
        assert client.get("/guarded/x", headers={IF_NONE_MATCH: "*"}).status_code == 401
