"""The volume belief's arithmetic: inverse-variance fusion, interval widths, uncertainties in quadrature."""

from __future__ import annotations

import math

import pytest

from labpour.orchestrator.belief import Belief, add_sd, fuse, sd_of_interval


def test_fusion_weighs_by_inverse_variance() -> None:
    fused = fuse(Belief(100.0, 10.0), 130.0, 20.0)
    # weights 1/100 and 1/400: the camera gets a fifth
    assert fused.camera_weight == pytest.approx(0.2)
    assert fused.belief.volume_ml == pytest.approx(106.0)
    assert fused.belief.sd_ml == pytest.approx(math.sqrt(1 / (1 / 100 + 1 / 400)))
    assert fused.belief.sd_ml < 10.0
    assert fused.disagreement_sigma == pytest.approx(30.0 / math.hypot(10.0, 20.0))


def test_an_exactly_known_volume_ignores_the_camera_but_reports_the_disagreement() -> None:
    fused = fuse(Belief(0.0, 0.0), 25.0, 5.0)
    assert fused.belief == Belief(0.0, 0.0) and fused.camera_weight == 0.0
    assert fused.disagreement_sigma == pytest.approx(5.0)
    assert fuse(Belief(0.0, 0.0), 0.0, 0.0).disagreement_sigma == 0.0  # two exact, equal readings agree


def test_interval_width_gives_the_normal_sd() -> None:
    assert sd_of_interval(-1.6449, 1.6449, 0.9) == pytest.approx(1.0, abs=1e-4)
    assert sd_of_interval(10.0, 10.0, 0.9) == 0.0
    assert add_sd(3.0, 4.0) == pytest.approx(5.0)
