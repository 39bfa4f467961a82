"""Calibrate the twin's pour model against the planner's particle simulations (the SPH pool).

Every pool pour is replayed through ``PourModel`` as it was simulated: the same start volume, the same
tilt profile (catalogue start tilt, rotate at ω to θ_stop, hold, rotate back, about the exit point) and
the same receiver placement (the T75 upright, the centre of its opening the container's landing offset
beyond the exit point, its rim as high as the pouring container allows, see ``simulated_rim_drop_m``).
The model's nominal parameters are fitted per pouring container to the volume that left the container
(received + spilled + in flight) and the received volume, on a fixed share of the rows; the rest is held
out and reported.

    python -m labpour.gateway.calibrate_pour --pool services/pour-planner/src/labpour/planner/data/pool \\
        --out services/robot-gateway/reports/pour_calibration [--write-calibration]

``--write-calibration`` writes the fitted values to the gateway's ``data/pour_calibration.toml`` (read
by ``PourParameters.nominal``). A development tool: it reads the pool's CSV and manifest, not the planner.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import time
from concurrent.futures import Executor, ProcessPoolExecutor
from contextlib import nullcontext
from dataclasses import dataclass, fields, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import minimize

from labpour.core.containers import get_container, tilt_rotate_about_y, tilt_rotation
from labpour.core.containers.pour_scene import SIM_CLEARANCE_M, SIM_WALL_FACTOR, receiver_rim_drop_m
from labpour.core.contracts.planner import PourProfile
from labpour.gateway.pour import PourModel, PourParameters

REPLAY_DT_S = 0.002  # the twin's controller step
REPLAY_AFTER_S = 1.0  # simulated time after the rotation back ends (the liquid has receded from the lip)
HELD_OUT_EVERY = 4  # rows whose key hashes to 0 mod 4 are held out of the fit
# Fitted nominal parameters and the physical range each is kept in.
BOUNDS = {
    "discharge_coefficient": (0.01, 1.0),
    "fill_flow_exponent": (0.0, 1.0),
    "onset_head_m": (0.0, 0.01),
    "throw_speed_factor": (0.0, 1.5),
    "stream_spread_m": (0.0005, 0.03),
    "dribble_spill_fraction": (0.0, 0.5),
}
FITTED = tuple(BOUNDS)
MAX_EVALUATIONS = 100
MAX_FLOW_EVALUATIONS = 60
FLOW_FIT_MAX_LEFT_ML = 100.0
REPLAY_BLOCK_STEPS = 256  # steps whose tilt-only quantities are computed at once when pours are replayed together
REPLAY_CHUNKS = 8  # interleaved row chunks per replay when processes share it (rows differ in cost)
DEFAULT_OUT = Path("services/robot-gateway/reports/pour_calibration")
CALIBRATION_FILE = Path(__file__).parent / "data" / "pour_calibration.toml"


@dataclass(frozen=True)
class PoolPour:
    row: int
    container: str
    receiver: str
    start_volume_ml: float
    angular_speed_deg_s: float
    stop_angle_deg: float
    hold_s: float
    particle_radius_m: float
    received_ml: float
    remaining_ml: float

    @property
    def left_ml(self) -> float:
        """Volume that left the pouring container (received + spilled + in flight at the end)."""
        return self.start_volume_ml - self.remaining_ml

    @property
    def held_out(self) -> bool:
        """A fixed split by the pour's parameters, so it stays the same as the pool grows."""
        key = f"{self.container}|{self.start_volume_ml:.3f}|{self.stop_angle_deg:.4f}|{self.hold_s:.4f}"
        return int(hashlib.sha256(key.encode()).hexdigest(), 16) % HELD_OUT_EVERY == 0


@dataclass(frozen=True)
class Pool:
    pours: list[PoolPour]
    csv_sha256_16: str
    manifest: dict[str, Any]

    def design(self, container: str) -> dict[str, Any]:
        return dict(self.manifest.get("sweep", {}).get("ranges", {}).get(container, {}))


