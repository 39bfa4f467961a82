"""The planner's answers to a fixed set of requests stay what they were when they were recorded (to 1e-9 on a
machine with the recording's floating-point paths, to 1e-3 on another).

The fixture (``tests/planner/data/plans.json``, written by ``python -m tests.planner.plan_fixture``) holds both
pairs, start volumes across the covered range, targets from 4 to 98 % of the start, both methods and the default,
spill limits, and requests refused with 422. A faster planner must give the same stop angle, hold and predictions.
"""

from __future__ import annotations

import json

import pytest

from tests.planner.plan_fixture import FIXTURE, floating_point_signature, plan_requests, recorded_answer

PINNED = json.loads(FIXTURE.read_text(encoding="utf-8"))
SAME_MACHINE_TOLERANCE = 1e-9
# On a CPU whose vectorised paths differ (AVX-512 or not, another numpy), the last bits of the kernel weights and
# sums differ, and the simplex carries them to its end point: two CPUs gave stop angles up to 2.2e-5° and predicted
# spills up to 2.1e-4 mL apart on 2 of the 273 plans, every other plan within 1e-9.
OTHER_MACHINE_TOLERANCE = 1e-3
TOLERANCE = SAME_MACHINE_TOLERANCE if PINNED.get("recorded_on") == floating_point_signature() else OTHER_MACHINE_TOLERANCE


def assert_same(got: object, want: object, where: str) -> None:
    if isinstance(want, float) or (isinstance(want, int) and not isinstance(want, bool) and isinstance(got, float)):
        assert isinstance(got, int | float), f"{where}: {got!r} is not a number"
        assert got == pytest.approx(want, abs=TOLERANCE, rel=0), f"{where}: {got!r} != {want!r}"
    elif isinstance(want, dict):
        assert isinstance(got, dict) and got.keys() == want.keys(), f"{where}: {got!r} != {want!r}"
        for k in want:
            assert_same(got[k], want[k], f"{where}.{k}")
    else:
        assert got == want, f"{where}: {got!r} != {want!r}"


def test_the_pinned_requests_are_todays_requests(client):
    # the requests come from the covered ranges; a grown pool moves them, and its plans are meant to change
    assert client.get("/pool").json()["pool_hash"] == PINNED["pool_hash"], (
        "the pool changed: rewrite the fixture with python -m tests.planner.plan_fixture"
    )
    assert plan_requests(client.get("/containers").json()) == [c["request"] for c in PINNED["cases"]]


@pytest.mark.parametrize(
    "case",
    PINNED["cases"],
    ids=[f"{i}-{c['request']['container']}-{c['request'].get('method', 'default')}" for i, c in enumerate(PINNED["cases"])],
)
def test_plan_is_the_pinned_plan(client, case):
    resp = client.post("/plan-pour", json=case["request"])
    assert_same(recorded_answer(resp), case["answer"], "answer")
