"""The dosing rule: what each pour of an add-liquid module aims at, from what the balance weighed."""

from __future__ import annotations

import pytest

from labpour.orchestrator.dosing import DosingRule


def test_the_first_pour_aims_below_the_target_unless_there_are_no_top_ups() -> None:
    assert DosingRule().first_aim(50.0)[0] == pytest.approx(40.0)
    assert DosingRule(top_ups=0).first_aim(50.0)[0] == 50.0


def test_a_top_up_pours_what_is_missing_scaled_by_what_the_top_up_before_delivered() -> None:
    rule = DosingRule()
    # The first top-up: the first pour's share says nothing of small pours.
    assert rule.top_up_aim(50.0, 1, 41.0, 41.0, 40.0)[0] == pytest.approx(9.0)
    # The top-up before delivered 6 of 9 planned: the next aims at 3 / (2/3).
    assert rule.top_up_aim(50.0, 2, 47.0, 6.0, 9.0)[0] == pytest.approx(4.5)
    # Never below what is missing, never above what the least assumed share gives.
    assert rule.top_up_aim(50.0, 2, 47.0, 12.0, 9.0)[0] == pytest.approx(3.0)
    assert rule.top_up_aim(50.0, 2, 47.0, 0.0, 9.0)[0] == pytest.approx(6.0)


def test_no_top_up_within_the_tolerance_past_the_target_or_beyond_the_allowed_number() -> None:
    rule = DosingRule(top_ups=2, tolerance_ml=1.0)
    aim, why = rule.top_up_aim(50.0, 1, 49.2, 49.2, 40.0)
    assert aim is None and "49.2 of 50" in why
    assert rule.top_up_aim(50.0, 1, 53.0, 53.0, 40.0)[0] is None  # overshot: nothing to take back
    aim, why = rule.top_up_aim(50.0, 3, 45.0, 2.0, 4.0)
    assert aim is None and "limited to 2" in why
