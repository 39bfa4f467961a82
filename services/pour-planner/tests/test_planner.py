"""Selection and surface, on pools whose answer is known in closed form."""

import math

import numpy as np
import pytest

from labpour.planner.planner import SPILL_WEIGHT, PairModel, PlanningError
from labpour.planner.pool import PoolSlice
from labpour.planner.surface import Box, MonotoneSurface, StaticPour


def known_response(v, a, h):
    """A smooth, monotone stand-in for a pour: more volume, angle and hold pour more."""
    return v * (1 - np.exp(-np.clip((a - 15) / 30, 0, None) * (0.5 + h)))


def make_slice(n=120, seed=0, noise=0.0, gain=1.0):
    rng = np.random.default_rng(seed)
    v = rng.uniform(50, 500, n)
    a = rng.uniform(20, 90, n)
    h = rng.uniform(0.2, 1.8, n)
    recv = gain * known_response(v, a, h) + rng.normal(0, noise, n)
    spill = 0.02 * recv
    return PoolSlice(
        "Gibco_500mL", "Cell_Flask_160mL", v, a, h, np.full(n, 15.0), recv, spill, v - recv - spill, 0.2, list(range(n))
    )


def test_surface_is_monotone_in_every_input_and_fits():
    sl = make_slice(noise=1.0)
    x = sl.inputs
    box = Box(x.min(axis=0), x.max(axis=0))
    surf = MonotoneSurface(box, StaticPour("Gibco_500mL", 90), 500).fit(x, sl.received_ml)
    grid = np.stack(
        np.meshgrid(np.linspace(50, 500, 12), np.linspace(20, 90, 12), np.linspace(0.2, 1.8, 12), indexing="ij"), axis=-1
    )
    pred = surf(grid.reshape(-1, 3)).reshape(grid.shape[:3])
    for axis in range(3):
        assert (np.diff(pred, axis=axis) >= -1e-9).all()
    rmse = math.sqrt(np.mean((surf(x) - sl.received_ml) ** 2))
    assert rmse < 0.1 * sl.received_ml.std()


def test_received_volume_may_fall_when_the_stream_overshoots_and_plans_avoid_the_spill():
    # poured volume grows with every input, but beyond 50 deg the stream misses the receiver more and more
    rng = np.random.default_rng(4)
    n = 200
    v, a, h = rng.uniform(50, 500, n), rng.uniform(20, 90, n), rng.uniform(0.2, 1.8, n)
    poured = known_response(v, a, h)
    spill = poured * np.clip((a - 50) / 30, 0, 1)
    sl = PoolSlice(
        "Gibco_500mL", "Cell_Flask_160mL", v, a, h, np.full(n, 15.0), poured - spill, spill, v - poured, 0.2, list(range(n))
    )
    m = PairModel(sl)
    recv, sp = m.predict(400.0, np.array([45.0, 85.0]), np.array([1.0, 1.0]))
    assert recv[1] < recv[0]  # the steeper pour delivers less
    assert sp[1] > sp[0] and (recv + sp <= 400.0 + 1e-9).all()
    plan = m.plan_surface(400.0, 60.0, None)
    assert abs(plan.predicted_received_ml - 60.0) < 3.0
    assert plan.stop_angle_deg < 55.0 and plan.predicted_spill_ml < 5.0


def test_lookup_picks_the_least_cost_row():
    sl = make_slice(n=60, seed=3)
    m = PairModel(sl)
    start, target = 300.0, 40.0
    plan = m.plan_lookup(start, target, None)
    cost = np.abs(sl.start_ml - start) + np.abs(sl.received_ml - target) + SPILL_WEIGHT * sl.spilled_ml
    i = int(np.argmin(cost))
    assert plan.pool_row == i
    assert plan.cost_ml == pytest.approx(cost[i])
    assert plan.stop_angle_deg == sl.angle_deg[i] and plan.hold_s == sl.hold_s[i]
    # a spill limit removes the rows above it
    limit = float(np.sort(sl.spilled_ml)[5])
    limited = m.plan_lookup(start, target, limit)
    assert sl.spilled_ml[limited.pool_row] <= limit


