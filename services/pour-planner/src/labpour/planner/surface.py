"""Monotone response surfaces over (start volume, stop angle, hold time) fitted to the pool.

Physics says the received volume grows with each input: more liquid, a steeper stop angle or a longer hold
never pours less. The surface is a non-negative combination of non-decreasing basis functions (ramps in
each input, their pairwise products, and a quasi-static pour term from the container geometry), fitted by
ridge-regularised non-negative least squares, so it is non-decreasing in every input by construction. Spill
is fitted the same way (a larger, longer or steeper pour never spills less, within the pool's scatter).
"""

from __future__ import annotations

import bisect
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import nnls

from labpour.core.containers import get_container

FloatArray = NDArray[np.float64]
KNOTS = 3
RIDGE = 1e-3
EXCESS_QUANTILES = (0.2, 0.4, 0.6, 0.8)  # of the pool's volumes above the lip, where flow is
# Kernel widths of the residual correction: a tenth of the start range, 3 degrees of stop angle past the flow onset, a
# fifth of the hold range. Chosen by 10-fold cross-validation on the shipped pool (27 combinations of half, once and
# twice these; bench/results/planner_surface_cv.md measures the chosen ones).
CORRECTION_START_FRACTION = 0.1
CORRECTION_PAST_ONSET_DEG = 3.0
CORRECTION_HOLD_FRACTION = 0.2
# A pour's kernel weight at which the correction is half its neighbours' mean residual (at 3.7 widths): far from
# every simulated pour it fades out and the surface alone predicts.
CORRECTION_FADE_WEIGHT = 1e-3


def _ramps(u: FloatArray, k: int = KNOTS) -> FloatArray:
    return np.column_stack([np.clip((u - j / k) * k, 0.0, 1.0) for j in range(k)])


@dataclass
class Box:
    low: FloatArray  # (3,) start ml, angle deg, hold s
    high: FloatArray

    def unit(self, x: FloatArray) -> FloatArray:
        return (np.atleast_2d(x) - self.low) / np.where(self.high > self.low, self.high - self.low, 1.0)


class StaticPour:
    """Volume above the exit lip at an angle: what a very slow pour would deliver (from the catalogue geometry)."""

    def __init__(self, container: str, max_angle_deg: float, points: int = 121) -> None:
        c = get_container(container)
        self.angles = np.linspace(0.0, max(1.0, max_angle_deg), points)
        self.retained = np.array([c.retained_volume_ml(c.pour_start_tilt_rad + math.radians(a)) for a in self.angles])
        self.retained = np.minimum.accumulate(self.retained)  # numerically non-increasing
        self._table = (self.angles.tolist(), self.retained.tolist())

    def __call__(self, start_ml: FloatArray | float, angle_deg: FloatArray) -> FloatArray:
        return np.asarray(np.maximum(0.0, start_ml - np.interp(angle_deg, self.angles, self.retained)))

    def at(self, start_ml: float, angle_deg: float) -> float:
        """``__call__`` at one point, in plain floats (``np.interp``'s interpolation, held at the table's ends)."""
        angles, retained = self._table
        if angle_deg <= angles[0]:
            held = retained[0]
        elif angle_deg >= angles[-1]:
            held = retained[-1]
        else:
            j = bisect.bisect_right(angles, angle_deg) - 1
            held = (retained[j + 1] - retained[j]) / (angles[j + 1] - angles[j]) * (angle_deg - angles[j]) + retained[j]
        return max(0.0, start_ml - held)

    def onset_deg(self, start_ml: float) -> float:
        """The angle at which ``start_ml`` reaches the exit lip (interpolated in the table)."""
        return float(self.onset_degs(np.asarray(start_ml)))

    def onset_degs(self, start_ml: FloatArray) -> FloatArray:
        """``onset_deg`` of many start volumes."""
        return np.interp(start_ml, self.retained[::-1], self.angles[::-1])


