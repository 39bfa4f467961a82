"""From the model's row logits to a fill height, a volume and a calibrated interval (numpy only)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from labpour.vision.level.strips import ROWS, row_to_height

WINDOW_ROWS = 4  # either side of the most likely row: the mean ignores far-off secondary peaks
Z90 = 1.6448536269514722


@dataclass(frozen=True)
class LevelReading:
    row: float  # continuous row of the liquid line
    row_sd: float  # spread of the distribution near its peak, rows
    peak_probability: float  # mass within the window


def read_rows(logits: np.ndarray) -> LevelReading:
    """The distribution's mean and spread near its mode, for one row-logit vector."""
    logits = np.asarray(logits, dtype=np.float64)
    p = np.exp(logits - logits.max())
    p /= p.sum()
    peak = int(np.argmax(p))
    lo, hi = max(0, peak - WINDOW_ROWS), min(ROWS, peak + WINDOW_ROWS + 1)
    rows = np.arange(lo, hi, dtype=np.float64)
    w = p[lo:hi]
    mass = float(w.sum())
    mean = float((rows * w).sum() / mass)
    sd = float(np.sqrt(((rows - mean) ** 2 * w).sum() / mass))
    return LevelReading(row=mean, row_sd=sd, peak_probability=mass)


@dataclass(frozen=True)
class IntervalCalibration:
    """Half-width of the 90 % interval in rows: ``scale × sqrt(row_sd² + floor²)`` (fitted on held-out renders)."""

    scale: float
    floor_rows: float = 0.5

    def half_width_rows(self, reading: LevelReading) -> float:
        return self.scale * float(np.hypot(reading.row_sd, self.floor_rows))

    @staticmethod
    def fit(readings: list[LevelReading], true_rows: np.ndarray, floor_rows: float = 0.5,
            coverage: float = 0.9) -> IntervalCalibration:
        spread = np.hypot([r.row_sd for r in readings], floor_rows)
        errors = np.abs(np.array([r.row for r in readings]) - np.asarray(true_rows))
        return IntervalCalibration(scale=float(np.quantile(errors / spread, coverage)), floor_rows=floor_rows)


def volume_and_interval(container: object, reading: LevelReading, calibration: IntervalCalibration
                        ) -> tuple[float, float, float, float]:
    """(fill height m, volume mL, interval low mL, interval high mL) for ``container``."""
    half = calibration.half_width_rows(reading)
    rows = np.clip(np.array([reading.row, reading.row - half, reading.row + half]), -0.5, ROWS - 0.5)
    heights = np.asarray(row_to_height(container, rows), dtype=np.float64)
    volumes = np.asarray(container.interior_volume_ml(heights), dtype=np.float64)  # type: ignore[attr-defined]
    return float(heights[0]), float(volumes[0]), float(volumes[1]), float(volumes[2])
