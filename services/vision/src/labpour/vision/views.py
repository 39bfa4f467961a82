"""One answer from several views of the same container (the paper averaged two).

Two views: the volume is their mean. Where their 90 % intervals overlap, the views agree and the interval is
the mean of theirs. Where they do not, at least one view is wrong and nothing in the images says which: the
answer is flagged and its interval spans every view's, so whoever fuses it gives it the weight of what is
known, not the weight of either view.

Three or more: the volume is their median, which one misread view cannot move far. The views whose intervals
hold the median agree with it; while at least half do, the interval is the mean of theirs and the others are
named in a warning. When fewer do, the answer is flagged and its interval spans every view's, as for two.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class ViewReading:
    volume_ml: float
    low_ml: float
    high_ml: float

    def holds(self, volume_ml: float) -> bool:
        return self.low_ml <= volume_ml <= self.high_ml


@dataclass(frozen=True)
class CombinedReading:
    volume_ml: float
    low_ml: float
    high_ml: float
    views_disagree: bool
    warnings: tuple[str, ...]


def _described(readings: Sequence[ViewReading], indexes: Sequence[int]) -> str:
    return ", ".join(
        f"view {i + 1} {readings[i].volume_ml:.0f} mL [{readings[i].low_ml:.0f}, {readings[i].high_ml:.0f}]" for i in indexes
    )


def _spanning(readings: Sequence[ViewReading], volume_ml: float, why: str) -> CombinedReading:
    return CombinedReading(
        volume_ml=volume_ml,
        low_ml=min(r.low_ml for r in readings),
        high_ml=max(r.high_ml for r in readings),
        views_disagree=True,
        warnings=(f"views-disagree: {_described(readings, range(len(readings)))}; {why}, so the interval spans them all",),
    )


def _mean_interval(readings: Sequence[ViewReading], volume_ml: float, warnings: tuple[str, ...] = ()) -> CombinedReading:
    return CombinedReading(
        volume_ml=volume_ml,
        low_ml=statistics.fmean(r.low_ml for r in readings),
        high_ml=statistics.fmean(r.high_ml for r in readings),
        views_disagree=False,
        warnings=warnings,
    )


def combine_views(readings: Sequence[ViewReading]) -> CombinedReading:
    if not readings:
        raise ValueError("no views to combine")
    if len(readings) < 3:
        volume = statistics.fmean(r.volume_ml for r in readings)
        if max(r.low_ml for r in readings) <= min(r.high_ml for r in readings):
            return _mean_interval(readings, volume)
        return _spanning(readings, volume, "their intervals do not overlap")
    volume = statistics.median(r.volume_ml for r in readings)
    agreeing = [i for i, r in enumerate(readings) if r.holds(volume)]
    if 2 * len(agreeing) < len(readings):
        return _spanning(readings, volume, "fewer than half of their intervals hold the median")
    others = [i for i in range(len(readings)) if i not in agreeing]
    warnings = (f"views-outlying: {_described(readings, others)} left out of the interval: it does not hold the median",)
    return _mean_interval([readings[i] for i in agreeing], volume, warnings if others else ())