# Every feature column is a start factor times an angle basis function times a hold basis function, at most two of
# them other than 1. Start factors: 1, -1, the start ramps. Angle basis: 1, s, s · angle ramps, angle ramps, hinges
# of s (s, the volume above the lip over the scale, depends on the start volume too). Hold basis: 1, the hold ramps.
# Written so, the features of a grid of angles × holds from one start volume are products of the bases on the two
# axes, and those of one plan need no arrays; both are the very numbers a row-by-row evaluation gives.
_RV, _S, _SRA, _RA, _HINGE, _RH = 2, 1, 2, 2 + KNOTS, 2 + 2 * KNOTS, 1


@functools.cache
def _column_bases(n_hinges: int) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp]]:
    """(start factor, angle basis, hold basis) index of every feature column, in the surface's column order."""
    k = range(KNOTS)
    cols = [
        (0, 0, 0),
        (1, 0, 0),
        (0, _S, 0),
        *((0, _S, _RH + j) for j in k),
        *((0, _SRA + j, 0) for j in k),
        *((_RV + j, _S, 0) for j in k),
        *((_RV + j, 0, 0) for j in k),
        *((0, _RA + j, 0) for j in k),
        *((0, 0, _RH + j) for j in k),
    ]
    if n_hinges:
        cols += [(0, _HINGE + m, 0) for m in range(n_hinges)]
        cols += [(0, _HINGE + m, _RH + j) for j in k for m in range(n_hinges)]
    cols += [(_RV + i, _RA + j, 0) for i in k for j in k]
    cols += [(0, _RA + i, _RH + j) for i in k for j in k]
    cols += [(_RV + i, 0, _RH + j) for i in k for j in k]
    iv, ia, ih = (np.array(c, dtype=np.intp) for c in zip(*cols, strict=True))
    return iv, ia, ih


@functools.cache
def _column_triples(n_hinges: int) -> list[tuple[int, int, int]]:
    return list(zip(*(c.tolist() for c in _column_bases(n_hinges)), strict=True))


