"""Real-time factor of 60 s pour programs in ``max`` mode (goal ≥ 50×).

(a) a 60 s pour as the planner writes URScript: timed ``movel`` segments through 0.1 s waypoints of a
    rotation about the exit point (the held media bottle, pour model on);
(b) the structured pour job (``kind: pour``) with the same 60 s trajectory, pour model on;
(c) a URScript program that computes every 2 ms set point itself (pose_trans, get_inverse_kin) and
    streams it with servoj: the interpreter's worst case.
Prints simulated seconds, wall seconds and their ratio.
Written, with date, commit and machine, to bench/results/gateway_realtime_factor.md.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

from bench.gateway.common import arm_at, job, prepared_twin
from bench.results import ResultLog
from labpour.gateway.backends.twin import TwinBackend
from labpour.gateway.reference_pour import reference_plan
from labpour.gateway.urscript import Interpreter, compile_script

SCRIPT = """def pour60():
  start = get_actual_tcp_pose()
  q = get_actual_joint_positions()
  pivot = p[0, 0.08, 0.05, 0, 0, 0]
  n = 0
  while n < 30000:
    alpha = n / 30000.0
    angle = 0.35 * sin(3.14159 * alpha)
    rel = pose_trans(pose_trans(pivot, p[0, 0, 0, 0, 0, angle]), pose_inv(pivot))
    target = pose_trans(start, rel)
    q = get_inverse_kin(target, q)
    servoj(q, t=0.002)
    n = n + 1
  end
end
"""


CPU: dict[str, float] = {}


def timed(twin: TwinBackend, fn: Callable[[], object], name: str) -> tuple[float, float]:
    """Simulated and wall seconds; the process CPU seconds go to CPU[name] (the machine is shared)."""
    t_sim, t_wall, t_cpu = twin.robot.sim_time, time.perf_counter(), time.process_time()
    handle = twin.runner.start(fn, name)
    handle.wait()
    if handle.error:
        raise RuntimeError(f"{name} failed: {handle.error}")
    CPU[name] = time.process_time() - t_cpu
    return twin.robot.sim_time - t_sim, time.perf_counter() - t_wall


def planner_style_script(path: list[list[float]], times: list[float]) -> str:
    lines = ["def labpour_pour():", f"  movel(p{path[0]}, a=1.2, v=0.05)"]
    for k in range(1, len(times)):
        lines.append(f"  movel(p{path[k]}, a=1.2, v=0.25, t={times[k] - times[k - 1]:.4f}, r=0)")
    return "\n".join([*lines, "end", "labpour_pour()", ""])


def main() -> None:
    log = ResultLog("gateway_realtime_factor", "Gateway: real-time factor of 60 s programs in max mode (goal ≥ 50×)")
    twin, planner = prepared_twin(speed_factor=None)
    robot = twin.robot
    bottle, flask = twin.cell.objects["media_bottle"], twin.cell.objects["flask_1"]
    # 60 s trajectory: rotate 2°/s to 6°, hold 54 s, rotate back.
    plan = reference_plan(twin.cell.describe(), stop_deg=6.0, speed_deg_s=2.0, hold_s=54.0)
    pour = job({"kind": "pour", "plan": plan, "source": "media_bottle", "receiver": "flask_1"})
    path, _ = planner.pour_tcp_poses(pour, bottle)
    timed(twin, lambda: twin.run_steps(planner.pick_steps(bottle, "decapper", arm_at(twin))), "pick")
    timed(twin, lambda: twin.run_steps(planner.transit_to_pose_steps(path[0], arm_at(twin))), "transit")
    waypoints = [
        path[round(w["t_s"] / 0.002)] if round(w["t_s"] / 0.002) < len(path) else path[-1]
        for w in plan["trajectory"]["waypoints"]
    ]
    times = [w["t_s"] for w in plan["trajectory"]["waypoints"]]
    program_a = compile_script(planner_style_script(waypoints, times))
    twin.cell.begin_pour(bottle, flask, twin._pour_parameters())
    sim_a, wall_a = timed(twin, lambda: Interpreter(robot).run(program_a), "planner-style URScript")
    twin.cell.end_pour()
    bottle.liquid_ml = 400.0
    twin.cell.begin_pour(bottle, flask, twin._pour_parameters())
    sim_b, wall_b = timed(twin, lambda: twin.run_steps([planner.servo_path(path, robot.q)]), "pour job")
    twin.cell.end_pour()
    program_c = compile_script(SCRIPT)
    timed(twin, lambda: twin.run_steps(planner.place_steps(bottle, "decapper", arm_at(twin))), "place")
    sim_c, wall_c = timed(twin, lambda: Interpreter(robot).run(program_c), "servoj loop")
    load = os.getloadavg()[0]
    log.print(f"load average {load:.1f} on {os.cpu_count()} CPUs (other work shares them: wall figures vary)")
    log.print("| 60 s program (max mode) | simulated s | wall s | real-time factor (wall) | CPU s | per CPU second |")
    log.print("|---|---|---|---|---|---|")
    rows = (
        ("planner-style URScript (timed movel per 0.1 s waypoint), pour model on", sim_a, wall_a, "planner-style URScript"),
        ("pour job (kind: pour), pour model on", sim_b, wall_b, "pour job"),
        ("URScript computing every 2 ms set point (IK in script) + servoj", sim_c, wall_c, "servoj loop"),
    )
    for label, sim, wall, key in rows:
        log.print(f"| {label} | {sim:.1f} | {wall:.2f} | {sim / wall:.1f}x | {CPU[key]:.2f} | {sim / CPU[key]:.1f}x |")
    twin.close()
    log.write()


if __name__ == "__main__":
    main()
