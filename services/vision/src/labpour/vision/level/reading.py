"""From the model's row logits to a fill height, a volume and a calibrated interval (numpy only)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from labpour.core.containers import Container
from labpour.vision.level.strips import ROWS, row_to_height

WINDOW_ROWS = 4  # either side of the most likely row: the estimate ignores far-off secondary peaks
COVERAGE = 0.9
AMBIGUOUS_INTERVAL_ROWS = 40.0  # a 90 % interval wider than this (about a third of the height) is flagged
# A reading in the bottom rows of the strip (about the lowest sixth of the height): on held-out renders the reader
# reads such low fills too high, often twice the volume, with a narrow interval (bench/results/vision_accuracy.md,
# by fill).
NEAR_FLOOR_ROWS = 20
# A wall that shows no line looks alike whether the vessel is empty or full to its shoulder: the reader then puts
# its mode near the floor and some probability on the top rows. On the twin camera's views (gateway seeds other
# than the benchmark's), true low fills read near the floor kept under 1e-4 of the mass on the top rows, and full
# flasks read as empty kept 4e-3 to 0.5.
NEAR_TOP_ROWS = 28
EMPTY_OR_FULL_MASS = 1e-3


@dataclass(frozen=True)
class LevelReading:
    row: float  # continuous row of the liquid line: the distribution's mean near its mode
    interval_rows: tuple[float, float]  # central 90 % of the calibrated distribution
    peak_probability: float  # calibrated mass within WINDOW_ROWS of the mode
    near_top_mass: float = 0.0  # calibrated mass on the top NEAR_TOP_ROWS rows

    @property
    def ambiguous(self) -> bool:
        return self.interval_rows[1] - self.interval_rows[0] > AMBIGUOUS_INTERVAL_ROWS

    @property
    def near_floor(self) -> bool:
        return self.row < NEAR_FLOOR_ROWS

    @property
    def empty_or_full(self) -> bool:
        """Read near the floor while the top rows keep enough probability for a full vessel."""
        return self.near_floor and self.near_top_mass >= EMPTY_OR_FULL_MASS


def _softmax(logits: np.ndarray, temperature: float) -> np.ndarray:
    z = np.asarray(logits, dtype=np.float64) / temperature
    p = np.exp(z - z.max())
    probabilities: np.ndarray = p / p.sum()
    return probabilities


def _quantile_row(p: np.ndarray, q: float) -> float:
    """Continuous row below which ``q`` of the mass lies (each row's mass spread over [row - 0.5, row + 0.5])."""
    edges = np.concatenate([[0.0], np.cumsum(p)])
    k = int(np.clip(np.searchsorted(edges, q, side="left") - 1, 0, len(p) - 1))
    within = (q - edges[k]) / max(p[k], 1e-12)
    return float(k - 0.5 + np.clip(within, 0.0, 1.0))


def read_rows(logits: np.ndarray, temperature: float = 1.0) -> LevelReading:
    """The level and its interval for one row-logit vector; ``temperature`` widens (> 1) the model's distribution."""
    p = _softmax(logits, temperature)
    peak = int(np.argmax(p))
    lo, hi = max(0, peak - WINDOW_ROWS), min(ROWS, peak + WINDOW_ROWS + 1)
    rows = np.arange(lo, hi, dtype=np.float64)
    w = p[lo:hi]
    mass = float(w.sum())
    mean = float((rows * w).sum() / mass)
    tail = (1.0 - COVERAGE) / 2.0
    low, high = _quantile_row(p, tail), _quantile_row(p, 1.0 - tail)
    return LevelReading(
        row=mean,
        interval_rows=(min(low, mean), max(high, mean)),
        peak_probability=mass,
        near_top_mass=float(p[ROWS - NEAR_TOP_ROWS :].sum()),
    )


@dataclass(frozen=True)
class IntervalCalibration:
    """The softmax temperature at which the central 90 % of the distribution covers 90 % of held-out levels."""

    temperature: float

    @staticmethod
    def fit(logits: np.ndarray, true_rows: np.ndarray, coverage: float = COVERAGE) -> IntervalCalibration:
        def covered(t: float) -> float:
            hits = []
            for vector, row in zip(logits, true_rows, strict=True):
                low, high = read_rows(vector, t).interval_rows
                hits.append(low <= row <= high)
            return float(np.mean(hits))

        lo, hi = 0.05, 50.0  # coverage grows with the temperature: bisect on its logarithm
        for _ in range(30):
            mid = float(np.sqrt(lo * hi))
            lo, hi = (mid, hi) if covered(mid) < coverage else (lo, mid)
        return IntervalCalibration(temperature=float(np.sqrt(lo * hi)))


def volume_and_interval(container: Container, reading: LevelReading) -> tuple[float, float, float, float]:
    """(fill height m, volume mL, interval low mL, interval high mL) for ``container``."""
    rows = np.clip(np.array([reading.row, *reading.interval_rows]), -0.5, ROWS - 0.5)
    heights = np.asarray(row_to_height(container, rows), dtype=np.float64)
    volumes = np.asarray(container.interior_volume_ml(heights), dtype=np.float64)
    return float(heights[0]), float(volumes[0]), float(volumes[1]), float(volumes[2])
