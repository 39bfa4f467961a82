"""The least pour error the twin allows: the planner's plans replayed in the twin's pour model.

    python -m bench.orchestrator.bench_pour_floor [--targets 30,50] [--starts 200,250,300,350,400,450,495]
                                                  [--draws 20] [--container Gibco_500mL]

For each target and start volume the planner (shipped pool, ``surface``) plans a pour; the twin's pour model
replays it in the pool's own scene (``labpour.gateway.calibrate_pour.replay``) once with the calibrated nominal
parameters and ``--draws`` times with the per-pour variations the twin draws for every real pour
(``PourParameters.randomised``). Nominal RMSE: what planning and the model's calibration leave. With the draws:
what an open-loop pour can reach in the twin even from a perfectly known start volume. Then, for one start and
target, how the spread falls with the hold (the stop angle set so the nominal model delivers the target),
including holds longer than the pool simulated. Last, the same with the balance under the flask holder: the
dose as the orchestrator pours it (``labpour.orchestrator.dosing`` at its default settings: a first pour below
the target, weighed top-ups), each pour with its own draw of the variations. No network, no services; a few
minutes. Written, with date, commit, machine and the arguments, to bench/results/orchestrator-pour-floor.md.
"""

from __future__ import annotations

import argparse
import statistics
from dataclasses import replace

import numpy as np

from bench.results import ResultLog, arguments
from labpour.gateway.calibrate_pour import PoolPour, load_pool, replay, scene_of
from labpour.gateway.pour import PourParameters
from labpour.orchestrator.dosing import DosingRule
from labpour.planner.planner import Plan, Planner
from labpour.planner.pool import Pool, shipped_pool_dir

RECEIVER = "Cell_Flask_160mL"


def received(pour: PoolPour, params: PourParameters, scene: tuple[float, float]) -> float:
    return replay(pour, params, *scene).received_ml


def planned_pour(planner: Planner, template: PoolPour, container: str, start: float, target: float) -> tuple[PoolPour, Plan]:
    """The planner's plan (``surface``) from ``start`` to ``target``, and the pool pour in the template's scene
    that follows it."""
    plan = planner.plan(container, RECEIVER, start, target, None, "surface")
    return replace(
        template,
        start_volume_ml=start,
        stop_angle_deg=plan.stop_angle_deg,
        hold_s=plan.hold_s,
        angular_speed_deg_s=plan.angular_speed_deg_s,
    ), plan


def dosed(
    planner: Planner,
    template: PoolPour,
    scene: tuple[float, float],
    rule: DosingRule,
    container: str,
    start: float,
    target: float,
    rng: np.random.Generator,
) -> tuple[float, int]:
    """(received, pours) of one dose: each pour planned from the bottle's volume, replayed with a new draw of
    the per-pour variations, weighed exactly (the balance's 0.02 g is far below what matters here)."""

    def pour(volume: float, aim: float) -> tuple[float, float, float]:
        following, plan = planned_pour(planner, template, container, volume, aim)
        replayed = replay(following, PourParameters.randomised(rng, container), *scene)
        return replayed.received_ml, replayed.left_ml, plan.predicted_received_ml

    aim, _ = rule.first_aim(target)
    got, left, planned = pour(start, aim)
    volume, measured, pours = start - left, got, 1
    for top_up in range(1, rule.top_ups + 1):
        top_up_aim, _ = rule.top_up_aim(target, top_up, measured, got, planned)
        if top_up_aim is None:
            break
        got, left, planned = pour(volume, top_up_aim)
        volume, measured, pours = volume - left, measured + got, pours + 1
    return measured, pours