def test_surface_plan_hits_a_reachable_target_and_reports_neighbours():
    m = PairModel(make_slice(n=150, seed=1, noise=0.5))
    plan = m.plan_surface(300.0, 150.0, None)
    assert abs(plan.predicted_received_ml - 150.0) < 2.0
    assert plan.neighbours == 8 and plan.std_ml > 0
    assert plan.received_low_ml <= plan.predicted_received_ml <= plan.received_high_ml
    assert 20 <= plan.stop_angle_deg <= 90 and 0.2 <= plan.hold_s <= 1.8
    # the true response at the chosen inputs lies inside the plan's own ±2σ interval (the surface generalises
    # as well as it says; over this pool the surface's RMSE against the truth is about 7 mL)
    truth = known_response(300.0, plan.stop_angle_deg, plan.hold_s)
    assert plan.received_low_ml <= truth <= plan.received_high_ml and plan.std_ml < 10.0


def test_out_of_range_requests_are_refused_not_extrapolated():
    m = PairModel(make_slice(gain=0.5))  # at most half of the start volume is ever delivered
    lo, hi = m.box.low[0], m.box.high[0]
    with pytest.raises(PlanningError) as err:
        m.plan_surface(hi + 10, 30, None)
    assert err.value.field == "body.start_volume_ml" and err.value.valid == [lo, hi]
    with pytest.raises(PlanningError) as err:
        m.plan_surface(100.0, 80.0, None)  # more than any simulated pour delivers from 100 mL
    assert err.value.field == "body.target_volume_ml"
    with pytest.raises(PlanningError) as err:
        m.plan_surface(300.0, 50.0, -1.0)
    assert err.value.field == "body.max_spill_ml"


def test_plan_near_the_edge_says_so():
    m = PairModel(make_slice())
    plan = m.plan_surface(float(m.box.low[0]) + 1.0, 10.0, None)
    assert plan.near_edge and any("edge" in w for w in plan.warnings)


def test_angle_edge_is_judged_against_the_angles_simulated_from_that_start_volume():
    # An onset-relative design: large start volumes were only simulated at small angles, small ones at large.
    rng = np.random.default_rng(5)
    n = 240
    v = rng.uniform(50, 500, n)
    onset = 22.0 * (1 - v / 520)
    a = np.clip(onset + rng.uniform(-1, 16, n), 0.5, None)
    h = rng.uniform(0.2, 4.0, n)
    poured = np.clip(v * 0.02 * (a - onset) * h, 0, None)
    sl = PoolSlice(
        "Gibco_500mL",
        "Cell_Flask_160mL",
        v,
        a,
        h,
        np.full(n, 15.0),
        0.95 * poured,
        0.05 * poured,
        v - poured,
        0.2,
        list(range(n)),
    )
    m = PairModel(sl)
    lo, hi = m.local_angle_range(480.0)
    assert lo < 3.0 and hi < 22.0 < float(m.box.high[1])  # far below the pool's largest angle
    inside = m._finish("surface", 480.0, 20.0, 0.5 * (lo + hi), 2.0, 20.0, 1.0, 0.3, 480.0, None)
    assert not any("stop angle" in w for w in inside.warnings)
    beyond = m._finish("surface", 480.0, 20.0, hi + 5.0, 2.0, 20.0, 1.0, 0.3, 480.0, None)
    assert beyond.near_edge and any("stop angle" in w for w in beyond.warnings)


def test_residual_correction_follows_a_sharp_onset_the_surface_cannot_and_fades_away_from_the_pool():
    # The flow rises within a few degrees past each start volume's onset, as the bottle's pours do.
    static = StaticPour("Gibco_500mL", 60)
    rng = np.random.default_rng(7)

    def pours(n):
        v = rng.uniform(100, 500, n)
        onset = static.onset_degs(v)
        a, h = onset + rng.uniform(-1, 16, n), rng.uniform(0.2, 4.0, n)
        poured = 40.0 * (1 - np.exp(-np.clip(a - onset, 0, None) / 2.0)) * h / 4.0
        return v, a, h, poured

    v, a, h, poured = pours(400)
    sl = PoolSlice(
        "Gibco_500mL",
        "Cell_Flask_160mL",
        v,
        a,
        h,
        np.full(len(v), 15.0),
        0.95 * poured,
        0.05 * poured,
        v - poured,
        0.2,
        list(range(len(v))),
    )
    m = PairModel(sl)
    tv, ta, th, tpoured = pours(200)
    x = np.column_stack([tv, ta, th])
    corrected = m.predict_rows(x)[0]
    surface_only = np.clip(m.poured(x), 0.0, tv) - np.clip(m.spill(x), 0.0, None)
    truth = 0.95 * tpoured
    rmse_corrected = math.sqrt(np.mean((corrected - truth) ** 2))
    rmse_surface = math.sqrt(np.mean((surface_only - truth) ** 2))
    assert rmse_corrected < 0.7 * rmse_surface
    # far from every simulated pour (45 degrees past the onset, where none was simulated) the correction is gone
    far = np.array([[300.0, float(static.onset_deg(300.0)) + 45.0, 2.0]])
    assert np.abs(m.correction(far)).max() < 1e-3


