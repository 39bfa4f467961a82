"""Monotone response surfaces over (start volume, stop angle, hold time) fitted to the pool.

Physics says the received volume grows with each input: more liquid, a steeper stop angle or a longer hold
never pours less. The surface is a non-negative combination of non-decreasing basis functions (ramps in
each input, their pairwise products, and a quasi-static pour term from the container geometry), fitted by
ridge-regularised non-negative least squares, so it is non-decreasing in every input by construction. Spill
is fitted the same way (a larger, longer or steeper pour never spills less, within the pool's scatter).
"""

from __future__ import annotations

import math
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
# twice these); both pairs land within 0.2 mL of their best combination with these.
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

    def __call__(self, start_ml: FloatArray, angle_deg: FloatArray) -> FloatArray:
        return np.maximum(0.0, start_ml - np.interp(angle_deg, self.angles, self.retained))

    def onset_deg(self, start_ml: float) -> float:
        """The angle at which ``start_ml`` reaches the exit lip (interpolated in the table)."""
        return float(self.onset_degs(np.asarray(start_ml)))

    def onset_degs(self, start_ml: FloatArray) -> FloatArray:
        """``onset_deg`` of many start volumes."""
        return np.interp(start_ml, self.retained[::-1], self.angles[::-1])


class MonotoneSurface:
    def __init__(self, box: Box, static: StaticPour, scale_ml: float) -> None:
        self.box = box
        self.static = static
        self.scale = scale_ml
        self.coef: FloatArray | None = None
        self.excess_knots: FloatArray = np.zeros(0)

    def features(self, x: FloatArray) -> FloatArray:
        x = np.atleast_2d(np.asarray(x, dtype=np.float64))
        u = np.clip(self.box.unit(x), 0.0, 1.0)
        rv, ra, rh = _ramps(u[:, 0]), _ramps(u[:, 1]), _ramps(u[:, 2])
        s = (self.static(x[:, 0], x[:, 1]) / self.scale)[:, None]
        # Hinges in the volume above the lip: the flow (and a gush's spill) sets in past a head, not in proportion
        # to the angle; each is non-decreasing in start volume and angle, as the excess is.
        cols = [np.ones((len(x), 1)), -np.ones((len(x), 1)), s, s * rh, s * ra, s * rv, rv, ra, rh]
        if self.excess_knots.size:
            hinges = np.maximum(0.0, s - self.excess_knots[None, :])
            cols += [hinges, *(hinges * rh[:, [j]] for j in range(KNOTS))]
        cols += [rv[:, [i]] * ra[:, [j]] for i in range(KNOTS) for j in range(KNOTS)]
        cols += [ra[:, [i]] * rh[:, [j]] for i in range(KNOTS) for j in range(KNOTS)]
        cols += [rv[:, [i]] * rh[:, [j]] for i in range(KNOTS) for j in range(KNOTS)]
        return np.hstack(cols)

    def fit(self, x: FloatArray, y: FloatArray) -> MonotoneSurface:
        """Fit with and without the excess hinges and keep the variant that predicts held-out rows better
        (5-fold cross-validation): the hinges help where the pool resolves the flow onset, and only overfit
        where it does not."""
        x = np.atleast_2d(np.asarray(x, dtype=np.float64))
        y = np.asarray(y, dtype=np.float64)
        excess = self.static(x[:, 0], x[:, 1]) / self.scale
        flowing = excess[excess > 0]
        knots = np.quantile(flowing, EXCESS_QUANTILES) if len(flowing) >= 10 else np.zeros(0)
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
        return coef

    def __call__(self, x: FloatArray) -> FloatArray:
        if self.coef is None:
            raise RuntimeError("surface not fitted")
        return self.features(x) @ self.coef * self.scale


class ResidualCorrection:
    """What a surface misses near the simulated pours: their residuals, smoothed by a Gaussian kernel in (start
    volume, stop angle past the flow onset, hold time).

    The surface's few global terms cannot follow the sharp rise of the flow a few degrees past the onset at every
    fill level; measured by 10-fold cross-validation of the received volume on the shipped pool, the correction
    takes the bottle's RMSE from 10.43 to 5.54 mL and the flask's from 1.36 to 0.85 mL. The angle is measured from the
    onset because that is where the flow starts at every start volume. The corrected prediction is no longer
    monotone by construction; it follows the pool's pours instead.
    """

    def __init__(self, static: StaticPour, box: Box, x: FloatArray, residuals: FloatArray) -> None:
        """``residuals``: (pours, k), one column per corrected quantity (they share the kernel weights)."""
        self.static = static
        span = box.high - box.low
        self.widths = np.array([max(CORRECTION_START_FRACTION * float(span[0]), 1e-6), CORRECTION_PAST_ONSET_DEG,
                                max(CORRECTION_HOLD_FRACTION * float(span[2]), 1e-6)])
        self.points = self._coordinates(np.atleast_2d(x))
        self.residuals = np.asarray(residuals, dtype=np.float64).reshape(len(self.points), -1)

    def _coordinates(self, x: FloatArray) -> FloatArray:
        past_onset = x[:, 1] - self.static.onset_degs(x[:, 0])
        return np.column_stack([x[:, 0], past_onset, x[:, 2]]) / self.widths

    def _weights(self, x: FloatArray) -> FloatArray:
        q = self._coordinates(np.atleast_2d(np.asarray(x, dtype=np.float64)))
        d2 = (q * q).sum(1)[:, None] + (self.points * self.points).sum(1)[None, :] - 2.0 * q @ self.points.T
        return np.exp(-0.5 * np.maximum(d2, 0.0))

    @staticmethod
    def _faded(totals: FloatArray, weight: FloatArray) -> FloatArray:
        """Weighted residual sums over their weights, with the fade weight that takes them to zero far away."""
        return totals / (weight + CORRECTION_FADE_WEIGHT)[:, None]

    def __call__(self, x: FloatArray) -> FloatArray:
        w = self._weights(x)
        return self._faded(w @ self.residuals, w.sum(axis=1))

    def on_grid(self, start: float, angles: FloatArray, holds: FloatArray) -> FloatArray:
        """``__call__`` on the grid of ``angles`` × ``holds`` (ravelled, angle-major) from one start volume: the
        kernel factorises by dimension there, so the grid costs two small products instead of a weight per pair."""
        past_onset = (np.asarray(angles, dtype=np.float64) - self.static.onset_deg(start)) / self.widths[1]
        w_start = np.exp(-0.5 * (start / self.widths[0] - self.points[:, 0]) ** 2)
        w_angle = np.exp(-0.5 * (past_onset[:, None] - self.points[None, :, 1]) ** 2) * w_start
        w_hold = np.exp(-0.5 * (np.asarray(holds, dtype=np.float64)[:, None] / self.widths[2]
                                - self.points[None, :, 2]) ** 2)
        totals = np.stack([((w_angle * r) @ w_hold.T).ravel() for r in self.residuals.T], axis=1)
        return self._faded(totals, (w_angle @ w_hold.T).ravel())

    def leave_one_out(self) -> FloatArray:
        """The correction at each simulated pour from the others alone (for honest residuals)."""
        w = self._weights(self.points * self.widths)
        np.fill_diagonal(w, 0.0)
        return self._faded(w @ self.residuals, w.sum(axis=1))