def load_pool(pool_dir: Path) -> Pool:
    csv_path = pool_dir / "pours.csv"
    data = csv_path.read_bytes()
    rows = list(csv.DictReader(data.decode("utf-8").splitlines()))
    pours = [
        PoolPour(
            i,
            r["container"],
            r["receiver"],
            float(r["start_volume_ml"]),
            float(r["angular_speed_deg_s"]),
            float(r["stop_angle_deg"]),
            float(r["hold_s"]),
            float(r["particle_radius_m"]),
            float(r["received_ml"]),
            float(r["remaining_ml"]),
        )
        for i, r in enumerate(rows)
    ]
    manifest_path = pool_dir / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.is_file() else {}
    return Pool(pours, hashlib.sha256(data).hexdigest()[:16], manifest)


@lru_cache(maxsize=16)
def simulated_rim_drop_m(
    container: str, receiver: str, particle_radius_m: float, max_angle_deg: float, landing_offset_m: float
) -> float:
    """How far the receiver's rim lies below the exit point in the pool's scenes (the planner's rule, shared
    through ``labpour.core.containers.pour_scene``, with the planner's wall factor and clearance)."""
    return receiver_rim_drop_m(
        get_container(container),
        get_container(receiver),
        SIM_WALL_FACTOR * particle_radius_m,
        landing_offset_m,
        max_angle_deg,
        SIM_CLEARANCE_M,
    )


@dataclass(frozen=True)
class Replay:
    left_ml: float
    received_ml: float


def replay(pour: PoolPour, params: PourParameters, rim_drop_m: float, landing_offset_m: float) -> Replay:
    """The pool pour through the twin's pour model: the container rotates about the start exit point E
    (world origin), pouring towards +x; the receiver's opening centre at (offset, 0, −drop)."""
    model = PourModel(pour.container, params)
    receiver = get_container(pour.receiver)
    tilt0 = model.container.pour_start_tilt_rad
    exit0 = model.exit_point(tilt0)
    centre = np.array([landing_offset_m, 0.0, -rim_drop_m])
    pour_dir = np.array([1.0, 0.0, 0.0])
    profile = PourProfile.from_degrees(pour.angular_speed_deg_s, pour.stop_angle_deg, pour.hold_s)
    end = profile.duration_s + REPLAY_AFTER_S
    radius = receiver.opening.radius
    volume, left, received = pour.start_volume_ml, 0.0, 0.0
    for k in range(int(math.ceil(end / REPLAY_DT_S))):
        tilt = tilt0 + float(profile.angle((k + 0.5) * REPLAY_DT_S))
        if volume <= model.retained_ml(tilt):
            continue
        exit_world = tilt_rotation(tilt) @ (model.exit_point(tilt) - exit0)
        step = model.step(volume, tilt, REPLAY_DT_S, exit_world, pour_dir, centre, radius)
        volume -= step.out_ml
        left += step.out_ml
        received += step.received_ml
    return Replay(left, received)


def scene_of(pool: Pool, pour: PoolPour) -> tuple[float, float]:
    """(rim drop, landing offset) of a pool pour's scene."""
    design = pool.design(pour.container)
    offset = get_container(pour.container).pour_landing_offset_m
    if offset is None:
        raise ValueError(f"{pour.container}: no landing offset in the catalogue")
    if "landing_offset_m" in design and abs(float(design["landing_offset_m"]) - offset) > 1e-9:
        raise ValueError(
            f"{pour.container}: the pool was simulated with landing offset "
            f"{design['landing_offset_m']} m, the catalogue says {offset} m"
        )
    max_angle = float(design.get("scene_max_angle_deg", design.get("stop_angle_deg", [0.0, 90.0])[1]))
    return simulated_rim_drop_m(pour.container, pour.receiver, pour.particle_radius_m, max_angle, offset), offset


