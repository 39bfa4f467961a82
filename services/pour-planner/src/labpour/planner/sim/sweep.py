"""Resumable sweep that fills the simulation pool.

The design is a scrambled Sobol sequence over (start volume, stop angle, hold time) per pouring container,
interleaved across containers: any prefix of it is space-filling, so a sweep cut short still covers the
ranges evenly (a full factorial grid cut short covers only its first rows). Each finished pour is appended
as one JSON line to ``pours.jsonl`` and flushed; a restarted sweep skips every pour already there, so a
killed sweep continues where it stopped without duplicates. ``manifest.json`` records the engine, the scene
parameters, the design and a hash of the results; progress goes to stderr and ``progress.log``.

Usage::

    python -m labpour.planner.sim.sweep run --out var/planner/pool --workers 1
    python -m labpour.planner.sim.sweep export --out var/planner/pool --to services/pour-planner/src/labpour/planner/data/pool
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import qmc

from labpour.core.containers import get_container
from labpour.planner.pool import Pool
from labpour.planner.sim.engine import engine_version, run_pour_subprocess
from labpour.planner.sim.scene import PourSpec
from labpour.planner.surface import StaticPour

DEFAULT_RECEIVER = "Cell_Flask_160mL"
# Records from before pours said how they were seeded were all seeded by count.
UNRECORDED_SEEDING = "count"


@dataclass(frozen=True)
class Range:
    low: float
    high: float

    def at(self, u: float, step: float) -> float:
        return round((self.low + u * (self.high - self.low)) / step) * step


@lru_cache(maxsize=8)
def _static_pour(container: str) -> StaticPour:
    return StaticPour(container, 90.0, points=361)  # 0.25° steps


def flow_onset_deg(container: str, start_volume_ml: float) -> float:
    """Pour angle past the catalogue start tilt at which ``start_volume_ml`` reaches the exit lip (quasi-static,
    from the catalogue geometry; interpolated on a 0.25° table so a design of hundreds of pours is quick)."""
    return _static_pour(container).onset_deg(start_volume_ml)


@dataclass(frozen=True)
class ContainerDesign:
    """Ranges swept for one pouring container (the paper's grids give the ranges)."""

    container: str
    start_volume_ml: Range
    stop_angle_deg: Range
    hold_s: Range
    angular_speed_deg_s: float
    particle_radius_m: float
    landing_offset_m: float | None  # None: the geometric rule in labpour.planner.sim.scene
    seed_offset: int = 0  # this design's Sobol sequence is seeded with the sweep seed + this (stable per design)
    # True: ``stop_angle_deg`` is measured from the start volume's flow onset (the catalogue tilt at which that
    # volume reaches the lip), so every pour explores the few degrees past the onset where small volumes pour.
    onset_relative: bool = False
    scene_max_angle_deg: float | None = None  # receiver placement clears the pourer up to this (default: range top)
    min_stop_angle_deg: float = 0.5
    seeding: str = "level"  # labpour.planner.sim.scene.SEEDING_MODES

    @property
    def placement_max_angle_deg(self) -> float:
        return self.scene_max_angle_deg if self.scene_max_angle_deg is not None else self.stop_angle_deg.high

    def stop_angle_at(self, start_volume_ml: float, u: float) -> float:
        """The stop angle (deg, 0.5° steps) of design coordinate ``u`` for this start volume."""
        if not self.onset_relative:
            return self.stop_angle_deg.at(u, 0.5)
        onset = flow_onset_deg(self.container, start_volume_ml)
        angle = round((onset + self.stop_angle_deg.low + u * (self.stop_angle_deg.high - self.stop_angle_deg.low)) / 0.5)
        return max(self.min_stop_angle_deg, angle * 0.5)

    def spec(
        self,
        receiver: str,
        start_volume_ml: float,
        angular_speed_deg_s: float,
        stop_angle_deg: float,
        hold_s: float,
        particle_radius_m: float | None = None,
        map_cell_radii: float | None = None,
    ) -> PourSpec:
        """One pour in this container's pool scene (its particle size, receiver placement and angle range)."""
        return PourSpec(
            container=self.container,
            receiver=receiver,
            start_volume_ml=start_volume_ml,
            angular_speed_deg_s=angular_speed_deg_s,
            stop_angle_deg=stop_angle_deg,
            hold_s=hold_s,
            particle_radius_m=particle_radius_m or self.particle_radius_m,
            max_angle_deg=self.placement_max_angle_deg,
            landing_offset_m=self.landing_offset_m,
            seeding=self.seeding,
            map_cell_radii=map_cell_radii or PourSpec.map_cell_radii,
        )


# The paper's ranges: flask start 15-145 mL, stop 2-50 deg; bottle start 50-500 mL, stop 20-90 deg; hold 0.2-1.8 s.
# Ours are the paper's except the bottle's holds (below).
# Angular speed: the paper's 0.03 rad/s (1.7 deg/s) makes every pour minutes of simulated time; a UR5e turns its
# wrist at 180 deg/s, so speed is chosen for simulation cost: 10 deg/s for the flask, 15 deg/s for the bottle, whose
# angles are larger. Landing offsets (receiver opening centre beyond the exit point) come from pilot pours with the
# water-viscosity fluid: where the stream crosses the receiver's rim height (the pilot pours' figures: CHANGELOG.md).
# The flask's thin stream runs down its lip; the bottle's low flows land a little further out, and a full-bore
# stream is thrown well past them. The receiver sits under the low flows that media volumes of 30-60 mL need;
# gushing pours spill, and the planner's spill term keeps away from them. Bottle holds reach 4 s (the paper: 1.8 s):
# with the paper's holds a pour either delivered too little or gushed, and the longer holds let the planner deliver
# 30-60 mL by holding just past the angle where the flow starts rather than by tipping further.
# The offsets live in the catalogue (``pour_landing_offset_m``), where the twin reads them too.
# The bottle's 20-90 deg (the paper's range, in its own angle convention) starts past the flow onset of every start
# volume above ~100 mL in ours (onset from the catalogue geometry: 500 mL 0.7 deg, 400 mL 5.2, 300 mL 9.8,
# 200 mL 14.6, 100 mL 19.3), so most of those pours gush. "Gibco_500mL@onset" sweeps the stop angle from 1 deg before
# to 16 deg past each start volume's onset instead, in the same scene (receiver placed for up to 90 deg), where the
# 5-100 mL a media change asks for are poured; the pool's bottle pours after the first 187 come from it.
# Seeding (labpour.planner.sim.scene.SEEDING_MODES): the bottle's liquid starts at the catalogue's level. The
# flask's pours still use "count": at 2.5 mm particles its 15 mL (a layer 3 mm deep at the start tilt) covers no
# lattice point of the cavity shrunk by 1.6 r, so "level" needs smaller particles or a thinner shell there.
DESIGNS = {
    "Cell_Flask_160mL": ContainerDesign(
        "Cell_Flask_160mL",
        Range(15, 145),
        Range(2, 50),
        Range(0.2, 1.8),
        10.0,
        0.0025,
        get_container("Cell_Flask_160mL").pour_landing_offset_m,
        seeding="count",
    ),
    "Gibco_500mL": ContainerDesign(
        "Gibco_500mL",
        Range(50, 500),
        Range(20, 90),
        Range(0.2, 4.0),
        15.0,
        0.003,
        get_container("Gibco_500mL").pour_landing_offset_m,
        seed_offset=1,
    ),
    "Gibco_500mL@onset": ContainerDesign(
        "Gibco_500mL",
        Range(50, 500),
        Range(-1, 16),
        Range(0.2, 4.0),
        15.0,
        0.003,
        get_container("Gibco_500mL").pour_landing_offset_m,
        seed_offset=2,
        onset_relative=True,
        scene_max_angle_deg=90.0,
    ),
}


@dataclass(frozen=True)
class SweepConfig:
    containers: tuple[str, ...] = ("Cell_Flask_160mL", "Gibco_500mL@onset")  # names of DESIGNS
    receiver: str = DEFAULT_RECEIVER
    per_container: int = 512
    seed: int = 7
    # Coarse overrides for quick checks (tests, benchmarks); None keeps each container's design values.
    particle_radius_m: float | None = None
    angular_speed_deg_s: float | None = None
    map_cell_radii: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "containers": list(self.containers),
            "receiver": self.receiver,
            "per_container": self.per_container,
            "seed": self.seed,
            "overrides": {
                "particle_radius_m": self.particle_radius_m,
                "angular_speed_deg_s": self.angular_speed_deg_s,
                "map_cell_radii": self.map_cell_radii,
            },
            "design": "scrambled Sobol over (start volume, stop angle, hold) per design, interleaved",
            # Every design, not only this run's: a pool holds the pours of earlier runs' designs too.
            "ranges": {
                name: {
                    "container": d.container,
                    "start_volume_ml": [d.start_volume_ml.low, d.start_volume_ml.high],
                    "stop_angle_deg": [d.stop_angle_deg.low, d.stop_angle_deg.high],
                    "stop_angle_from": "flow onset" if d.onset_relative else "start tilt",
                    "scene_max_angle_deg": d.placement_max_angle_deg,
                    "hold_s": [d.hold_s.low, d.hold_s.high],
                    "angular_speed_deg_s": d.angular_speed_deg_s,
                    "particle_radius_m": d.particle_radius_m,
                    "landing_offset_m": d.landing_offset_m,
                    "seeding": d.seeding,
                }
                for name, d in DESIGNS.items()
            },
        }


