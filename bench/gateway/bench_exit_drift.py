"""Exit-point drift while the twin executes a centre-of-rotation pour, on the simulated flange
(goal ≤ 0.5 mm), against a wrist-only rotation of the same angle profile.

The exit point is fixed to the flange at the start of the pour (the container is rigid in the
gripper); at every 2 ms controller step its position is recomputed from the simulated joint angles
and compared with where it started.
Written, with date, commit and machine, to bench/results/gateway_exit_drift.md.
"""

from __future__ import annotations

import numpy as np

from bench.gateway.common import arm_at, job, prepared_twin
from bench.results import ResultLog
from labpour.gateway.reference_pour import reference_plan


def drift(wrist_only: bool, stop_deg: float) -> tuple[float, int]:
    twin, planner = prepared_twin(speed_factor=None)
    src = twin.cell.objects["media_bottle"]
    plan = reference_plan(twin.cell.describe(), stop_deg=stop_deg, speed_deg_s=2.0, hold_s=1.0, wrist_only=wrist_only)
    pour = job({"kind": "pour", "plan": plan, "source": "media_bottle", "receiver": "flask_1"})
    path, _ = planner.pour_tcp_poses(pour, src)
    twin.run_steps(planner.pick_steps(src, "decapper", arm_at(twin)))
    twin.run_steps(planner.transit_to_pose_steps(path[0], arm_at(twin)))
    twin.robot.movej(twin.robot.ik(path[0]), 1.0, 0.5)
    kin = twin.robot.kin
    flange0 = kin.flange_se3(twin.robot.q)
    exit_world = np.array(plan["trajectory"]["exit_point"])
    exit_in_flange = flange0.actInv(exit_world)
    worst = [0.0]
    steps = [0]

    def on_step(robot: object) -> None:
        here = kin.flange_se3(twin.robot.q).act(exit_in_flange)
        worst[0] = max(worst[0], float(np.linalg.norm(here - exit_world)))
        steps[0] += 1

    twin.robot.listeners.append(on_step)
    twin.run_steps([planner.servo_path(path, twin.robot.q)])
    twin.robot.listeners.remove(on_step)
    twin.close()
    return worst[0], steps[0]


def main() -> None:
    log = ResultLog("gateway_exit_drift", "Gateway: exit-point drift on the simulated flange during a pour (goal ≤ 0.5 mm)")
    log.print("| pour (media bottle, 2°/s, hold 1 s) | stop angle | max exit-point drift | controller steps |")
    log.print("|---|---|---|---|")
    for stop in (6.0, 20.0):
        cor, n1 = drift(False, stop)
        wrist, n2 = drift(True, stop)
        log.print(f"| centre of rotation at the exit point | {stop:.0f}° | {cor * 1000:.4f} mm | {n1} |")
        log.print(f"| wrist-only rotation | {stop:.0f}° | {wrist * 1000:.1f} mm | {n2} |")
    log.write()


if __name__ == "__main__":
    main()
