"""The twin's pour model against the planner's SPH pool, and the landing rule of its pour placement."""

from __future__ import annotations

from dataclasses import fields
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from labpour.core.containers import get_container
from labpour.gateway.calibrate_pour import (
    load_pool,
    replay,
    replay_all,
    rmse,
    scene_of,
    simulated_rim_drop_m,
    trend_per_100ml,
)
from labpour.gateway.pour import PourParameters, calibration

from .conftest import pour_plan, run
from .test_http_api import _prepare_pour

POOL = Path(__file__).resolve().parents[2] / "services/pour-planner/src/labpour/planner/data/pool"
POURERS = ("Cell_Flask_160mL", "Gibco_500mL")
# Upper bounds on the RMSE (mL) of the calibrated model over all shipped pool rows, poured / received.
# Measured with `python -m labpour.gateway.calibrate_pour` on the 913-row pool (sha256/16 f0ed6171b324e194; the
# bottle's pours seeded at the catalogue's level), fitted / held-out rows: flask 1.25 / 1.28 and 1.76 / 2.11 mL,
# bottle 6.16 / 6.02 and 7.09 / 7.47 mL (docs/gateway.md "Pour model"); the bounds leave room for the rows a
# growing pool adds.
RMSE_BOUNDS_ML = {"Cell_Flask_160mL": (1.7, 2.7), "Gibco_500mL": (7.0, 8.0)}
# Bound on the held-out received error's slope against the start volume (mL per 100 mL of start). Measured:
# flask −3.0, bottle −1.54; on the count-seeded pool the plain weir (no fill exponent) had −3.7 and −5.1.
TREND_BOUND_ML_PER_100ML = 4.0


@pytest.mark.parametrize("container", POURERS)
def test_replayed_scene_is_the_planners_receiver_rule(container: str) -> None:
    """The calibration replays each pour in the simulated scene: the same landing offset and rim height."""
    from labpour.planner.sim.scene import PourSpec, layout
    from labpour.planner.sim.sweep import DESIGNS

    design = DESIGNS[container]
    assert design.landing_offset_m == get_container(container).pour_landing_offset_m
    spec = PourSpec(
        container,
        "Cell_Flask_160mL",
        100.0,
        design.angular_speed_deg_s,
        20.0,
        1.0,
        particle_radius_m=design.particle_radius_m,
        max_angle_deg=design.stop_angle_deg.high,
        landing_offset_m=design.landing_offset_m,
    )
    lay = layout(spec)
    drop = simulated_rim_drop_m(
        container, "Cell_Flask_160mL", design.particle_radius_m, design.stop_angle_deg.high, design.landing_offset_m
    )
    assert drop == pytest.approx(lay.exit_world[2] - lay.receiver_rim_z, abs=1e-9)
    opening_x = lay.receiver_translation[0] + get_container("Cell_Flask_160mL").opening.centre[0]
    assert opening_x - lay.exit_world[0] == pytest.approx(design.landing_offset_m, abs=1e-12)


@cache
def replayed_pool(container: str) -> tuple[list, np.ndarray, np.ndarray]:
    """The container's pool rows, their simulated [left, received] mL and the calibrated model's replay of
    them (each replay takes seconds, and two tests read it)."""
    pool = load_pool(POOL)
    rows = [p for p in pool.pours if p.container == container]
    sim = np.array([[p.left_ml, p.received_ml] for p in rows])
    return rows, sim, replay_all(pool, rows, PourParameters.nominal(container))


@pytest.mark.parametrize("container", POURERS)
def test_calibrated_model_reproduces_the_pool_and_beats_the_uncalibrated_one(container: str) -> None:
    pool = load_pool(POOL)
    rows, sim, calibrated = replayed_pool(container)
    assert rows
    uncalibrated = replay_all(pool, rows, PourParameters())
    poured_bound, received_bound = RMSE_BOUNDS_ML[container]
    assert rmse(calibrated[:, 0], sim[:, 0]) <= poured_bound
    assert rmse(calibrated[:, 1], sim[:, 1]) <= received_bound
    assert rmse(calibrated[:, 0], sim[:, 0]) < 0.5 * rmse(uncalibrated[:, 0], sim[:, 0])
    assert rmse(calibrated[:, 1], sim[:, 1]) < 0.5 * rmse(uncalibrated[:, 1], sim[:, 1])