class MonotoneSurface:
    def __init__(self, box: Box, static: StaticPour, scale_ml: float) -> None:
        self.box = box
        self.static = static
        self.scale = scale_ml
        self.coef: FloatArray | None = None
        self.excess_knots: FloatArray = np.zeros(0)
        self.unit_span = np.where(box.high > box.low, box.high - box.low, 1.0)  # of the covered box, 1 where it is flat

    def _unit(self, i: int, values: FloatArray) -> FloatArray:
        """Input ``i`` (0 start, 1 angle, 2 hold) in the unit interval of the covered box, clipped."""
        return np.asarray(np.clip((np.asarray(values, dtype=np.float64) - self.box.low[i]) / self.unit_span[i], 0.0, 1.0))

    def _unit_at(self, i: int, value: float) -> float:
        return min(max((value - float(self.box.low[i])) / float(self.unit_span[i]), 0.0), 1.0)

    def _start_factors(self, start_ml: FloatArray) -> FloatArray:
        n = len(start_ml)
        return np.column_stack([np.ones(n), -np.ones(n), _ramps(self._unit(0, start_ml))])

    def _angle_basis(self, start_ml: FloatArray, angle_deg: FloatArray) -> FloatArray:
        s = (self.static(start_ml, angle_deg) / self.scale)[:, None]
        ra = _ramps(self._unit(1, angle_deg))
        # Hinges in the volume above the lip: the flow (and a gush's spill) sets in past a head, not in proportion
        # to the angle; each is non-decreasing in start volume and angle, as the excess is.
        return np.hstack([np.ones_like(s), s, s * ra, ra, np.maximum(0.0, s - self.excess_knots[None, :])])

    def _hold_basis(self, hold_s: FloatArray) -> FloatArray:
        return np.column_stack([np.ones(len(hold_s)), _ramps(self._unit(2, hold_s))])

    def features(self, x: FloatArray) -> FloatArray:
        x = np.atleast_2d(np.asarray(x, dtype=np.float64))
        iv, ia, ih = _column_bases(self.excess_knots.size)
        products = self._start_factors(x[:, 0])[:, iv] * self._angle_basis(x[:, 0], x[:, 1])[:, ia]
        # row-major, as a stack of columns is: the product with the coefficients then sums in the same order
        return np.ascontiguousarray(products * self._hold_basis(x[:, 2])[:, ih])

    def angle_terms(self) -> int:
        """How many functions of the angle basis (``_angle_basis``) this surface uses: the hinges come last, so a
        surface without them uses the first ones of a surface with them."""
        return _HINGE + self.excess_knots.size

    def angle_basis(self, start_ml: float, angles_deg: FloatArray) -> FloatArray:
        """(angles, ``angle_terms``) the angle basis at ``angles_deg`` from one start volume."""
        angles = np.asarray(angles_deg, dtype=np.float64)
        return self._angle_basis(np.full(len(angles), start_ml), angles)

    def hold_basis(self, holds_s: FloatArray) -> FloatArray:
        """(holds, 1 + KNOTS) the hold basis at ``holds_s``."""
        return self._hold_basis(np.asarray(holds_s, dtype=np.float64))

    def from_start(self, start_ml: float, angle_terms: int) -> FloatArray:
        """(``angle_terms``, 1 + KNOTS): the surface from one start volume as a bilinear form, value =
        ``angle_basis @ M @ hold_basis`` (mL, the scale included). Every feature column is a start factor times an
        angle basis function times a hold basis function, so from a fixed start the fitted sum over the columns
        is a sum over (angle, hold) basis pairs; rows past this surface's own ``angle_terms`` are zero."""
        _, ia, ih = _column_bases(self.excess_knots.size)
        cell = ia * (1 + KNOTS) + ih
        weights = self.fitted_coef() * self.start_factors_at(start_ml) * self.scale
        form = np.bincount(cell, weights=weights, minlength=angle_terms * (1 + KNOTS)).astype(np.float64)
        return form.reshape(angle_terms, 1 + KNOTS)

    def column_bases(self) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp]]:
        """(start factor, angle basis, hold basis) index of every feature column (``_column_bases``)."""
        return _column_bases(self.excess_knots.size)

    def start_factors_at(self, start_ml: float) -> FloatArray:
        """The start factor of every feature column at one start volume: ``_start_factors`` of one row, in plain
        floats (the same operations, ``np.clip``'s ``min(max(x, 0), 1)`` written out)."""
        u = (start_ml - float(self.box.low[0])) / float(self.unit_span[0])
        u = 0.0 if u < 0.0 else (1.0 if u > 1.0 else u)
        ramps = [0.0 if (r := (u - j / KNOTS) * KNOTS) < 0.0 else (1.0 if r > 1.0 else r) for j in range(KNOTS)]
        return np.array([1.0, -1.0, *ramps])[self.column_bases()[0]]

    def columns_within(self, other: MonotoneSurface) -> NDArray[np.intp]:
        """Where this surface's feature columns are among ``other``'s, whose hinges must be this one's or, if this
        one has none, any: the two then need one feature vector between them."""
        if self.excess_knots.size and not np.array_equal(self.excess_knots, other.excess_knots):
            raise ValueError("the surfaces' hinges differ")
        wide = {c: i for i, c in enumerate(_column_triples(other.excess_knots.size))}
        return np.array([wide[c] for c in _column_triples(self.excess_knots.size)], dtype=np.intp)

    def fit(self, x: FloatArray, y: FloatArray, hinges: bool = True) -> MonotoneSurface:
        """Fit with and without the excess hinges and keep the variant that predicts held-out rows better
        (5-fold cross-validation): the hinges help where the pool resolves the flow onset, and only overfit
        where it does not. ``hinges=False`` fits without them, with no cross-validation (to measure what they
        bring: bench/planner/bench_surface_cv.py)."""
        x = np.atleast_2d(np.asarray(x, dtype=np.float64))
        y = np.asarray(y, dtype=np.float64)
        excess = self.static(x[:, 0], x[:, 1]) / self.scale
        flowing = excess[excess > 0]
        knots = np.quantile(flowing, EXCESS_QUANTILES) if hinges and len(flowing) >= 10 else np.zeros(0)
        self.excess_knots = knots
        if knots.size and len(x) >= 50:  # enough rows to cross-validate
            with_hinges = self._cv_rmse(x, y)
            self.excess_knots = np.zeros(0)
            if self._cv_rmse(x, y) > with_hinges:
                self.excess_knots = knots
        self.coef = self._solve(x, y)
        return self

    def _cv_rmse(self, x: FloatArray, y: FloatArray, folds: int = 5) -> float:
        fold = np.arange(len(x)) % folds
        sq = 0.0
        for k in range(folds):
            train = fold != k
            coef = self._solve(x[train], y[train])
            sq += float(np.sum((self.features(x[~train]) @ coef * self.scale - y[~train]) ** 2))
        return math.sqrt(sq / len(x))

    def _solve(self, x: FloatArray, y: FloatArray) -> FloatArray:
        a = self.features(x)
        n_cols = a.shape[1]
        reg = math.sqrt(RIDGE * len(x)) * np.eye(n_cols)
        reg[:2] = 0.0  # the constant is not shrunk
        coef, _ = nnls(np.vstack([a, reg]), np.concatenate([y / self.scale, np.zeros(n_cols)]), maxiter=50 * n_cols)
        return np.asarray(coef, dtype=np.float64)

    def __call__(self, x: FloatArray) -> FloatArray:
        return self.of_features(self.features(x))

    def fitted_coef(self) -> FloatArray:
        if self.coef is None:
            raise RuntimeError("surface not fitted")
        return self.coef

    def of_features(self, features: FloatArray) -> FloatArray:
        """The surface at rows whose ``features`` are given."""
        return features @ self.fitted_coef() * self.scale