def test_the_planning_grid_predicts_what_the_rows_predict():
    # the grid factorises the correction's kernel by dimension; it must agree with the pour-by-pour evaluation
    m = PairModel(make_slice(n=150, seed=2, noise=0.5))
    angles, holds, recv, spill = m.planning_grid(320.0)
    by_rows = m.predict(320.0, angles, holds)
    assert np.allclose(recv, by_rows[0], atol=1e-9) and np.allclose(spill, by_rows[1], atol=1e-9)


def test_a_plan_is_evaluated_from_its_start_volume_to_the_last_bit_as_row_by_row():
    # the refinement evaluates a start volume's section and compares points a rounding apart: its numbers must be
    # the ones the row-by-row evaluation gives, or plans move (the grid only picks where the refinement starts, and
    # agrees with the rows to rounding: the test above)
    m = PairModel(make_slice(n=150, seed=2, noise=0.5))
    rng = np.random.default_rng(9)
    for start in (320.0, float(m.box.low[0]), float(m.box.high[0])):
        section = m.section(start)
        # a little beyond the box too: clipped ramps and the static pour's table ends
        for a, h in zip(rng.uniform(15, 95, 30), rng.uniform(0.1, 1.9, 30), strict=True):
            recv, spill = m.predict(start, np.array([a]), np.array([h]))
            assert section.at(float(a), float(h)) == (float(recv[0]), float(spill[0]))


def test_a_plans_estimate_is_within_its_bound_of_the_exact_evaluation():
    # the refinement lets the estimate decide every comparison its bound can: a bound it exceeds would move plans
    for m in (PairModel(make_slice(n=150, seed=2, noise=0.5)), PairModel(make_slice(n=80, seed=4, noise=2.0))):
        rng = np.random.default_rng(3)
        poured, spill = m.estimate_error  # through the clipping: the spill off by both, the received volume by three
        spilled_bound, received_bound = poured + spill, 2 * poured + spill
        for start in (*rng.uniform(float(m.box.low[0]), float(m.box.high[0]), 5), float(m.box.high[0])):
            section = m.section(float(start))
            lo, hi = m.box.low, m.box.high
            for a, h in zip(rng.uniform(lo[1] - 2, hi[1] + 2, 200), rng.uniform(lo[2] - 0.1, hi[2] + 0.1, 200), strict=True):
                (recv, spill), (recv_exact, spill_exact) = section.estimate(float(a), float(h)), section.at(float(a), float(h))
                assert abs(recv - recv_exact) <= received_bound and abs(spill - spill_exact) <= spilled_bound


def test_a_pair_fits_without_hinges_and_predicts_without_the_correction_where_asked():
    sl = make_slice(n=150, seed=2, noise=0.5)
    plain = PairModel(sl, hinges=False)
    assert plain.poured.excess_knots.size == 0 and plain.spill.excess_knots.size == 0
    assert plain.poured.angle_terms() <= PairModel(sl).poured.angle_terms()
    x = sl.inputs
    received, spilled = plain.predict_rows(x, correction=False)
    # the surfaces alone, through the same clipping: what leaves the container is the poured surface's
    assert np.allclose(received + spilled, np.clip(plain.poured(x), 0.0, sl.start_ml), atol=1e-9)
    corrected, _ = plain.predict_rows(x)
    assert not np.allclose(received, corrected)
    assert np.sqrt(np.mean((corrected - sl.received_ml) ** 2)) < np.sqrt(np.mean((received - sl.received_ml) ** 2))
