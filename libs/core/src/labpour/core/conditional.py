"""Conditional GETs (RFC 9110 §8.8.3, §13.1.2): an entity tag per representation, 304 on a match.

A poller that sends back the ``ETag`` it got as ``If-None-Match`` gets ``304 Not Modified`` with no
body while the representation is unchanged. The tag is a digest of the exact bytes served, so two
equal bodies have the same tag, also across restarts of the service.
"""

from __future__ import annotations

import hashlib

from fastapi import Response

IF_NONE_MATCH = "If-None-Match"
# Caches may keep the body but must ask again before using it: a run or a robot changes any time.
REVALIDATE = "no-cache"


def etag_of(body: bytes) -> str:
    """A strong entity tag of ``body`` (quoted, as the header carries it)."""
    return '"' + hashlib.blake2b(body, digest_size=12).hexdigest() + '"'


def none_match(if_none_match: str | None, etag: str) -> bool:
    """True when ``If-None-Match`` names ``etag`` (weak comparison, as the RFC asks for this header)
    or is ``*``: the client's copy is current."""
    if not if_none_match:
        return False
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
