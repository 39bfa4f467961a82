"""The twin's pour model: a reduced physical model on the catalogue's geometry.

Model (per 2 ms controller step):
- the container holds at most ``retained_volume_ml(tilt)`` (catalogue: free surface through the exit
  lip); the excess stands as a head ``h`` above the lip: the height of the free surface that holds the
  whole volume at that tilt (tabulated from the catalogue's ``interior_volume_ml``);
- it leaves over the lip as a weir: ``Q = C_d · 2/3 · √(2g) · b · h^1.5`` with ``b`` the lip width
  (the opening's diameter times a width factor); ``C_d`` lumps the nappe's contraction and the neck's
  resistance; the flow is scaled by the fill ``(V / capacity)^k``: the particle simulations pour faster
  from a fuller container than the static head explains (the liquid's momentum as a full body tips
  towards the lip), and a weir with one ``C_d`` poured 25 % too little from a full bottle and 30 % too
  much from a nearly empty one; ``k`` is fitted with ``C_d`` (lumped, not derived; 0 is the plain weir);
- nothing flows until the surface stands ``h_0`` above the lip, and the weir sees ``h − h_0``: the particle
  simulations pour nothing a few degrees past the catalogue's onset (their liquid keeps about a particle's
  size from the walls and must rise over the lip by as much; a real liquid's meniscus holds it back by a
  few mm too); ``h_0`` is fitted with ``C_d`` and ``k`` (0: the flow starts at the catalogue's onset);
- at low flow part of it clings to the lip and runs down the outside of the source (``exp(-Q / Q_dribble)``
  of it): a share stays on the wall (lost), the rest drips straight down from the exit point; the rest
  falls as a stream, leaving the crest horizontally at ``k_throw · √(2 g h)`` and landing after the fall
  to the receiver's opening, spread with σ; what lands inside the receiver's opening radius is received,
  the rest spilled;
- a receiver filled past its brim volume overflows (spilled).

Nominal values per pouring container come from ``data/pour_calibration.toml``, fitted to the planner's
particle simulations by ``labpour.gateway.calibrate_pour``; other containers use the defaults below.
Randomisation (seeded, one draw per pour) around them, so plans meet a world that is not the planner's
model: ``C_d`` ± 20 %, lip width factor ± 15 %, ``Q_dribble`` ×/÷ 1.5 (log-uniform), the wall share
× 1/3 … 5/3, σ ± 50 %, ``k_throw`` ± 20 % (uniform in each range).
"""

from __future__ import annotations

import bisect
import math
import tomllib
from dataclasses import asdict, dataclass, fields, replace
from functools import lru_cache
from importlib import resources
from typing import Any

import numpy as np

from labpour.core.containers import get_container

G = 9.81
TILT_GRID = np.radians(np.arange(0.0, 180.01, 0.5))
TILT_STEP = float(TILT_GRID[1] - TILT_GRID[0])
# Heads above the exit lip (m) at which the excess volume is tabulated; denser where pours run.
HEAD_GRID = np.array([0.0, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.045, 0.07, 0.1, 0.15])
_HEADS = HEAD_GRID.tolist()


@dataclass(frozen=True)
class PourParameters:
    """Nominal or drawn parameters of one pour (see the module's docstring for their roles)."""

    discharge_coefficient: float = 0.62
    fill_flow_exponent: float = 0.0
    onset_head_m: float = 0.0
    lip_width_factor: float = 1.0
    dribble_flow_ml_s: float = 1.5
    dribble_spill_fraction: float = 0.15
    stream_spread_m: float = 0.003
    throw_speed_factor: float = 0.62

    @classmethod
    def nominal(cls, container: str | None = None) -> PourParameters:
        """The calibrated nominal values of ``container`` (``data/pour_calibration.toml``), else the defaults."""
        values = calibration().get("containers", {}).get(container or "", {}).get("parameters", {})
        names = {f.name for f in fields(cls)}
        return cls(**{k: float(v) for k, v in values.items() if k in names})

    @classmethod
    def randomised(cls, rng: np.random.Generator, container: str | None = None) -> PourParameters:
        """One pour's parameters, drawn around the container's nominal values."""
        n = cls.nominal(container)
        return replace(
            n,
            discharge_coefficient=n.discharge_coefficient * rng.uniform(0.8, 1.2),
            lip_width_factor=n.lip_width_factor * rng.uniform(0.85, 1.15),
            dribble_flow_ml_s=n.dribble_flow_ml_s * math.exp(rng.uniform(math.log(1 / 1.5), math.log(1.5))),
            dribble_spill_fraction=n.dribble_spill_fraction * rng.uniform(1 / 3, 5 / 3),
            stream_spread_m=n.stream_spread_m * rng.uniform(0.5, 1.5),
            throw_speed_factor=n.throw_speed_factor * rng.uniform(0.8, 1.2),
        )

    def as_dict(self) -> dict[str, float]:
        return {k: round(v, 6) for k, v in asdict(self).items()}


