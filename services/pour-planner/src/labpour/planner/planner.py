"""Choosing a pour from the pool: the paper's exhaustive table lookup and a continuous response-surface plan.

Cost of a plan (mL): |simulated start − requested start| + |received − target| + w · spill, with the paper's
w = 0.3. (With w = 1 and a pool in which spill grows faster than the received volume, the cheapest plan is to
pour almost nothing; a hard limit is what ``max_spill_ml`` is for.) The surface plan simulates the requested start
volume exactly, so its first term is zero; the lookup picks the table row with the least cost, as in the
paper's release.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from labpour.planner.pool import Pool, PoolSlice
from labpour.planner.simplex import minimize_bounded
from labpour.planner.surface import (
    CORRECTION_FADE_WEIGHT,
    KNOTS,
    Box,
    MonotoneSurface,
    ResidualCorrection,
    SectionForms,
    StaticPour,
)

FloatArray = NDArray[np.float64]
SPILL_WEIGHT = 0.3
SPILL_PENALTY = 100.0  # mL of cost per mL of predicted spill above max_spill_ml, in the refinement
NEIGHBOURS = 8
EDGE_FRACTION = 0.05  # a request this close (fraction of the covered span) to a range end is "near the edge"
GRID_ANGLES, GRID_HOLDS = 193, 33  # the planning grid over the covered angle/hold box, before refinement
SPARSE_DISTANCE = 0.2  # nearest pool pour farther than this (unit-cube distance): the plan rests on few pours
MIN_POURS = 6


class PlanningError(ValueError):
    """A request the pool cannot answer honestly; ``field`` names the input, ``valid`` the range that works."""

    def __init__(self, field: str, detail: str, valid: list[float] | None = None) -> None:
        super().__init__(detail)
        self.field = field
        self.detail = detail
        self.valid = valid


@dataclass
class Plan:
    method: str
    start_volume_ml: float
    target_volume_ml: float
    stop_angle_deg: float
    hold_s: float
    angular_speed_deg_s: float
    predicted_received_ml: float
    predicted_spill_ml: float
    cost_ml: float
    received_low_ml: float
    received_high_ml: float
    std_ml: float
    neighbours: int
    simulated_start_ml: float
    near_edge: bool
    warnings: list[str] = field(default_factory=list)
    pool_row: int | None = None


class PairModel:
    """Surfaces and lookup table for one (pouring container, receiver) pair. ``hinges=False`` fits both surfaces
    without their excess hinges (``MonotoneSurface.fit``; the planner keeps the default)."""

    def __init__(self, sl: PoolSlice, hinges: bool = True) -> None:
        self.sl = sl
        x = sl.inputs
        self.box = Box(x.min(axis=0), x.max(axis=0))
        static = StaticPour(sl.container, float(self.box.high[1]))
        scale = max(1.0, float(self.box.high[0]))
        # What leaves the container and what misses the receiver each grow with every input; the received volume
        # does not (a steeper or longer pour throws the stream past a narrow opening), so it is their difference.
        poured = sl.received_ml + sl.spilled_ml
        self.poured = MonotoneSurface(self.box, static, scale).fit(x, poured, hinges)
        self.spill = MonotoneSurface(self.box, static, scale).fit(x, sl.spilled_ml, hinges)
        # Each surface corrected by its own residuals near the simulated pours (surface.ResidualCorrection).
        surfaces = self._surfaces(x)
        self.correction = ResidualCorrection(static, self.box, x, np.column_stack([poured, sl.spilled_ml]) - surfaces)
        # No plan is predicted to spill a smaller share of what it pours than any simulation of this pair that poured
        # did (the bottle's stream always wets the outside of its neck: 4-10 % of a gentle pour); the fitted surface
        # alone reaches zero below the data.
        pouring = poured >= 10 * sl.particle_volume_ml
        self.min_spill_share = float((sl.spilled_ml[pouring] / poured[pouring]).min()) if pouring.any() else 0.0
        # The uncertainty comes from residuals of predictions that did not see the pour itself.
        loo = surfaces + self.correction.leave_one_out()
        recv_fit, _ = self._corrected(x[:, 0], loo[:, 0], loo[:, 1])
        self.residual = sl.received_ml - recv_fit
        self.speed = float(np.median(sl.speed_deg_s))
        # Fixed for the pair, kept for every plan: the planning grid, its hold basis and the correction's kernel
        # factor in its holds, and the pool in the unit cube (for the neighbourhood).
        self.static = static
        self.unit_inputs = self.box.unit(x)
        self.angle_axis = np.linspace(float(self.box.low[1]), float(self.box.high[1]), GRID_ANGLES)
        self.hold_axis = np.linspace(float(self.box.low[2]), float(self.box.high[2]), GRID_HOLDS)
        self.grid_angles, self.grid_holds = (g.ravel() for g in np.meshgrid(self.angle_axis, self.hold_axis, indexing="ij"))
        self.grid_level_weights = self.correction.level_weights(self.hold_axis)
        # One angle basis serves both surfaces: the one with the hinges (the same quantiles of the pool's volume above
        # the lip for both, kept or dropped by each one's cross-validation) has every function the other has.
        self.basis = self.poured if self.poured.angle_terms() >= self.spill.angle_terms() else self.spill
        self.angle_terms = self.basis.angle_terms()
        self.columns = {name: surf.columns_within(self.basis) for name, surf in (("poured", self.poured), ("spill", self.spill))}
        self.grid_hold_basis = self.basis.hold_basis(self.hold_axis)
        self.grid_angle_ramps = self.basis.angle_basis(float(self.box.high[0]), self.angle_axis)[:, 2 + KNOTS : 2 + 2 * KNOTS]
        # How far a section's estimate of the poured and spilled volume can be from its exact evaluation: each
        # evaluates a surface as a sum of at most 64 terms, each no larger than its coefficient (every feature is a
        # product of three factors of at most 1), with a few roundings per term and one per addition: 128 units in
        # the last place of the coefficients' sum each, 256 for the two. The correction's bound is
        # ResidualCorrection.estimate_error.
        unit = 2.0**-52
        surface_error = np.array([256 * unit * s.scale * float(np.abs(s.fitted_coef()).sum()) for s in (self.poured, self.spill)])
        self.estimate_error = surface_error + self.correction.estimate_error(self.box)

    def objective_margin(self, spill_limited: bool) -> float:
        """A bound on how far a plan's cost from ``StartSection.estimate`` can be from the exact one: poured and
        spilled volume each off by their bound, and through the clipping the spill by both, the received volume by
        the poured one's and the spill's; a spill limit's penalty weighs the spill 100 times. Four times that."""
        poured, spill = (float(e) for e in self.estimate_error)
        spilled = poured + spill
        received = poured + spilled
        return 4.0 * (received + SPILL_WEIGHT * spilled + (SPILL_PENALTY * spilled if spill_limited else 0.0))

    def surface_forms(self, start: float) -> list[FloatArray]:
        """The poured and the spill surface from ``start`` as (angle terms, hold terms) bilinear forms of the angle
        and hold bases (``MonotoneSurface.from_start``)."""
        return [surf.from_start(start, self.angle_terms) for surf in (self.poured, self.spill)]

    def forms_from(self, start: float, forms: list[FloatArray] | None = None) -> FloatArray:
        """(angle terms, 2 · hold terms): ``surface_forms`` side by side."""
        return np.hstack(self.surface_forms(start) if forms is None else forms)

    def grid_angle_basis(self, start: float) -> FloatArray:
        """(grid angles, angle terms) ``MonotoneSurface.angle_basis`` of the basis surface on the grid's angles; their
        ramps are the pair's, the volume above the lip the start's."""
        above = self.static(start, self.angle_axis) / self.basis.scale
        ramps = self.grid_angle_ramps
        return np.column_stack(
            [np.ones(len(above)), above, above[:, None] * ramps, ramps, np.maximum(0.0, above[:, None] - self.basis.excess_knots)]
        )

    @property
    def plannable(self) -> bool:
        return len(self.sl) >= MIN_POURS

    def covered(self) -> dict[str, list[float]]:
        r = self.sl.ranges()
        return {k: [round(v[0], 3), round(v[1], 3)] for k, v in r.items()}

    def predict_rows(self, x: FloatArray, correction: bool = True) -> tuple[FloatArray, FloatArray]:
        """(received, spilled) mL at rows of (start volume, stop angle, hold); ``correction=False``: from the
        surfaces alone, without the residual correction (plans always use it)."""
        surfaces = self._surfaces(x)
        corrected = surfaces + self.correction(x) if correction else surfaces
        return self._corrected(x[:, 0], corrected[:, 0], corrected[:, 1])

    def _surfaces(self, x: FloatArray) -> FloatArray:
        """(n, 2): the poured and spill surfaces at rows ``x``, uncorrected."""
        return np.column_stack([self.poured(x), self.spill(x)])

    def _corrected(self, start: FloatArray | float, poured: FloatArray, spill: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(received, spilled) from corrected poured and spill volumes, within what the start volume and the pair's
        least spill share allow."""
        poured = np.clip(poured, 0.0, start)
        spill = np.minimum(np.maximum(spill, self.min_spill_share * poured), poured)
        return poured - spill, spill

    def predict(self, start: float, angle: FloatArray, hold: FloatArray) -> tuple[FloatArray, FloatArray]:
        x = np.column_stack([np.full(np.size(angle), start), np.ravel(angle), np.ravel(hold)])
        return self.predict_rows(x)

    def section(self, start: float, forms: list[FloatArray] | None = None) -> StartSection:
        """Everything a plan from ``start`` evaluates, fixed for that start volume (``forms``: ``surface_forms``,
        where the caller has them)."""
        return StartSection(self, start, forms)

    def planning_grid(
        self, start: float, forms: list[FloatArray] | None = None
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """(angles, holds, received, spilled), ravelled, on the planning grid over the covered angle/hold box: the
        surfaces as the grid's angle basis × their forms from ``start`` × its hold basis, and the correction
        (``ResidualCorrection.on_grid``)."""
        by_angle = self.grid_angle_basis(start) @ self.forms_from(start, forms)  # (angles, surface × hold terms)
        surfaces = (by_angle.reshape(2 * GRID_ANGLES, -1) @ self.grid_hold_basis.T).reshape(GRID_ANGLES, 2, GRID_HOLDS)
        correction = self.correction.on_grid(start, self.angle_axis, self.hold_axis, self.grid_level_weights)
        poured, spill = (surfaces[:, k, :].ravel() + correction[:, k] for k in (0, 1))
        recv, spill = self._corrected(start, poured, spill)
        return self.grid_angles, self.grid_holds, recv, spill

    def neighbourhood(self, start: float, angle: float, hold: float) -> tuple[int, float, float, int]:
        """(count, residual std, distance of the nearest, pool row of the nearest) of the pool pours nearest to
        a plan, in the unit cube of the covered ranges."""
        u = self.box.unit(np.array([start, angle, hold]))[0]
        d = np.linalg.norm(self.unit_inputs - u, axis=1)
        k = min(NEIGHBOURS, len(d))
        idx = np.argsort(d)[:k]
        std = float(np.sqrt(np.mean(self.residual[idx] ** 2)))
        return k, max(std, self.sl.particle_volume_ml), float(d[idx[0]]), self.sl.rows[int(idx[0])]

    def local_angle_range(self, start: float) -> tuple[float, float]:
        """Stop angles the pool simulated from start volumes within a tenth of the start range of ``start``
        (a design relative to the flow onset covers different angles at different volumes)."""
        width = 0.1 * float(self.box.high[0] - self.box.low[0])
        near = np.abs(self.sl.start_ml - start) <= width
        angles = self.sl.angle_deg[near] if near.sum() >= 2 else self.sl.angle_deg
        return float(angles.min()), float(angles.max())

    def check_start(self, start: float) -> None:
        lo, hi = float(self.box.low[0]), float(self.box.high[0])
        if not lo <= start <= hi:
            raise PlanningError(
                "body.start_volume_ml",
                f"start volume {start:g} mL is outside the simulated range "
                f"{lo:g}–{hi:g} mL for {self.sl.container} → {self.sl.receiver}",
                [lo, hi],
            )

    def _finish(
        self,
        method: str,
        start: float,
        target: float,
        angle: float,
        hold: float,
        recv: float,
        spill: float,
        cost: float,
        sim_start: float,
        row: int | None,
    ) -> Plan:
        k, std, nearest, nearest_row = self.neighbourhood(start, angle, hold)
        warnings = []
        span = self.box.high - self.box.low
        u = self.box.unit(np.array([start, angle, hold]))[0]
        near = False
        # start volume and hold against the whole pool; the stop angle below, against the angles simulated from
        # about this start volume (they depend on it)
        for i, name in ((0, "start volume"), (2, "hold time")):
            if span[i] > 0 and (u[i] < EDGE_FRACTION or u[i] > 1 - EDGE_FRACTION):
                near = True
                warnings.append(f"{name} is at the edge of the simulated range ({self.box.low[i]:g}–{self.box.high[i]:g})")
        a_lo, a_hi = self.local_angle_range(start)
        margin = EDGE_FRACTION * (a_hi - a_lo)
        if a_hi > a_lo and not a_lo + margin <= angle <= a_hi - margin:
            near = True
            warnings.append(
                f"stop angle is at the edge of the angles simulated from about this start volume ({a_lo:g}–{a_hi:g}°)"
            )
        if nearest > SPARSE_DISTANCE:
            near = True
            warnings.append(
                f"few simulations near this plan (nearest at {nearest:.2f} of the range); the prediction is uncertain"
            )
        if abs(recv - target) > max(2.0, 2 * std):
            warnings.append(f"the closest plan found delivers {recv:.1f} mL, not {target:g} mL")
        return Plan(
            method,
            start,
            target,
            float(angle),
            float(hold),
            self.speed,
            float(recv),
            float(spill),
            float(cost),
            max(0.0, recv - 2 * std),
            recv + 2 * std,
            std,
            k,
            sim_start,
            near,
            warnings,
            row if row is not None else nearest_row,
        )

    def plan_surface(self, start: float, target: float, max_spill: float | None) -> Plan:
        self.check_start(start)
        a_lo, a_hi = float(self.box.low[1]), float(self.box.high[1])
        h_lo, h_hi = float(self.box.low[2]), float(self.box.high[2])
        forms = self.surface_forms(start)
        angles, holds, recv, spill = self.planning_grid(start, forms)
        cost = np.abs(recv - target) + SPILL_WEIGHT * spill
        feasible = np.ones_like(cost, dtype=bool) if max_spill is None else spill <= max_spill
        if not feasible.any():
            raise PlanningError(
                "body.max_spill_ml",
                f"every plan is predicted to spill more than {max_spill:g} mL; the least is {spill.min():.2f} mL",
                [float(spill.min()), float(start)],
            )
        reach_hi = float(recv[feasible].max())
        slack = max(2.0, self.sl.particle_volume_ml)
        if target > reach_hi + slack and max_spill is not None and target <= float(recv.max()) + slack:
            # reachable, but not within the spill limit: the limit is what the caller has to change
            raise PlanningError(
                "body.max_spill_ml",
                f"with at most {max_spill:g} mL spill the simulations deliver at "
                f"most {reach_hi:.1f} mL from {start:g} mL, not {target:g} mL (up to "
                f"{float(recv.max()):.1f} mL without the limit)",
                [float(spill.min()), float(start)],
            )
        if target > reach_hi + slack:
            raise PlanningError(
                "body.target_volume_ml",
                f"target {target:g} mL is more than the simulations deliver from {start:g} mL (at most {reach_hi:.1f} mL)",
                [0.0, round(reach_hi, 2)],
            )
        best = int(np.argmin(np.where(feasible, cost, np.inf)))
        a0, h0 = float(angles[best]), float(holds[best])

        section = self.section(start, forms)

        def plan_cost(r: float, s: float) -> float:
            pen = 0.0 if max_spill is None else max(0.0, s - max_spill) * SPILL_PENALTY
            return abs(r - target) + SPILL_WEIGHT * s + pen

        def objective(angle: float, hold: float) -> float:
            return plan_cost(*section.at(angle, hold))

        def estimate(angle: float, hold: float) -> float:
            return plan_cost(*section.estimate(angle, hold))

        # The refinement's path depends on its comparisons alone; the estimate decides those it can tell apart
        # (nearly all) and the exact evaluation the rest, so the plan is the exact evaluation's.
        (a1, h1), best_cost = minimize_bounded(
            objective,
            (a0, h0),
            ((a_lo, a_hi), (h_lo, h_hi)),
            xatol=1e-3,
            fatol=1e-4,
            estimate=estimate,
            margin=self.objective_margin(max_spill is not None),
        )
        if best_cost > objective(a0, h0):
            a1, h1 = a0, h0
        r1, s1 = section.at(a1, h1)
        return self._finish("surface", start, target, a1, h1, r1, s1, abs(r1 - target) + SPILL_WEIGHT * s1, start, None)

    def grid_costs(self, start: float, targets: FloatArray) -> FloatArray:
        """Least surface cost for many targets from one start volume, on the planning grid (no refinement)."""
        _, _, recv, spill = self.planning_grid(start)
        return np.asarray((np.abs(recv[None, :] - targets[:, None]) + SPILL_WEIGHT * spill[None, :]).min(axis=1))

    def lookup_costs(self, start: float, targets: FloatArray) -> FloatArray:
        sl = self.sl
        base = np.abs(sl.start_ml - start) + SPILL_WEIGHT * sl.spilled_ml
        return np.asarray((base[None, :] + np.abs(sl.received_ml[None, :] - targets[:, None])).min(axis=1))

    def plan_lookup(self, start: float, target: float, max_spill: float | None) -> Plan:
        self.check_start(start)
        sl = self.sl
        cost = np.abs(sl.start_ml - start) + np.abs(sl.received_ml - target) + SPILL_WEIGHT * sl.spilled_ml
        ok = np.ones(len(sl), dtype=bool) if max_spill is None else sl.spilled_ml <= max_spill
        if not ok.any():
            raise PlanningError(
                "body.max_spill_ml",
                f"every simulated pour spilled more than {max_spill:g} mL; the least is {sl.spilled_ml.min():.2f} mL",
                [float(sl.spilled_ml.min()), start],
            )
        i = int(np.argmin(np.where(ok, cost, np.inf)))
        plan = self._finish(
            "lookup",
            start,
            target,
            float(sl.angle_deg[i]),
            float(sl.hold_s[i]),
            float(sl.received_ml[i]),
            float(sl.spilled_ml[i]),
            float(cost[i]),
            float(sl.start_ml[i]),
            sl.rows[i],
        )
        if abs(sl.start_ml[i] - start) > max(5.0, 0.05 * start):
            plan.warnings.append(f"the chosen simulation started with {sl.start_ml[i]:.1f} mL, not {start:g} mL")
        return plan


class StartSection:
    """A pair's prediction of single plans from one start volume, as ``PairModel.predict`` makes it, number for
    number, without its arrays: the refinement evaluates about a hundred plans from the same start, and compares
    points a rounding apart (a different last bit there takes it down another path), so each is the row-by-row
    evaluation's arithmetic: the same products in the same order, the same matrix products. Fixed for the start:
    the surfaces' start factors and the correction's onset (``ResidualCorrection.at_start``); per point the bases
    are plain floats and the features three products of small arrays. ``estimate`` is within a bound of it
    (``PairModel.estimate_error``) for a fraction of the cost: one product for the kernel and both surfaces."""

    def __init__(self, model: PairModel, start: float, forms: list[FloatArray] | None = None) -> None:
        """``forms``: ``model.surface_forms(start)``, where the caller has them."""
        self.start = start
        self.min_spill_share = model.min_spill_share
        self.correction_at = model.correction.at_start(start)
        basis = model.basis
        _, angle_index, hold_index = basis.column_bases()
        # indices into ``bases``: the angle basis first, then the hold basis
        self.angle_index, self.hold_index = angle_index, hold_index + model.angle_terms
        self.by_start = basis.start_factors_at(start)
        self.excess_at, self.scale = model.static.at, basis.scale
        self.knots = [float(k) for k in basis.excess_knots]
        (_, self.angle_low, self.hold_low), (_, self.angle_span, self.hold_span) = (
            [float(v) for v in basis.box.low],
            [float(v) for v in basis.unit_span],
        )
        self._exact: dict[tuple[float, float], tuple[float, float]] = {}
        # The estimate: the correction's kernel (ResidualCorrection.estimate_at_start) and the surfaces (SectionForms)
        # in one product, of their rows side by side with one vector: the kernel's weights, then a block of terms
        # per cell of the surfaces, zero but for the point's cell.
        self.kernel = kernel = model.correction.estimate_at_start(start)
        self.forms = SectionForms(model.surface_forms(start) if forms is None else forms, self.knots)
        pours = kernel.exponent_rows.shape[1]
        sums, surfaces = kernel.sums_of.shape[0], self.forms.coefficients.shape[0]
        self.estimate_rows = np.zeros((sums + surfaces, pours + self.forms.coefficients.shape[1]))
        self.estimate_rows[:sums, :pours] = kernel.sums_of
        self.estimate_rows[sums:, pours:] = self.forms.coefficients
        self.estimate_vector = np.zeros(self.estimate_rows.shape[1])
        self.kernel_weights = self.estimate_vector[:pours]
        self.kernel_query = np.zeros(4)
        cell_columns = self.forms.monomials
        self.cell_terms = [
            self.estimate_vector[pours + c * cell_columns : pours + (c + 1) * cell_columns] for c in range(KNOTS * KNOTS)
        ]
        self.cell = 0
        width = len(basis.column_bases()[0])
        # (coefficients, scale, columns among the basis surface's features or None for all of them) of each surface
        self.surfaces = [
            (surf.fitted_coef(), surf.scale, None if len(cols) == width else cols)
            for surf, cols in ((model.poured, model.columns["poured"]), (model.spill, model.columns["spill"]))
        ]

    def bases(self, angle: float, hold: float) -> list[float]:
        """The angle basis (``angle_terms`` functions) and the hold basis of one point, one after the other, in plain
        floats: ``MonotoneSurface._angle_basis`` and ``_hold_basis`` of the row, the same operations (the clipping
        written out: ``min(max(x, 0), 1)`` for every x, the sign of a zero included)."""
        s = self.excess_at(self.start, angle) / self.scale
        u = (angle - self.angle_low) / self.angle_span
        u = 0.0 if u < 0.0 else (1.0 if u > 1.0 else u)
        ra = [0.0 if (r := (u - o) * KNOTS) < 0.0 else (1.0 if r > 1.0 else r) for o in RAMP_OFFSETS]
        u = (hold - self.hold_low) / self.hold_span
        u = 0.0 if u < 0.0 else (1.0 if u > 1.0 else u)
        rh = [0.0 if (r := (u - o) * KNOTS) < 0.0 else (1.0 if r > 1.0 else r) for o in RAMP_OFFSETS]
        return [1.0, s, *[s * r for r in ra], *ra, *[d if (d := s - k) > 0.0 else 0.0 for k in self.knots], 1.0, *rh]

    def at(self, angle: float, hold: float) -> tuple[float, float]:
        """(received, spilled) mL of one plan: ``MonotoneSurface.features`` of the row, the surfaces, the correction
        and ``PairModel._corrected``, written out. Kept by point: the refinement's last comparisons and its answer
        look at the same points again."""
        known = self._exact.get((angle, hold))
        if known is None:
            known = self._exact[(angle, hold)] = self._at(angle, hold)
        return known

    def _at(self, angle: float, hold: float) -> tuple[float, float]:
        bases = np.array(self.bases(angle, hold))
        features = (self.by_start * bases[self.angle_index]) * bases[self.hold_index]
        correction = self.correction_at(angle, hold)
        (poured_coef, poured_scale, poured_cols), (spill_coef, spill_scale, spill_cols) = self.surfaces
        poured_features = features if poured_cols is None else features[poured_cols]
        spill_features = features if spill_cols is None else features[spill_cols]
        poured = float(poured_features @ poured_coef) * poured_scale + correction[0]
        spill = float(spill_features @ spill_coef) * spill_scale + correction[1]
        return self._received_spilled(poured, spill)

    def estimate(self, angle: float, hold: float) -> tuple[float, float]:
        """``at`` within ``PairModel.estimate_error`` (of the poured and spilled volume), at a fraction of its cost:
        the surfaces as ``SectionForms``, the correction as ``ResidualCorrection.estimate_at_start``."""
        self.kernel.weights(angle, hold, self.kernel_weights, self.kernel_query)
        u_angle = (angle - self.angle_low) / self.angle_span
        u_hold = (hold - self.hold_low) / self.hold_span
        cell, f, monomials = self.forms.terms(
            self.excess_at(self.start, angle) / self.scale,
            0.0 if u_angle < 0.0 else (1.0 if u_angle > 1.0 else u_angle),
            0.0 if u_hold < 0.0 else (1.0 if u_hold > 1.0 else u_hold),
        )
        if cell != self.cell:
            self.cell_terms[self.cell].fill(0.0)
            self.cell = cell
        self.cell_terms[cell][:] = monomials
        # the correction's sums and weight, then each surface's base and slope (SectionForms)
        poured_total, spill_total, weight, poured, spill, poured_slope, spill_slope = (
            self.estimate_rows @ self.estimate_vector
        ).tolist()
        weight += CORRECTION_FADE_WEIGHT
        return self._received_spilled(
            poured + f * poured_slope + poured_total / weight, spill + f * spill_slope + spill_total / weight
        )

    def _received_spilled(self, poured: float, spill: float) -> tuple[float, float]:
        """``PairModel._corrected`` of one point: ``min(max(...))`` written out."""
        poured = 0.0 if poured < 0.0 else (self.start if self.start < poured else poured)
        least = self.min_spill_share * poured
        spill = least if least > spill else spill
        spill = poured if poured < spill else spill
        return poured - spill, spill


RAMP_OFFSETS = tuple(j / KNOTS for j in range(KNOTS))  # where each ramp of the unit interval starts (surface._ramps)


class Planner:
    def __init__(self, pool: Pool) -> None:
        self.pool = pool
        self.models: dict[tuple[str, str], PairModel] = {}
        for c, r in pool.pairs():
            sl = pool.slice(c, r)
            if sl is not None and len(sl) >= MIN_POURS:
                self.models[(c, r)] = PairModel(sl)

    def model(self, container: str, receiver: str) -> PairModel:
        m = self.models.get((container, receiver))
        if m is None:
            pairs = ", ".join(f"{c} → {r}" for c, r in self.models) or "none"
            raise PlanningError(
                "body.container", f"no simulations of {container} pouring into {receiver}; plannable pairs: {pairs}"
            )
        return m

    def plan(self, container: str, receiver: str, start: float, target: float, max_spill: float | None, method: str) -> Plan:
        m = self.model(container, receiver)
        if method == "lookup":
            return m.plan_lookup(start, target, max_spill)
        return m.plan_surface(start, target, max_spill)


def angle_rad(deg: float) -> float:
    return math.radians(deg)