def design_lists(config: SweepConfig) -> list[list[PourSpec]]:
    """Each design's pours in its Sobol order."""
    per: list[list[PourSpec]] = []
    for name in config.containers:
        d = DESIGNS[name]
        sobol = qmc.Sobol(d=3, scramble=True, seed=config.seed + d.seed_offset)
        m = max(1, math.ceil(math.log2(config.per_container)))
        u = sobol.random_base2(m)[: config.per_container]
        specs = []
        for row in u:
            start = d.start_volume_ml.at(row[0], 1.0)
            specs.append(
                d.spec(
                    config.receiver,
                    start,
                    config.angular_speed_deg_s or d.angular_speed_deg_s,
                    d.stop_angle_at(start, row[1]),
                    d.hold_s.at(row[2], 0.1),
                    config.particle_radius_m,
                    config.map_cell_radii,
                )
            )
        per.append(specs)
    return per


def interleave(per: list[list[PourSpec]]) -> list[PourSpec]:
    """One pour of each list in turn, each point once (rounding can repeat a point)."""
    out: list[PourSpec] = []
    seen: set[tuple[Any, ...]] = set()
    for i in range(max((len(p) for p in per), default=0)):
        for p in per:
            if i < len(p) and p[i].key() not in seen:
                seen.add(p[i].key())
                out.append(p[i])
    return out