@functools.cache
def _segment_monomials(n_hinges: int) -> FloatArray:
    """(angle segments, monomials, angle terms): which angle basis functions (``MonotoneSurface._angle_basis``) each
    of ``SectionForms``'s monomials (1, s, s · g, g, the hinges) collects within angle segment k: the ramps below k
    are 1 there, ramp k is g."""
    out = np.zeros((KNOTS, 4 + n_hinges, _HINGE + n_hinges))
    for k in range(KNOTS):
        out[k, 0, [0, *(_RA + m for m in range(k))]] = 1.0
        out[k, 1, [_S, *(_SRA + m for m in range(k))]] = 1.0
        out[k, 2, _SRA + k] = 1.0
        out[k, 3, _RA + k] = 1.0
        out[k, 4:, _HINGE:] = np.eye(n_hinges)
    return out


class SectionForms:
    """Surfaces from one start volume at single points, as ``angle_basis @ form @ hold_basis``
    (``MonotoneSurface.from_start``) in a few products instead of the whole bilinear form.

    Within a segment of the angle ramps (``u`` between ``k / KNOTS`` and ``(k + 1) / KNOTS``) the ramps below
    ``k`` are 1, ramp ``k`` is ``g = u · KNOTS - k`` and the ones above are 0, and likewise in hold (segment ``j``,
    fraction ``f``): there a surface is ``Σ m · base_m + f · Σ m · slope_m`` over the monomials ``m`` = (1, s,
    s · g, g, the hinges of s), ``base`` and ``slope`` the form's entries summed for the cell (k, j), fixed for the
    start. ``terms`` gives a point's cell, ``f`` and monomials; ``coefficients`` has a block of columns per cell and
    a row per surface for ``base`` and then one per surface for ``slope``. The same terms as the bilinear form's, grouped:
    each meets fewer than 64 roundings, and the ramps differ from ``clip((u - k / KNOTS) · KNOTS, 0, 1)`` by a few
    units in the last place, so a value is within ``PairModel.estimate_error``'s allowance (128 units of the
    coefficients' sum) of the row's exact one."""

    def __init__(self, forms: list[FloatArray], knots: list[float]) -> None:
        """``forms``: each surface's (angle terms, 1 + KNOTS) form from the start; ``knots``: the hinges of s."""
        self.knots = knots
        self.monomials = 4 + len(knots)  # a cell's columns
        angle_terms, hold_terms = _HINGE + len(knots), 1 + KNOTS
        stacked = np.hstack([f[:angle_terms] for f in forms])  # (angle terms, surfaces × hold terms)
        # (angle segments, surfaces, hold terms, monomials): the form's rows each monomial collects
        collected = _segment_monomials(len(knots)).reshape(-1, angle_terms) @ stacked
        by_monomial = collected.reshape(KNOTS, self.monomials, len(forms), hold_terms).transpose(0, 2, 3, 1)
        bases = np.cumsum(by_monomial, axis=2)[:, :, :KNOTS]  # hold segment j: hold terms 0 to j
        slopes = by_monomial[:, :, 1:]  # hold segment j: its ramp's term
        cells = np.stack([bases, slopes])  # (base or slope, angle segment k, surfaces, hold segment j, monomials)
        # rows: each surface's base, then each one's slope; columns: cell k · KNOTS + j, its monomials
        self.coefficients = cells.transpose(0, 2, 1, 3, 4).reshape(2 * len(forms), -1)

    def terms(self, s: float, angle_unit: float, hold_unit: float) -> tuple[int, float, list[float]]:
        """(cell, f, monomials) of a point: s (the volume above the lip over the scale) and the angle's and the
        hold's unit coordinates in the covered box, clipped to [0, 1]."""
        k = min(int(angle_unit * KNOTS), KNOTS - 1)
        g = angle_unit * KNOTS - k
        j = min(int(hold_unit * KNOTS), KNOTS - 1)
        return k * KNOTS + j, hold_unit * KNOTS - j, [1.0, s, s * g, g, *[d if (d := s - x) > 0.0 else 0.0 for x in self.knots]]

    def __call__(self, s: float, angle_unit: float, hold_unit: float) -> list[float]:
        """Each surface at a point: ``base + f · slope`` of its cell's columns times the monomials."""
        cell, f, monomials = self.terms(s, angle_unit, hold_unit)
        block = self.coefficients[:, cell * self.monomials : (cell + 1) * self.monomials]
        values = (block @ np.array(monomials)).tolist()
        surfaces = len(values) // 2
        return [b + f * d for b, d in zip(values[:surfaces], values[surfaces:], strict=True)]