@pytest.mark.parametrize("container", POURERS)
def test_calibrated_error_hardly_depends_on_how_full_the_container_starts(container: str) -> None:
    """A model right on average but wrong with the fill (too little from a full bottle, too much from a nearly
    empty one) biases every pour of a workflow that empties a bottle; the held-out rows bound that slope."""
    rows, sim, calibrated = replayed_pool(container)
    held_out = np.array([p.held_out for p in rows])
    start = np.array([p.start_volume_ml for p in rows])[held_out]
    assert abs(trend_per_100ml(start, calibrated[held_out, 1] - sim[held_out, 1])) <= TREND_BOUND_ML_PER_100ML


def test_calibration_file_records_its_pool_and_rows() -> None:
    data = calibration()
    assert len(data["pool_csv_sha256_16"]) == 16
    names = {f.name for f in fields(PourParameters)}
    for container in POURERS:
        entry = data["containers"][container]
        assert entry["rows_fitted"] == len(entry["fitted_rows"]) > 0 and entry["rows_held_out"] > 0
        assert set(entry["parameters"]) <= names
        assert PourParameters.nominal(container) != PourParameters()  # the fitted values are used
        # the scene it was fitted in is the pool's: same receiver, landing offset and rim height
        pool = load_pool(POOL)
        sample = next(p for p in pool.pours if p.container == container)
        drop, offset = scene_of(pool, sample)
        assert entry["scene"]["receiver"] == sample.receiver
        assert entry["scene"]["rim_drop_m"] == pytest.approx(drop, abs=1e-6)
        assert entry["scene"]["landing_offset_m"] == pytest.approx(offset, abs=1e-9)


def test_per_pour_randomisation_is_drawn_around_the_calibrated_values() -> None:
    nominal = PourParameters.nominal("Gibco_500mL")
    rng = np.random.default_rng(3)
    draws = [PourParameters.randomised(rng, "Gibco_500mL") for _ in range(400)]
    cd = np.array([d.discharge_coefficient for d in draws]) / nominal.discharge_coefficient
    throw = np.array([d.throw_speed_factor for d in draws]) / nominal.throw_speed_factor
    assert cd.min() >= 0.8 and cd.max() <= 1.2 and cd.std() > 0.05
    assert throw.min() >= 0.8 and throw.max() <= 1.2
    assert PourParameters.nominal("Duran_250mL") == PourParameters()  # not calibrated: the defaults


def test_pour_starts_follow_the_landing_rule(client: TestClient) -> None:
    """GET /cell's pour start puts the exit point the landing offset short of the receiver's opening centre
    (along the pour direction, horizontal and perpendicular to the rotation axis), as high above it as the
    rim lay below the exit point in the simulations the twin's pour model was calibrated against."""
    cell = client.get("/cell").json()
    model = client.app.state.gateway.backend.cell  # type: ignore[attr-defined]
    opening = model.opening_at("Cell_Flask_160mL", "flask_holder")
    for container in POURERS:
        start = cell["pour_start"][container]["flask_holder"]
        exit_point, axis = np.array(start["exit_point"]), np.array(start["rotation_axis"])
        towards_opening = opening - exit_point
        scene = calibration()["containers"][container]["scene"]
        assert towards_opening[2] == pytest.approx(-scene["rim_drop_m"], abs=1e-6)
        horizontal = towards_opening[:2]
        assert np.linalg.norm(horizontal) == pytest.approx(get_container(container).pour_landing_offset_m, abs=1e-6)
        assert abs(float(horizontal @ axis[:2])) < 1e-6  # along the pour direction, not the axis
        pour_direction = np.cross(axis, [0.0, 0.0, 1.0])[:2]
        assert float(horizontal @ pour_direction) > 0  # the opening lies beyond the exit point


