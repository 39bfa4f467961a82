"""The routers: runs, inventory, workflows; and ``found_or_404``, how each of them answers a path naming nothing."""

from __future__ import annotations

from typing import TypeVar

from labpour.core.problems import ProblemError

T = TypeVar("T")


def found_or_404(value: T | None, detail: str, *, field: str) -> T:
    """``value`` as a lookup found it, or a 404 problem naming the path parameter ``field`` when it found nothing."""
    if value is None:
        raise ProblemError(404, detail, field=field)
    return value