@dataclass(frozen=True)
class KernelEstimate:
    """The residual correction at single (angle, hold) points from one start volume, within
    ``ResidualCorrection.estimate_error`` of ``ResidualCorrection.at_start``: the kernel's exponent -|q - p|² / 2 with
    q = (start, a, h) in kernel units is a · p_a + h · p_h + (-(p_a² + p_h² + (start - p_s)²) - (a² + h²)) / 2, one
    product of ``query(a, h)`` = (a, h, 1, -(a² + h²) / 2) with ``exponent_rows`` (four per pour, fixed for the
    start); then the exponential, and one product with ``sums_of`` (the residuals and a row of ones: their weighted
    sums and the weights' sum)."""

    onset_deg: float
    angle_width: float
    hold_width: float
    exponent_rows: FloatArray  # (4, pours)
    sums_of: FloatArray  # (residual columns + 1, pours)

    def query(self, angle: float, hold: float) -> list[float]:
        q_angle, q_hold = (angle - self.onset_deg) / self.angle_width, hold / self.hold_width
        return [q_angle, q_hold, 1.0, -0.5 * (q_angle * q_angle + q_hold * q_hold)]

    def weights(self, angle: float, hold: float, out: FloatArray, query: FloatArray | None = None) -> FloatArray:
        """The pours' kernel weights at a point, written into ``out`` (one per pour); ``query``, where given, is
        where the query is written (four values)."""
        values = self.query(angle, hold)
        if query is None:
            query = np.array(values)
        else:
            query[0], query[1], query[2], query[3] = values
        return np.asarray(np.exp(np.dot(query, self.exponent_rows, out=out), out=out))

    def __call__(self, angle: float, hold: float) -> list[float]:
        """The correction at a point, one value per residual column."""
        *totals, weight = (self.sums_of @ self.weights(angle, hold, np.empty(self.exponent_rows.shape[1]))).tolist()
        return [t / (weight + CORRECTION_FADE_WEIGHT) for t in totals]