def replay_together(pours: list[PoolPour], params: PourParameters, scenes: list[tuple[float, float]]) -> np.ndarray:
    """(n, 2) array of [left, received] mL: the pool pours of one container (``scenes``: each one's rim drop and
    landing offset), replayed as ``replay`` does, all of them stepped together (numpy over the pours that flow
    at each step; one pour's Python loop costs the same per step as several hundred of them here)."""
    if not pours:
        return np.empty((0, 2))
    (container,) = {p.container for p in pours}
    model = PourModel(container, params)
    tilt0 = model.container.pour_start_tilt_rad
    exit0 = model.exit_point(tilt0)
    profiles = [PourProfile.from_degrees(p.angular_speed_deg_s, p.stop_angle_deg, p.hold_s) for p in pours]
    steps = np.array([int(math.ceil((pr.duration_s + REPLAY_AFTER_S) / REPLAY_DT_S)) for pr in profiles])
    # Longest pours first: those still stepping at step k are the first ``live[k]``.
    order = np.argsort(-steps, kind="stable")
    steps = steps[order]
    live = np.searchsorted(-steps, -np.arange(int(steps[0])), side="right")
    tilts = np.full((int(steps[0]), len(pours)), tilt0)
    for j, i in enumerate(order):
        tilts[: steps[j], j] += profiles[i].angle((np.arange(steps[j]) + 0.5) * REPLAY_DT_S)
    # the receivers' opening centres (x, y, z rows) and radii, pouring towards +x
    centre = np.array([[scenes[i][1], 0.0, -scenes[i][0]] for i in order]).T
    radius = np.array([get_container(pours[i].receiver).opening.radius for i in order])
    pour_dir = np.array([1.0, 0.0, 0.0])
    volume = np.array([pours[i].start_volume_ml for i in order])
    left, received = np.zeros(len(pours)), np.zeros(len(pours))
    h0 = model.params.onset_head_m
    for block in range(0, int(steps[0]), REPLAY_BLOCK_STEPS):
        # What depends on the tilt alone, for a block of steps at once: the retained volume and the exit point,
        # rotated with the container about the start exit point (world origin).
        tilt_block = tilts[block : block + REPLAY_BLOCK_STEPS]
        retained_block = model.retained_many(tilt_block)
        exit_block = np.moveaxis(tilt_rotate_about_y(model.exit_points_many(tilt_block) - exit0, tilt_block), -1, 0)
        for b in range(len(tilt_block)):
            m = int(live[block + b])
            excess = volume[:m] - retained_block[b, :m]
            flowing = np.flatnonzero(excess > 0.0)
            if not len(flowing):
                continue
            excess = excess[flowing]
            head = model.head_many(excess, tilt_block[b, flowing]) - h0
            above = head > 0.0
            if not above.all():
                flowing, excess, head = flowing[above], excess[above], head[above]
                if not len(flowing):
                    continue
            out = model.outflow_ml(np, volume[flowing], excess, head, REPLAY_DT_S)
            landed = model.received_ml(
                np, out, head, REPLAY_DT_S, exit_block[:, b, flowing], pour_dir, centre[:, flowing], radius[flowing]
            )
            volume[flowing] -= out
            left[flowing] += out
            received[flowing] += landed
    result = np.empty((len(pours), 2))
    result[order] = np.column_stack([left, received])
    return result


def _replay_chunk(jobs: list[tuple[PoolPour, PourParameters, float, float]]) -> np.ndarray:
    """The jobs' [left, received] mL, each container's pours replayed together."""
    out = np.empty((len(jobs), 2))
    for container in {job[0].container for job in jobs}:
        mine = [i for i, job in enumerate(jobs) if job[0].container == container]
        for params in {jobs[i][1] for i in mine}:
            same = [i for i in mine if jobs[i][1] == params]
            out[same] = replay_together([jobs[i][0] for i in same], params, [(jobs[i][2], jobs[i][3]) for i in same])
    return out