@lru_cache(maxsize=1)
def calibration() -> dict[str, Any]:
    """The pour model's calibration against the planner's particle simulations (see ``calibrate_pour``)."""
    path = resources.files("labpour.gateway").joinpath("data/pour_calibration.toml")
    return tomllib.loads(path.read_text(encoding="utf-8")) if path.is_file() else {}


def calibrated_rim_drop_m(container: str, receiver: str) -> float | None:
    """How far below the exit point the receiver's rim lay in the simulations the model of ``container`` was
    fitted to, when those poured into ``receiver``; None when it was not calibrated for that pair."""
    scene = calibration().get("containers", {}).get(container, {}).get("scene", {})
    if scene.get("receiver") != receiver or "rim_drop_m" not in scene:
        return None
    return float(scene["rim_drop_m"])


@lru_cache(maxsize=32)
def container_tables(name: str) -> tuple[np.ndarray, list[list[float]], np.ndarray]:
    """Over ``TILT_GRID``: retained volume (mL); per tilt the excess volume (mL) standing at each head of
    ``HEAD_GRID`` above the exit lip (from the catalogue's ``interior_volume_ml``); exit point (container frame)."""
    c = get_container(name)
    retained = np.empty_like(TILT_GRID)
    excess_at_head: list[list[float]] = []
    exits = np.empty((len(TILT_GRID), 3))
    for i, tilt in enumerate(TILT_GRID):
        tilt_f = float(tilt)
        if tilt_f == 0.0:
            tilt_f = 1e-6
        lip = c.liquid_exit_point(tilt_f)
        exits[i] = lip
        up = np.array([-math.sin(tilt_f), 0.0, math.cos(tilt_f)])
        h = float(up @ lip)
        volumes = np.asarray(c.interior_volume_ml(h + HEAD_GRID, tilt_f), dtype=float)
        retained[i] = volumes[0]
        excess_at_head.append(np.maximum.accumulate(volumes - volumes[0]).tolist())
    return retained, excess_at_head, exits


@dataclass
class PourStep:
    out_ml: float
    received_ml: float
    spilled_ml: float