ANCHOR_ROWS = 16  # rows of an evenly spaced axis between two exact evaluations of a Gaussian factor


def gaussian_rows(axis: FloatArray, centres: FloatArray) -> FloatArray:
    """(axis, centres) exp(-(axis - centre)² / 2). On an evenly spaced axis (step δ) every ANCHOR_ROWS-th row is
    evaluated and the rows after it follow from exp(-(z + jδ)²/2) = exp(-z²/2) · exp(-zδ)^j · exp(-(jδ)²/2): two
    exponentials per anchor and centre instead of one per row and centre, and j ≤ 15 products (a rounding each).
    Where an anchor's factor underflows, the rows after it are below 1e-280 and taken as 0. Any other axis is
    evaluated row by row."""
    axis = np.asarray(axis, dtype=np.float64)
    centres = np.asarray(centres, dtype=np.float64)
    steps = np.diff(axis)
    if len(axis) <= ANCHOR_ROWS or np.ptp(steps) > 1e-9 * abs(float(steps[0])):
        return np.asarray(np.exp(-0.5 * (axis[:, None] - centres[None, :]) ** 2))
    step = float(axis[-1] - axis[0]) / (len(axis) - 1)
    z = axis[::ANCHOR_ROWS, None] - centres[None, :]
    power, ratio = np.exp(-0.5 * z * z), np.exp(-step * z)
    row_factor = np.exp(-0.5 * (step * np.arange(ANCHOR_ROWS)) ** 2)
    rows = np.empty((len(z), ANCHOR_ROWS, len(centres)))
    # Row j after each anchor: the anchor's value times the ratio j times, then times the row's factor; only the
    # anchors that have a row j on the axis (the last one may have fewer rows than ANCHOR_ROWS).
    for j in range(ANCHOR_ROWS):
        anchors = (len(axis) - j + ANCHOR_ROWS - 1) // ANCHOR_ROWS
        if j:
            power = power[:anchors] * ratio[:anchors]
        np.multiply(power[:anchors], row_factor[j], out=rows[:anchors, j, :])
    return rows.reshape(-1, len(centres))[: len(axis)]