def replay_all(pool: Pool, pours: list[PoolPour], params: PourParameters, executor: Executor | None = None) -> np.ndarray:
    """(n, 2) array of replayed [left, received] mL; with ``executor``, rows are replayed in its processes
    (each pour is independent; a fit replays the rows a hundred times)."""
    jobs = [(p, params, *scene_of(pool, p)) for p in pours]
    if executor is None or len(jobs) < 2:
        return _replay_chunk(jobs)
    n = min(REPLAY_CHUNKS, len(jobs))
    out = np.empty((len(jobs), 2))
    for i, part in enumerate(executor.map(_replay_chunk, [jobs[i::n] for i in range(n)])):
        out[i::n] = part
    return out


def trend_per_100ml(start_ml: np.ndarray, error_ml: np.ndarray) -> float:
    """Slope of a residual against the start volume (mL per 100 mL of start): a model whose error
    depends on how full the container is shows it here even when its RMSE looks fine."""
    if len(start_ml) < 3 or float(np.ptp(start_ml)) <= 0.0:
        return float("nan")
    return float(np.polyfit(start_ml, error_ml, 1)[0] * 100.0)


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2))) if len(a) else float("nan")


def fit_container(
    pool: Pool, container: str, start: PourParameters, executor: Executor | None = None, warm: bool = False
) -> tuple[PourParameters, dict[str, Any]]:
    """Least squares over the fitted rows, in two steps: the volume that leaves depends on the flow law alone
    (C_d and the fill exponent k; lip width fixed), so those are fitted to it first; then the stream's landing
    parameters to the received volume."""
    rows = [p for p in pool.pours if p.container == container and not p.held_out]
    truth = np.array([[p.left_ml, p.received_ml] for p in rows])
    # The flow law is fitted where the workflows pour (less than FLOW_FIT_MAX_LEFT_ML left): fitted on every row,
    # the gushing pours' large volumes ruled the squares and the simplex stopped at h0 1.0 mm, whose held-out
    # RMSE of the volume that left was twice that of this fit, over all rows too.
    flow_rows = [i for i, p in enumerate(rows) if p.left_ml < FLOW_FIT_MAX_LEFT_ML]
    # per fitted column (0: volume that left, 1: received): the rows it is fitted on
    subsets = {0: flow_rows, 1: list(range(len(rows)))}
    pours_of = {column: [rows[i] for i in subset] for column, subset in subsets.items()}
    evaluations = 0

    def errors(params: PourParameters, column: int) -> float:
        nonlocal evaluations
        evaluations += 1
        replayed = replay_all(pool, pours_of[column], params, executor)[:, column]
        return float(np.mean((replayed - truth[subsets[column], column]) ** 2))

    # C_d (log scale), k and h_0 (mm) together by a bounded simplex: they trade off strongly (a larger k needs a
    # larger C_d, a larger h_0 too).
    flow_names = ("discharge_coefficient", "fill_flow_exponent", "onset_head_m")

    def flowing_at(x: np.ndarray) -> PourParameters:
        return replace(
            start, discharge_coefficient=float(math.exp(x[0])), fill_flow_exponent=float(x[1]), onset_head_m=float(x[2]) * 1e-3
        )

    lo, hi = BOUNDS["discharge_coefficient"]
    h_lo, h_hi = BOUNDS["onset_head_m"]
    # Cold, the simplex starts where the flow law is plausible for any container (C_d 0.1, k 0.2, h_0 3 mm): the
    # uncalibrated model's C_d of 0.62 lets a bottle gush. Warm, it starts from ``start`` (a calibration).
    cold = np.array([math.log(0.1), 0.2, 3.0])
    warm_x0 = np.array([math.log(start.discharge_coefficient), start.fill_flow_exponent, start.onset_head_m * 1e3])
    flow = minimize(
        lambda x: errors(flowing_at(x), 0),
        warm_x0 if warm else cold,
        method="Nelder-Mead",
        bounds=[(math.log(lo), math.log(hi)), BOUNDS["fill_flow_exponent"], (h_lo * 1e3, h_hi * 1e3)],
        options={"xatol": 0.01, "fatol": 0.05, "maxfev": MAX_FLOW_EVALUATIONS},
    )
    flowing, flow_mse = flowing_at(flow.x), float(flow.fun)
    landing = [n for n in FITTED if n not in flow_names]

    def landed(x: np.ndarray) -> PourParameters:
        return replace(flowing, **{name: float(v) for name, v in zip(landing, x, strict=True)})

    res = minimize(
        lambda x: errors(landed(x), 1),
        np.array([getattr(start, n) for n in landing]),
        method="Nelder-Mead",
        bounds=[BOUNDS[n] for n in landing],
        options={"xatol": 1e-3, "fatol": 0.05, "maxfev": MAX_EVALUATIONS},
    )
    return landed(res.x), {"evaluations": evaluations, "mse_poured_ml2": flow_mse, "mse_received_ml2": float(res.fun)}