def angle_for(pour: PoolPour, target: float, params: PourParameters, scene: tuple[float, float]) -> float:
    """The stop angle at which the nominal model delivers ``target`` (bisection; the received volume grows
    with the angle over the range searched)."""
    lo, hi = 0.0, 60.0
    for _ in range(25):
        mid = 0.5 * (lo + hi)
        if received(replace(pour, stop_angle_deg=mid), params, scene) < target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--container", default="Gibco_500mL")
    ap.add_argument("--targets", default="30,50")
    ap.add_argument("--starts", default="200,250,300,350,400,450,495")
    ap.add_argument("--draws", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    title = "The least pour error the twin allows: the planner's plans replayed in its pour model"
    log = ResultLog("orchestrator-pour-floor", title)
    log.print(arguments(args))
    planner = Planner(Pool.load(shipped_pool_dir()))
    pool = load_pool(shipped_pool_dir())
    template = next(p for p in pool.pours if p.container == args.container)
    scene = scene_of(pool, template)
    nominal = PourParameters.nominal(args.container)
    rng = np.random.default_rng(args.seed)
    log.print(f"{args.container} → {RECEIVER}, pool scene, {args.draws} draws of the per-pour variations per plan\n")
    log.print("| target mL | start mL | stop ° | hold s | nominal received mL | with draws: mean ± sd mL |")
    log.print("|---|---|---|---|---|---|")
    summary = []
    for target in (float(t) for t in args.targets.split(",")):
        nominal_errors, drawn_errors = [], []
        for start in (float(s) for s in args.starts.split(",")):
            pour, plan = planned_pour(planner, template, args.container, start, target)
            at_nominal = received(pour, nominal, scene)
            drawn = [received(pour, PourParameters.randomised(rng, args.container), scene) for _ in range(args.draws)]
            nominal_errors.append(at_nominal - target)
            drawn_errors += [d - target for d in drawn]
            log.print(
                f"| {target:g} | {start:g} | {plan.stop_angle_deg:.2f} | {plan.hold_s:.2f} | {at_nominal:.1f} | "
                f"{statistics.mean(drawn):.1f} ± {statistics.pstdev(drawn):.1f} |",
            )
        summary.append(
            (target, float(np.sqrt(np.mean(np.square(nominal_errors)))), float(np.sqrt(np.mean(np.square(drawn_errors)))))
        )
    log.print("\n| target mL | RMSE nominal mL | RMSE with the per-pour draws mL |")
    log.print("|---|---|---|")
    for target, at_nominal, with_draws in summary:
        log.print(f"| {target:g} | {at_nominal:.2f} | {with_draws:.2f} |")

    start, target = 400.0, float(args.targets.split(",")[-1])
    log.print(
        f"\nSpread against the hold, {start:g} mL → {target:g} mL (the pool simulated holds up to "
        f"{max(p.hold_s for p in pool.pours if p.container == args.container):g} s):\n"
    )
    log.print("| hold s | stop ° | with draws: mean ± sd mL |")
    log.print("|---|---|---|")
    for hold in (1.0, 2.0, 4.0, 8.0, 16.0):
        pour = replace(template, start_volume_ml=start, hold_s=hold, angular_speed_deg_s=15.0)
        pour = replace(pour, stop_angle_deg=angle_for(pour, target, nominal, scene))
        drawn = [received(pour, PourParameters.randomised(rng, args.container), scene) for _ in range(args.draws)]
        log.print(
            f"| {hold:g} | {pour.stop_angle_deg:.2f} | {statistics.mean(drawn):.1f} ± {statistics.pstdev(drawn):.1f} |",
        )

    rule = DosingRule()
    log.print(f"\nWith the balance: {rule}, {args.draws} doses per start\n")
    log.print("| target mL | RMSE mL | mean error mL | max abs error mL | pours per dose | open-loop RMSE (above) mL |")
    log.print("|---|---|---|---|---|---|")
    for target, _, with_draws in summary:
        errors, pours = [], []
        for start in (float(s) for s in args.starts.split(",")):
            for _ in range(args.draws):
                got, n = dosed(planner, template, scene, rule, args.container, start, target, rng)
                errors.append(got - target)
                pours.append(n)
        log.print(
            f"| {target:g} | {float(np.sqrt(np.mean(np.square(errors)))):.2f} | {statistics.mean(errors):+.2f} | "
            f"{max(map(abs, errors)):.2f} | {statistics.mean(pours):.2f} | {with_draws:.2f} |",
        )
    log.write()


if __name__ == "__main__":
    main()
