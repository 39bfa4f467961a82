"""Test tiers for the whole repository: every test under the paths below gets its tier's marker.

- ``e2e``: the live stack, every service as its own process (tests/e2e, the launcher's own tests);
- ``sim``: a simulation runs in the test: the PyBullet twin (every gateway test), the SPH engine, the Mitsuba
  renderer (the level reader's and the renderer's tests).

``pytest -m "not e2e and not sim"`` (``make test-fast``) is the fast tier. The tier follows from where a test
lives, so a new test file in one of these places is marked without a decorator; a file elsewhere that starts
a simulation goes into ``TIERS["sim"]`` here, and a single test that starts one in a file that otherwise does not
carries ``@pytest.mark.sim`` itself (the orchestrator's schemathesis run and its gateway contract test, the
service kit's gateway, the trainers' tests on level renders).
"""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent

TIERS: dict[str, tuple[str, ...]] = {
    "e2e": ("tests/e2e", "tests/test_stack.py"),
    "sim": (
        "tests/gateway",
        "services/pour-planner/tests/test_simulated_pour.py",
        "tests/planner/test_sweep_cli.py",
        "tests/vision/test_render.py",
        "tests/vision/test_level.py",
    ),
}


def tier_of(path: Path) -> str | None:
    try:
        relative = path.resolve().relative_to(ROOT).as_posix()
    except ValueError:
        return None
    for tier, prefixes in TIERS.items():
        if any(relative == prefix or relative.startswith(prefix + "/") for prefix in prefixes):
            return tier
    return None


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        tier = tier_of(item.path)
        if tier is not None:
            item.add_marker(tier)