def design(config: SweepConfig) -> list[PourSpec]:
    """Every pour of the sweep, in the order a fresh sweep runs them."""
    return interleave(design_lists(config))


def record_key(rec: dict[str, Any]) -> tuple[Any, ...]:
    return (
        rec["container"],
        rec["receiver"],
        round(rec["requested_start_volume_ml"], 3),
        round(rec["angular_speed_deg_s"], 4),
        round(rec["stop_angle_deg"], 4),
        round(rec["hold_s"], 4),
        round(rec["particle_radius_m"], 6),
        rec.get("seeding", UNRECORDED_SEEDING),
    )


def read_records(path: Path) -> list[dict[str, Any]]:
    """Complete JSON lines of a results file (a line cut off by a kill is ignored)."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def file_hash(path: Path) -> str:
    h = hashlib.sha256()
    if path.exists():
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


Runner = Callable[[PourSpec], dict[str, Any]]


def local_runner(cache_root: Path) -> Runner:
    return lambda spec: run_pour_subprocess(spec, cache_root=cache_root)


def ray_map(address: str, specs: Iterable[PourSpec], cache_root: Path, workers: int) -> Iterator[dict[str, Any]]:
    """Run pours as Ray tasks on the cluster at ``address``; ``'local'`` starts a private single-node Ray with
    ``workers`` CPUs (used by the tests: Ray 2.5x removed the old in-process ``local_mode``)."""
    import ray

    if address == "local":
        ray.init(num_cpus=max(1, workers), include_dashboard=False, ignore_reinit_error=True, log_to_driver=False)
    else:
        ray.init(address=address, ignore_reinit_error=True)

    @ray.remote(num_cpus=1)  # type: ignore[untyped-decorator]
    def one(spec_dict: dict[str, Any], cache: str) -> dict[str, Any]:
        return run_pour_subprocess(PourSpec(**spec_dict), cache_root=Path(cache))

    pending: list[Any] = []
    queue = list(specs)
    try:
        while queue or pending:
            while queue and len(pending) < max(1, workers):
                pending.append(one.remote(queue.pop(0).as_dict(), str(cache_root)))
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                yield ray.get(ref)
    finally:
        ray.shutdown()


class Sweep:
    def __init__(
        self,
        out: Path,
        config: SweepConfig,
        workers: int = 1,
        runner: Runner | None = None,
        ray_address: str | None = None,
        log: Callable[[str], None] | None = None,
    ) -> None:
        self.out = out
        self.config = config
        self.workers = max(1, workers)
        self.ray_address = ray_address
        self.out.mkdir(parents=True, exist_ok=True)
        self.cache_root = out / "mesh-cache"
        self.cache_root.mkdir(exist_ok=True)
        self.runner = runner or local_runner(self.cache_root)
        self.results = out / "pours.jsonl"
        self.lock = threading.Lock()
        self._log = log

    def log(self, text: str) -> None:
        line = f"{time.strftime('%Y-%m-%dT%H:%M:%S')} {text}"
        print(line, file=sys.stderr, flush=True)
        with (self.out / "progress.log").open("a", encoding="utf-8") as fh:
            fh.write(line + "\n")
        if self._log:
            self._log(line)

    def pending(self, limit: int | None = None) -> tuple[list[PourSpec], int]:
        done = {record_key(r) for r in read_records(self.results)}
        # Each design's own remaining pours, interleaved: a design that is further along does not wait for the others.
        todo = interleave([[s for s in specs if s.key() not in done] for specs in design_lists(self.config)])
        return (todo if limit is None else todo[:limit]), len(done)

    def _store(self, *recs: dict[str, Any]) -> None:
        """Append finished pours to the results file (flushed to disk) and update the manifest, once for them all
        (the manifest reads the whole results file)."""
        with self.lock:
            with self.results.open("a", encoding="utf-8") as fh:
                fh.write("".join(json.dumps(rec) + "\n" for rec in recs))
                fh.flush()
                os.fsync(fh.fileno())
            self.write_manifest()

    def write_manifest(self) -> dict[str, Any]:
        recs = read_records(self.results)
        per = {c: sum(1 for r in recs if r["container"] == c) for c in sorted({r["container"] for r in recs})}
        wall = sum(r["wall_s"] for r in recs)
        manifest = {
            "engine": engine_version(),
            "method": "DFSPH, volume-map boundaries (Bender 2019), implicit viscosity (Takahashi 2015) at water's "
            "1e-6 m²/s, headless",
            "sweep": self.config.as_dict(),
            "pours": len(recs),
            "pours_per_container": per,
            "pour_wall_s_total": round(wall, 1),
            "results_file": self.results.name,
            "results_sha256_16": file_hash(self.results),
            "scene": {
                "receiver_rule": "upright receiver, opening centre the container's measured landing offset beyond "
                "the exit point, rim just below the lowest point of the pouring container",
                "omp_threads_per_pour": 1,
            },
            "updated": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        (self.out / "manifest.json").write_text(json.dumps(manifest, indent=2), encoding="utf-8")
        return manifest

    def continue_from(self, pool_dir: Path) -> int:
        """Seed the results file with an exported pool's pours (``pours.csv`` and ``curves.npz``) that it lacks,
        so a sweep continues the shipped pool on a machine that never ran the sweep. Returns how many were added."""
        pool = Pool.load(pool_dir)
        done = {record_key(r) for r in read_records(self.results)}
        added: list[dict[str, Any]] = []
        for i, row in enumerate(pool.rows):
            rec: dict[str, Any] = {k: (int(v) if k in ("particles", "threads") else v) for k, v in row.items()}
            if record_key(rec) in done:
                continue
            curve = pool.curve(i)
            rec["curve_t_s"] = curve[0].tolist() if curve else []
            rec["curve_received_ml"] = curve[1].tolist() if curve else []
            rec["continued_from"] = pool_dir.as_posix()
            added.append(rec)
            done.add(record_key(rec))
        if added:
            self._store(*added)
        self.log(f"sweep: {len(added)} pours taken over from {pool_dir.as_posix()} ({len(pool.rows)} rows there)")
        return len(added)

    def run(self, limit: int | None = None) -> int:
        todo, already = self.pending(limit)
        total = already + len(todo)
        self.log(
            f"sweep: {already} pours already done, {len(todo)} to run ({self.workers} workers"
            f"{', ray ' + self.ray_address if self.ray_address else ''})"
        )
        started = time.time()
        finished = 0

        def report(rec: dict[str, Any]) -> None:
            nonlocal finished
            finished += 1
            rate = finished / max(1e-9, time.time() - started) * 3600
            self.log(
                f"pour {already + finished}/{total}: {rec['container']} V={rec['start_volume_ml']:.1f} mL "
                f"θ={rec['stop_angle_deg']} hold={rec['hold_s']} → received {rec['received_ml']:.1f} "
                f"spilled {rec['spilled_ml']:.1f} mL ({rec['wall_s']:.0f} s wall); {rate:.1f} pours/h"
            )

        if self.ray_address:
            for rec in ray_map(self.ray_address, todo, self.cache_root, self.workers):
                self._store(rec)
                report(rec)
            return finished
        with ThreadPoolExecutor(max_workers=self.workers) as pool:
            queue = list(todo)
            running: dict[Future[dict[str, Any]], PourSpec] = {}
            while queue or running:
                while queue and len(running) < self.workers:
                    spec = queue.pop(0)
                    running[pool.submit(self.runner, spec)] = spec
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                for fut in done:
                    spec = running.pop(fut)
                    try:
                        rec = fut.result()
                    except Exception as exc:  # one failed pour must not end the sweep
                        self.log(f"pour failed and will be retried on the next run: {spec.key()}: {exc}")
                        continue
                    self._store(rec)
                    report(rec)
        self.write_manifest()
        return finished


def export(src: Path, dst: Path) -> dict[str, Any]:
    """Write the shippable pool: ``pours.csv`` (one summary row per pour), ``curves.npz`` and the manifest."""
    recs = read_records(src / "pours.jsonl")
    dst.mkdir(parents=True, exist_ok=True)
    cols = [
        "container",
        "receiver",
        "requested_start_volume_ml",
        "start_volume_ml",
        "particles",
        "particle_volume_ml",
        "angular_speed_deg_s",
        "stop_angle_deg",
        "hold_s",
        "received_ml",
        "spilled_ml",
        "remaining_ml",
        "in_flight_at_stop_ml",
        "settled",
        "particle_radius_m",
        "simulated_s",
        "wall_s",
        "threads",
        "engine",
        "geometry_hash",
        "seeding",
    ]
    lines = [",".join(cols)]
    curves: dict[str, np.ndarray] = {}
    for i, r in enumerate(recs):
        r = {"seeding": UNRECORDED_SEEDING, **r}
        lines.append(",".join(str(r[c]) if not isinstance(r[c], float) else f"{r[c]:.6g}" for c in cols))
        curves[f"t_{i}"] = np.asarray(r["curve_t_s"], dtype=np.float32)
        curves[f"received_{i}"] = np.asarray(r["curve_received_ml"], dtype=np.float32)
    (dst / "pours.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")
    np.savez_compressed(dst / "curves.npz", **curves)  # type: ignore[arg-type]
    manifest: dict[str, Any] = json.loads((src / "manifest.json").read_text(encoding="utf-8"))
    manifest["shipped_rows"] = len(recs)
    manifest["pours_csv_sha256_16"] = file_hash(dst / "pours.csv")
    (dst / "manifest.json").write_text(json.dumps(manifest, indent=2), encoding="utf-8")
    return manifest


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m labpour.planner.sim.sweep", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    run = sub.add_parser("run", help="run (or continue) the sweep")
    run.add_argument("--out", type=Path, default=Path("var/planner/pool"))
    run.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    run.add_argument(
        "--ray", metavar="ADDRESS", default=None, help="run on the Ray cluster at ADDRESS ('local': a private single-node Ray)"
    )
    run.add_argument("--limit", type=int, default=None, help="run at most this many pours, then stop")
    run.add_argument("--per-container", type=int, default=SweepConfig.per_container)
    run.add_argument("--containers", default=",".join(SweepConfig.containers))
    run.add_argument("--particle-radius", type=float, default=None, help="override (m), for quick coarse sweeps")
    run.add_argument("--angular-speed", type=float, default=None, help="override (deg/s)")
    run.add_argument("--map-cell-radii", type=float, default=None, help="override: volume-map cell in radii")
    run.add_argument(
        "--continue-from",
        type=Path,
        default=None,
        metavar="POOL_DIR",
        help="first take over the pours of an exported pool (e.g. the shipped one) that --out lacks",
    )
    ex = sub.add_parser("export", help="write the shippable pool (CSV + compressed curves + manifest)")
    ex.add_argument("--out", type=Path, default=Path("var/planner/pool"))
    ex.add_argument("--to", type=Path, required=True)
    args = ap.parse_args(argv)
    if args.cmd == "run":
        cfg = SweepConfig(
            containers=tuple(c for c in args.containers.split(",") if c),
            per_container=args.per_container,
            particle_radius_m=args.particle_radius,
            angular_speed_deg_s=args.angular_speed,
            map_cell_radii=args.map_cell_radii,
        )
        sweep = Sweep(args.out, cfg, workers=args.workers, ray_address=args.ray)
        if args.continue_from is not None:
            sweep.continue_from(args.continue_from)
        sweep.run(limit=args.limit)
    else:
        m = export(args.out, args.to)
        print(json.dumps({"rows": m["shipped_rows"], "to": str(args.to)}))


if __name__ == "__main__":
    main()