def evaluate(pool: Pool, container: str, params: PourParameters, executor: Executor | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for split, held in (("fitted", False), ("held_out", True)):
        rows = [p for p in pool.pours if p.container == container and p.held_out == held]
        sim = np.array([[p.left_ml, p.received_ml] for p in rows]).reshape(-1, 2)
        twin = replay_all(pool, rows, params, executor).reshape(-1, 2)
        start = np.array([p.start_volume_ml for p in rows])
        out[split] = {
            "rows": len(rows),
            "rmse_poured_ml": rmse(twin[:, 0], sim[:, 0]),
            "rmse_received_ml": rmse(twin[:, 1], sim[:, 1]),
            "received_trend_ml_per_100ml": trend_per_100ml(start, twin[:, 1] - sim[:, 1]),
            "sim": sim.tolist(),
            "twin": twin.tolist(),
        }
    return out


def write_calibration(path: Path, pool: Pool, fits: dict[str, dict[str, Any]], pool_dir: Path) -> None:
    lines = [
        "# The twin's pour model fitted to the planner's SPH pool (python -m labpour.gateway.calibrate_pour).",
        f'pool = "{pool_dir.as_posix()}"',
        f'pool_csv_sha256_16 = "{pool.csv_sha256_16}"',
        f'fitted = "{time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}"',
        "",
    ]
    for container, fit in fits.items():
        lines += [
            f"[containers.{container}]",
            f"rows_fitted = {fit['after']['fitted']['rows']}",
            f"rows_held_out = {fit['after']['held_out']['rows']}",
            f"fitted_rows = {json.dumps(fit['fitted_rows'])}",
        ]
        for split in ("fitted", "held_out"):
            for what in ("poured", "received"):
                lines.append(f"rmse_{what}_{split}_ml = {fit['after'][split][f'rmse_{what}_ml']:.3f}")
        # The scene the model was fitted in: the twin pours from the same height over the same receiver.
        lines += [
            f"[containers.{container}.scene]",
            f'receiver = "{fit["receiver"]}"',
            f"rim_drop_m = {fit['rim_drop_m']:.6f}",
            f"landing_offset_m = {fit['landing_offset_m']:.6f}",
        ]
        lines.append(f"[containers.{container}.parameters]")
        p = fit["params"]
        lines += [f"{f.name} = {getattr(p, f.name):.6g}" for f in fields(p)]
        lines.append("")
    path.write_text("\n".join(lines))


def scatter_png(path: Path, fits: dict[str, dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(fits), 2, figsize=(10, 4.6 * len(fits)), squeeze=False)
    for r, (container, fit) in enumerate(fits.items()):
        for c, what in enumerate(("poured (left the container)", "received")):
            ax = axes[r][c]
            top = 1.0
            for stage, marker in (("before", "x"), ("after", "o")):
                for split, colour in (("fitted", "tab:blue"), ("held_out", "tab:orange")):
                    d = fit[stage][split]
                    if not d["rows"]:
                        continue
                    sim, twin = np.array(d["sim"]), np.array(d["twin"])
                    top = max(top, float(sim[:, c].max()), float(twin[:, c].max()) if stage == "after" else 0.0)
                    ax.scatter(
                        sim[:, c],
                        twin[:, c],
                        marker=marker,
                        s=18,
                        color=colour,
                        alpha=0.35 if stage == "before" else 0.9,
                        label=f"{stage}, {split.replace('_', '-')} (RMSE {d[f'rmse_{what.split()[0]}_ml']:.1f} mL)",
                    )
            ax.plot([0, top], [0, top], color="grey", lw=0.8)
            ax.set_xlim(0, top * 1.05)
            ax.set_ylim(0, top * 1.3)
            ax.set_xlabel(f"SPH pool, {what} (mL)")
            ax.set_ylabel(f"twin, {what} (mL)")
            ax.set_title(f"{container}: {what}")
            ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report_md(path: Path, pool: Pool, fits: dict[str, dict[str, Any]], pool_dir: Path, seconds: float) -> None:
    lines = [
        "# Twin pour model vs the planner's SPH pool",
        "",
        f"Pool `{pool_dir.as_posix()}` (pours.csv sha256/16 `{pool.csv_sha256_16}`, {len(pool.pours)} rows); "
        f"every {HELD_OUT_EVERY}th row by a hash of its parameters held out. "
        "Poured = the volume that left the container (SPH: start − remaining). "
        f"Command: `python -m labpour.gateway.calibrate_pour --pool {pool_dir.as_posix()} --out {path.parent}` "
        f"({seconds:.0f} s).",
        "",
        (
            "| container | parameters | rows fitted / held out | RMSE poured, fitted | held out "
            "| RMSE received, fitted | held out | received error trend, held out (mL per 100 mL start) |"
        ),
        "|---|---|---|---|---|---|---|---|",
    ]
    for container, fit in fits.items():
        for stage in ("before", "after"):
            d = fit[stage]
            p = fit["start"] if stage == "before" else fit["params"]
            desc = (
                f"{stage}: C_d {p.discharge_coefficient:.3f}, fill exponent {p.fill_flow_exponent:.2f}, "
                f"onset head {p.onset_head_m * 1000:.1f} mm, "
                f"throw speed {p.throw_speed_factor:.3f}, σ {p.stream_spread_m * 1000:.1f} mm, "
                f"wall share {p.dribble_spill_fraction:.3f}"
            )
            if stage == "after" and fit["fit"].get("carried_over"):
                desc += " (carried over from the previous calibration, not refitted)"
            lines.append(
                f"| {container} | {desc} | {d['fitted']['rows']} / {d['held_out']['rows']} | "
                f"{d['fitted']['rmse_poured_ml']:.2f} | {d['held_out']['rmse_poured_ml']:.2f} | "
                f"{d['fitted']['rmse_received_ml']:.2f} | {d['held_out']['rmse_received_ml']:.2f} | "
                f"{d['held_out']['received_trend_ml_per_100ml']:+.2f} |"
            )
    lines += ["", "Scene of each replay: rim drop below the exit point and landing offset (the planner's rule):", ""]
    for container, fit in fits.items():
        lines.append(
            f"- {container}: rim {fit['rim_drop_m'] * 1000:.1f} mm below the exit point, "
            f"opening centre {fit['landing_offset_m'] * 1000:.0f} mm beyond it"
        )
    lines += ["", "![twin vs SPH](twin_vs_sph.png)", ""]
    path.write_text("\n".join(lines))


def calibrate(pool: Pool, refit: set[str], executor: Executor | None = None, warm: bool = False) -> dict[str, dict[str, Any]]:
    """Fit the containers in ``refit``; the pool's others keep their current calibrated parameters (their rows did
    not change; their row numbers may have) and are evaluated again on this pool. ``warm``: each fit starts from the
    current calibration instead of the uncalibrated model (the report's "before" is then that calibration)."""
    fits: dict[str, dict[str, Any]] = {}
    for container in sorted({p.container for p in pool.pours}):
        start = PourParameters.nominal(container) if warm else PourParameters()  # else the uncalibrated model
        if container in refit:
            params, info = fit_container(pool, container, start, executor, warm=warm)
        else:
            params, info = PourParameters.nominal(container), {"evaluations": 0, "carried_over": True}
        sample = next(p for p in pool.pours if p.container == container)
        drop, offset = scene_of(pool, sample)
        fits[container] = {
            "start": start,
            "params": params,
            "fit": info,
            "rim_drop_m": drop,
            "receiver": sample.receiver,
            "landing_offset_m": offset,
            "before": evaluate(pool, container, start, executor),
            "after": evaluate(pool, container, params, executor),
            "fitted_rows": [p.row for p in pool.pours if p.container == container and not p.held_out],
        }
        a = fits[container]["after"]
        print(
            f"{container}{' (carried over)' if container not in refit else ''}: {params.as_dict()}; RMSE poured "
            f"{a['fitted']['rmse_poured_ml']:.2f}/{a['held_out']['rmse_poured_ml']:.2f}, received "
            f"{a['fitted']['rmse_received_ml']:.2f}/{a['held_out']['rmse_received_ml']:.2f} mL (fitted/held out)",
            flush=True,
        )
    return fits


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pool", type=Path, required=True, help="pool folder (pours.csv, manifest.json)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="report folder")
    ap.add_argument(
        "--containers",
        nargs="*",
        default=None,
        help="pouring containers to fit (default: all in the pool); the pool's others keep their current "
        "calibrated parameters, evaluated again on this pool",
    )
    ap.add_argument("--write-calibration", action="store_true", help=f"write {CALIBRATION_FILE.name}")
    ap.add_argument("--workers", type=int, default=1, help="processes that replay the pool's rows")
    ap.add_argument(
        "--from-calibration",
        action="store_true",
        help="start each fit from the current calibration, not the uncalibrated model (after the pool "
        "grew: fewer evaluations; the report's 'before' is then the current calibration)",
    )
    args = ap.parse_args(argv)
    t0 = time.time()
    pool = load_pool(args.pool)
    refit = set(args.containers or {p.container for p in pool.pours})
    with ProcessPoolExecutor(args.workers) if args.workers > 1 else nullcontext() as executor:
        fits = calibrate(pool, refit, executor, warm=args.from_calibration)
    args.out.mkdir(parents=True, exist_ok=True)
    scatter_png(args.out / "twin_vs_sph.png", fits)
    report_md(args.out / "README.md", pool, fits, args.pool, time.time() - t0)
    summary = {
        c: {
            "parameters": {f.name: getattr(f_["params"], f.name) for f in fields(f_["params"])},
            **{
                stage: {s: {k: v for k, v in f_[stage][s].items() if k not in ("sim", "twin")} for s in ("fitted", "held_out")}
                for stage in ("before", "after")
            },
        }
        for c, f_ in fits.items()
    }
    (args.out / "summary.json").write_text(json.dumps({"pool_csv_sha256_16": pool.csv_sha256_16, **summary}, indent=1))
    if args.write_calibration:
        write_calibration(CALIBRATION_FILE, pool, fits, args.pool)
    print(f"wrote {args.out}/README.md, twin_vs_sph.png, summary.json ({time.time() - t0:.0f} s)")


if __name__ == "__main__":
    main()