def test_a_bottle_tilted_past_90_degrees_pours_into_the_flask_not_behind_the_lip(client: TestClient) -> None:
    """The stream leaves towards where the opening points: tilted past 90° (start 75.5° + 25°) the bottle's
    stream still lands in the flask placed by the landing rule, so most of what leaves is received."""
    _prepare_pour(client)
    plan = pour_plan(client.get("/cell").json(), stop_deg=25.0, speed_deg_s=15.0, hold_s=0.5)
    ex = run(client, {"kind": "pour", "plan": plan, "source": "media_bottle", "receiver": "flask_1"})
    assert ex["status"] == "succeeded", ex["error"]
    assert ex["result"]["max_tilt_deg"] > 95.0
    # The pool's bottle pours near 25° from about 385 mL received 40 mL and spilled 26 mL (thrown backwards,
    # nearly all of it would spill).
    assert ex["poured_ml"] > 10.0 and ex["poured_ml"] > ex["spilled_ml"]


def test_rows_replayed_in_processes_match_the_sequential_replay() -> None:
    from concurrent.futures import ProcessPoolExecutor

    pool = load_pool(POOL)
    rows = [p for p in pool.pours if p.container == "Gibco_500mL"][:12]
    params = PourParameters.nominal("Gibco_500mL")
    with ProcessPoolExecutor(2) as executor:
        parallel = replay_all(pool, rows, params, executor)
    assert np.array_equal(parallel, replay_all(pool, rows, params))


@pytest.mark.parametrize("container", POURERS)
def test_pours_replayed_together_match_each_pour_stepped_alone(container: str) -> None:
    """The pool is replayed all pours at once; each must come out as the twin's own step loop pours it alone:
    the shortest pour and the fullest and the emptiest start (pours of different lengths, flowing hard and barely),
    with and without the calibration."""
    pool = load_pool(POOL)
    rows = [p for p in pool.pours if p.container == container]
    by_length = sorted(rows, key=lambda p: 2 * p.stop_angle_deg / p.angular_speed_deg_s + p.hold_s)
    by_start = sorted(rows, key=lambda p: p.start_volume_ml)
    picked = list({p.row: p for p in (by_length[0], by_start[0], by_start[-1])}.values())
    for params in (PourParameters.nominal(container), PourParameters()):
        alone = np.array([[r.left_ml, r.received_ml] for r in (replay(p, params, *scene_of(pool, p)) for p in picked)])
        together = replay_all(pool, picked, params)
        assert together[:, 0].max() > 1.0  # they pour
        np.testing.assert_allclose(together, alone, rtol=1e-9, atol=1e-9)


def test_containers_not_refitted_keep_their_calibration_evaluated_on_the_new_pool() -> None:
    from dataclasses import replace

    from labpour.gateway.calibrate_pour import calibrate

    pool = load_pool(POOL)
    small = replace(pool, pours=[p for p in pool.pours if p.container == "Cell_Flask_160mL"][:16])
    fits = calibrate(small, refit=set())
    fit = fits["Cell_Flask_160mL"]
    assert fit["fit"]["carried_over"] and fit["params"] == PourParameters.nominal("Cell_Flask_160mL")
    assert fit["after"]["fitted"]["rows"] + fit["after"]["held_out"]["rows"] == 16
    assert fit["fitted_rows"] == [p.row for p in small.pours if not p.held_out]


def test_nothing_flows_below_the_onset_head_and_the_weir_sees_the_rest() -> None:
    import math
    from dataclasses import replace

    from labpour.gateway.pour import PourModel

    base = PourParameters.nominal("Gibco_500mL")
    plain = PourModel("Gibco_500mL", replace(base, onset_head_m=0.0))
    held = PourModel("Gibco_500mL", replace(base, onset_head_m=0.003))
    tilt = plain.container.pour_start_tilt_rad + math.radians(10.0)
    retained = plain.retained_ml(tilt)
    excesses = np.linspace(0.1, 200.0, 4000)
    heads = np.array([plain.head_m(e, tilt) for e in excesses])
    low, high = excesses[np.argmin(abs(heads - 0.001))], excesses[np.argmin(abs(heads - 0.006))]

    def out(model: PourModel, excess: float) -> float:
        return model.step(retained + excess, tilt, 0.002, np.zeros(3), np.array([1.0, 0, 0]), None, 0.0).out_ml

    assert out(plain, low) > 0.0 and out(held, low) == 0.0  # 1 mm over the lip: held back
    # 6 mm over the lip: the weir sees 3 mm, (3/6)^1.5 of the plain flow
    assert out(held, high) == pytest.approx(out(plain, high) * (3 / 6) ** 1.5, rel=0.02)