class PourModel:
    """Liquid leaving one container at a time-varying tilt; state kept by the caller (volumes)."""

    def __init__(self, container: str, params: PourParameters) -> None:
        self.container = get_container(container)
        self.params = params
        self.retained, self.excess_at_head, self.exits = container_tables(container)
        self.excess_table = np.array(self.excess_at_head)
        self.lip_width_m = 2 * self.container.opening.radius * params.lip_width_factor
        self.capacity_ml = float(self.container.capacity_ml)

    @staticmethod
    def _tilt_row(tilt: float) -> int:
        """The row of the per-tilt tables (exit points, excess by head) nearest ``tilt``, the last beyond the grid."""
        return min(int(round(abs(tilt) / TILT_STEP)), len(TILT_GRID) - 1)

    @staticmethod
    def _tilt_rows(tilt: np.ndarray) -> np.ndarray:
        """``_tilt_row`` of many tilts (``np.rint`` rounds halves to even, as ``round`` does)."""
        rows: np.ndarray = np.minimum(np.rint(np.abs(tilt) / TILT_STEP).astype(np.int64), len(TILT_GRID) - 1)
        return rows

    def _lookup(self, table: np.ndarray, tilt: float) -> float:
        """Linear interpolation on the 0.5° grid (scalar; np.interp costs more per call at 500 Hz)."""
        x = abs(tilt) / TILT_STEP
        i = int(x)
        if i >= len(table) - 1:
            return float(table[-1])
        f = x - i
        return float(table[i]) * (1.0 - f) + float(table[i + 1]) * f

    def retained_ml(self, tilt: float) -> float:
        return self._lookup(self.retained, tilt)

    def head_m(self, excess_ml: float, tilt: float) -> float:
        """Height of the free surface above the exit lip with ``excess_ml`` above the retained volume."""
        row = self.excess_at_head[self._tilt_row(tilt)]
        k = bisect.bisect_right(row, excess_ml)
        if k >= len(row):  # above the table: the last section's area carries on
            area = (row[-1] - row[-2]) / (_HEADS[-1] - _HEADS[-2])
            return float(_HEADS[-1] + (excess_ml - row[-1]) / max(area, 1e-3))
        span = row[k] - row[k - 1]
        f = 0.0 if span <= 0.0 else (excess_ml - row[k - 1]) / span
        return float(_HEADS[k - 1] + f * (_HEADS[k] - _HEADS[k - 1]))

    def exit_point(self, tilt: float) -> np.ndarray:
        """The lip point liquid leaves over (container frame), from the catalogue at 0.5° steps."""
        return np.asarray(self.exits[self._tilt_row(tilt)])

    def exit_points_many(self, tilt: np.ndarray) -> np.ndarray:
        """``exit_point`` of many tilts at once: ``tilt.shape`` × 3."""
        return np.asarray(self.exits[self._tilt_rows(tilt)])

    def retained_many(self, tilt: np.ndarray) -> np.ndarray:
        """``retained_ml`` of many tilts at once (the same interpolation, as arrays)."""
        x = np.abs(tilt) / TILT_STEP
        i = np.minimum(x.astype(np.int64), len(self.retained) - 1)
        f = x - i
        upper = self.retained[np.minimum(i + 1, len(self.retained) - 1)]
        return np.asarray(np.where(i >= len(self.retained) - 1, self.retained[-1], self.retained[i] * (1.0 - f) + upper * f))

    def head_many(self, excess_ml: np.ndarray, tilt: np.ndarray) -> np.ndarray:
        """``head_m`` of many (excess, tilt) pairs at once (the same table and interpolation, as arrays)."""
        table = self.excess_table[self._tilt_rows(tilt)]
        k = np.count_nonzero(table <= excess_ml[:, None], axis=1)  # bisect_right in each row
        inside = np.minimum(k, len(HEAD_GRID) - 1)
        rows = np.arange(len(excess_ml))
        low, high = table[rows, inside - 1], table[rows, inside]
        span = high - low
        f = np.divide(excess_ml - low, span, out=np.zeros_like(span), where=span > 0.0)
        head = HEAD_GRID[inside - 1] + f * (HEAD_GRID[inside] - HEAD_GRID[inside - 1])
        area = (table[:, -1] - table[:, -2]) / (HEAD_GRID[-1] - HEAD_GRID[-2])
        above = HEAD_GRID[-1] + (excess_ml - table[:, -1]) / np.maximum(area, 1e-3)
        return np.asarray(np.where(k >= len(HEAD_GRID), above, head))

    def step(
        self,
        volume_ml: float,
        tilt: float,
        dt: float,
        exit_world: np.ndarray,
        pour_dir: np.ndarray,
        receiver_centre: np.ndarray | None,
        receiver_radius: float,
    ) -> PourStep:
        excess = volume_ml - self.retained_ml(tilt)
        if excess <= 0.0:
            return PourStep(0.0, 0.0, 0.0)
        head = self.head_m(excess, tilt) - self.params.onset_head_m
        if head <= 0.0:
            return PourStep(0.0, 0.0, 0.0)
        out = self.outflow_ml(_ONE_POUR, volume_ml, excess, head, dt)
        if receiver_centre is None:
            return PourStep(out, 0.0, out)
        received = self.received_ml(_ONE_POUR, out, head, dt, exit_world, pour_dir, receiver_centre, receiver_radius)
        return PourStep(out, received, out - received)

    # The pour law, written once for one pour's floats (``xp`` = ``_ONE_POUR``: the twin's 500 Hz step) and for
    # arrays of many pours that all flow (``xp`` = numpy: the calibration's replay of the pool).

    def outflow_ml(self, xp: Any, volume_ml: Any, excess_ml: Any, head_m: Any, dt: float) -> Any:
        """Volume leaving over the lip in ``dt``: the weir on the head above the onset head, scaled by the fill."""
        q = self.params.discharge_coefficient * (2.0 / 3.0) * math.sqrt(2 * G) * self.lip_width_m * head_m**1.5
        if self.params.fill_flow_exponent:
            q = q * (xp.maximum(volume_ml, 0.0) / self.capacity_ml) ** self.params.fill_flow_exponent
        return xp.minimum(q * 1e6 * dt, excess_ml)

    def received_ml(
        self, xp: Any, out_ml: Any, head_m: Any, dt: float, exit_world: Any, pour_dir: Any, centre: Any, radius: Any
    ) -> Any:
        """Share of ``out_ml`` landing in the receiver's opening (``exit_world``, ``centre``: x, y, z first)."""
        # Low flow clings to the lip and runs down the outside of the source: some of it stays on the
        # wall and is lost, the rest drips straight down from the lip.
        dribble = out_ml * xp.exp(-(out_ml / dt) / self.params.dribble_flow_ml_s)
        lost = dribble * self.params.dribble_spill_fraction
        drip = dribble - lost
        stream = out_ml - dribble
        drop = xp.maximum(exit_world[2] - centre[2], 0.0)
        # The stream leaves the crest horizontally at a share of the head's free-fall speed √(2 g h).
        speed = self.params.throw_speed_factor * xp.sqrt(2 * G * head_m)
        throw = speed * xp.sqrt(2 * drop / G)
        sigma = self.params.stream_spread_m

        def inside(offset: Any) -> Any:
            """Share landing within the opening's radius (a linear ramp over ±σ around the landing point)."""
            miss = xp.hypot(
                exit_world[0] + pour_dir[0] * offset - centre[0],
                exit_world[1] + pour_dir[1] * offset - centre[1],
            )
            return xp.clip((radius - miss) / (2 * sigma) + 0.5, 0.0, 1.0)

        return stream * inside(throw) + drip * inside(0.0)


class _OnePour:
    """math's functions under numpy's names, for the pour law on one pour's floats (numpy's cost more per call)."""

    exp = staticmethod(math.exp)
    sqrt = staticmethod(math.sqrt)
    hypot = staticmethod(math.hypot)
    minimum = staticmethod(min)
    maximum = staticmethod(max)

    @staticmethod
    def clip(value: float, low: float, high: float) -> float:
        return min(max(value, low), high)


_ONE_POUR = _OnePour()