class ResidualCorrection:
    """What a surface misses near the simulated pours: their residuals, smoothed by a Gaussian kernel in (start
    volume, stop angle past the flow onset, hold time).

    The surface's few global terms cannot follow the sharp rise of the flow a few degrees past the onset at every
    fill level; what the correction gains, 10-fold cross-validated on the shipped pool, is in
    bench/results/planner_surface_cv.md (bench/planner/bench_surface_cv.py). The angle is measured from the
    onset because that is where the flow starts at every start volume. The corrected prediction is no longer
    monotone by construction; it follows the pool's pours instead.
    """

    def __init__(self, static: StaticPour, box: Box, x: FloatArray, residuals: FloatArray) -> None:
        """``residuals``: (pours, k), one column per corrected quantity (they share the kernel weights)."""
        self.static = static
        span = box.high - box.low
        self.widths = np.array(
            [
                max(CORRECTION_START_FRACTION * float(span[0]), 1e-6),
                CORRECTION_PAST_ONSET_DEG,
                max(CORRECTION_HOLD_FRACTION * float(span[2]), 1e-6),
            ]
        )
        self.points = self._coordinates(np.atleast_2d(x))
        self._points_sq = (self.points * self.points).sum(1)
        self._points_t = self.points.T
        self.residuals = np.asarray(residuals, dtype=np.float64).reshape(len(self.points), -1)
        # Residuals with a column of ones beside them: the weights' sum comes from the same product as the weighted
        # residual sums.
        residuals_ones = np.column_stack([self.residuals, np.ones(len(self.points))])
        self._residuals_ones_t = np.ascontiguousarray(residuals_ones.T)
        # KernelEstimate's exponent rows but the one that depends on the start volume (estimate_at_start)
        angle, hold = self.points[:, 1], self.points[:, 2]
        self._exponent_rows = np.vstack([angle, hold, np.zeros(len(angle)), np.ones(len(angle))])
        self._angle_hold_sq = angle * angle + hold * hold
        # The pours grouped by hold time (the pool simulates a few holds, a similar number of pours each): on a grid
        # the kernel's factor in hold is then one per group, not one per pour. Each group is padded to the largest
        # with pours of no weight, so that the groups' sums are one batch of products.
        self._hold_levels, group = np.unique(self.points[:, 2], return_inverse=True)
        width = int(np.bincount(group).max())
        slot = np.zeros(len(group), dtype=np.intp)
        for g in range(len(self._hold_levels)):
            members = np.flatnonzero(group == g)
            slot[members] = np.arange(len(members))
        self._grouped_start = np.zeros((len(self._hold_levels), width))
        self._grouped_angle = np.zeros((len(self._hold_levels), width))
        self._grouped_values = np.zeros((len(self._hold_levels), width, residuals_ones.shape[1]))
        self._grouped_start[group, slot] = self.points[:, 0]
        self._grouped_angle[group, slot] = self.points[:, 1]
        self._grouped_values[group, slot] = residuals_ones

    def _coordinates(self, x: FloatArray) -> FloatArray:
        past_onset = x[:, 1] - self.static.onset_degs(x[:, 0])
        return np.asarray(np.column_stack([x[:, 0], past_onset, x[:, 2]]) / self.widths)

    def _weights(self, x: FloatArray) -> FloatArray:
        return self._weights_at(self._coordinates(np.atleast_2d(np.asarray(x, dtype=np.float64))))

    def _weights_at(self, q: FloatArray) -> FloatArray:
        """Kernel weights of points given in the kernel's coordinates (rows of ``q``)."""
        d2 = (q * q).sum(1)[:, None] + self._points_sq[None, :] - 2.0 * q @ self._points_t
        return np.asarray(np.exp(-0.5 * np.maximum(d2, 0.0)))

    @staticmethod
    def _faded(totals: FloatArray, weight: FloatArray) -> FloatArray:
        """Weighted residual sums over their weights, with the fade weight that takes them to zero far away."""
        return totals / (weight + CORRECTION_FADE_WEIGHT)[:, None]

    def __call__(self, x: FloatArray) -> FloatArray:
        w = self._weights(x)
        return self._faded(w @ self.residuals, w.sum(axis=1))

    def at_start(self, start: float) -> Callable[[float, float], list[float]]:
        """``__call__`` at single (angle, hold) points from one start volume, as plain
        floats and number for number: the same products, the kernel's cross term the same matrix product, so the
        same rounding (a plan's refinement compares points a rounding apart, and a different last bit there takes
        another path). What it saves is numpy's array work per call: the flow onset is looked up once, the query's
        coordinates and squared norm are plain floats, and the kernel's arrays are worked on in place."""
        onset = self.static.onset_deg(start)
        w_start, w_angle, w_hold = (float(w) for w in self.widths)
        q_start = start / w_start
        points_sq, points_t, residuals = self._points_sq, self._points_t, self.residuals
        fade = CORRECTION_FADE_WEIGHT

        def correction(angle: float, hold: float) -> list[float]:
            q_angle, q_hold = (angle - onset) / w_angle, hold / w_hold
            # (q * q).sum() of three, as numpy adds them; 2 q · p as the matrix product of the row 2 q
            q_sq = (q_start * q_start + q_angle * q_angle) + q_hold * q_hold
            w = np.add(points_sq, q_sq)
            np.subtract(w, np.array([[2.0 * q_start, 2.0 * q_angle, 2.0 * q_hold]]) @ points_t, out=w[None, :])
            np.maximum(w, 0.0, out=w)
            np.multiply(w, -0.5, out=w)
            np.exp(w, out=w)
            totals = (w[None, :] @ residuals)[0].tolist()
            weight = float(w.sum()) + fade
            return [t / weight for t in totals]

        return correction

    def estimate_at_start(self, start: float) -> KernelEstimate:
        """``at_start`` within ``estimate_error`` of it, cheaper (``KernelEstimate``)."""
        exponent_rows = self._exponent_rows.copy()
        np.multiply(self._angle_hold_sq + (start / self.widths[0] - self.points[:, 0]) ** 2, -0.5, out=exponent_rows[2])
        return KernelEstimate(
            self.static.onset_deg(start), float(self.widths[1]), float(self.widths[2]), exponent_rows, self._residuals_ones_t
        )

    def estimate_error(self, box: Box) -> FloatArray:
        """A bound, per residual column, on how far ``estimate_at_start`` and ``at_start`` can be apart for queries in
        ``box``. Each computes the kernel's exponent from a few terms no larger than |q|² + |p|² together, rounded a
        unit in the last place each (64 of them allowed for), so each weight is off by that and the exponential's
        own rounding in relative terms, and the weighted mean of the residuals by twice that and the rounding of its
        sums over the pours (a unit each), up to the largest residual; twice that for the two evaluations. Far from
        tight (the two agree to about 1e-13 of the largest residual): it only decides when a comparison of two
        estimates must look at the exact values."""
        unit = 2.0**-52
        # angles and onsets are both between 0 and the table's or the box's largest angle
        largest_angle = max(abs(float(box.low[1])), abs(float(box.high[1])), float(self.static.angles[-1]))
        q_sq = (
            (float(box.high[0]) / self.widths[0]) ** 2
            + (largest_angle / self.widths[1]) ** 2
            + (float(box.high[2]) / self.widths[2]) ** 2
        )
        exponent_error = 64 * unit * (q_sq + float(self._points_sq.max()))
        mean_error = 2 * (exponent_error + 4 * unit + len(self.points) * unit)
        return np.asarray(2 * mean_error * np.abs(self.residuals).max(axis=0))

    def level_weights(self, holds: FloatArray) -> FloatArray:
        """(holds, hold groups) the kernel's factor in hold time: ``on_grid`` takes it from a caller that keeps it
        for a fixed set of holds (it depends on nothing else)."""
        return np.asarray(np.exp(-0.5 * (np.asarray(holds, dtype=np.float64)[:, None] / self.widths[2] - self._hold_levels) ** 2))

    def on_grid(self, start: float, angles: FloatArray, holds: FloatArray, level_weights: FloatArray | None = None) -> FloatArray:
        """``__call__`` on the grid of ``angles`` × ``holds`` (ravelled, angle-major) from one start volume. The
        kernel factorises by dimension there, and its factor in hold is one per group of pours of one hold: the
        weighted residual sums are the start × angle factors summed within each group, times the groups' hold
        factors (two small products instead of one per grid point and pour)."""
        past_onset = (np.asarray(angles, dtype=np.float64) - self.static.onset_deg(start)) / self.widths[1]
        groups, width, columns = self._grouped_values.shape
        w_start = np.exp(-0.5 * (start / self.widths[0] - self._grouped_start) ** 2)
        weighted = w_start[:, :, None] * self._grouped_values  # (groups, width, residual columns + 1)
        w_angle = gaussian_rows(past_onset, self._grouped_angle.ravel()).reshape(len(past_onset), groups, width)
        by_group = np.matmul(w_angle.transpose(1, 0, 2), weighted)  # (groups, angles, residual columns + 1)
        w_hold = self.level_weights(holds) if level_weights is None else level_weights
        by_group = by_group.transpose(1, 2, 0).reshape(-1, groups)  # (angles × (residual columns + 1), groups)
        sums = (by_group @ w_hold.T).reshape(len(past_onset), columns, -1)  # (angles, residual columns + 1, holds)
        k = columns - 1
        corrected = sums[:, :k, :] / (sums[:, k:, :] + CORRECTION_FADE_WEIGHT)
        return np.ascontiguousarray(corrected.transpose(0, 2, 1)).reshape(-1, k)

    def leave_one_out(self) -> FloatArray:
        """The correction at each simulated pour from the others alone (for honest residuals)."""
        w = self._weights(self.points * self.widths)
        np.fill_diagonal(w, 0.0)
        return self._faded(w @ self.residuals, w.sum(axis=1))
