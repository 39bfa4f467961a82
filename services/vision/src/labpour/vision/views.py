"""One answer from several views of the same container (the paper averaged two).

Two views: the volume is their mean. Where their 90 % intervals overlap, the views agree and the interval is
the mean of theirs. Where they do not, at least one view is wrong and nothing in the images says which: the
answer is flagged and its interval spans every view's, so whoever fuses it gives it the weight of what is
known, not the weight of either view.

Three or more: the volume is their median, which one misread view cannot move far. The views whose intervals
hold the median agree with it; while at least half do, the interval is the mean of theirs and the others are
named in a warning. When fewer do, the answer is flagged and its interval spans every view's, as for two.

A view whose wall shows no liquid line, so that the vessel may be empty or full
(:attr:`labpour.vision.level.reading.LevelReading.empty_or_full`), says nothing of where the line is: while
other views show one, the answer is theirs and the view is named in a warning.
"""

from __future__ import annotations

import dataclasses
import statistics
from collections.abc import Iterable, Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class ViewReading:
    volume_ml: float
    low_ml: float
    high_ml: float
    empty_or_full: bool = False

    def holds(self, volume_ml: float) -> bool:
        return self.low_ml <= volume_ml <= self.high_ml


@dataclass(frozen=True)
class CombinedReading:
    volume_ml: float
    low_ml: float
    high_ml: float
    views_disagree: bool
    warnings: tuple[str, ...]


def _described(readings: Sequence[ViewReading], indexes: Iterable[int]) -> str:
    return ", ".join(
        f"view {i + 1} {readings[i].volume_ml:.0f} mL [{readings[i].low_ml:.0f}, {readings[i].high_ml:.0f}]" for i in indexes
    )


def _spanning(readings: Sequence[ViewReading], used: Sequence[int], volume_ml: float, why: str) -> CombinedReading:
    return CombinedReading(
        volume_ml=volume_ml,
        low_ml=min(readings[i].low_ml for i in used),
        high_ml=max(readings[i].high_ml for i in used),
        views_disagree=True,
        warnings=(f"views-disagree: {_described(readings, used)}; {why}, so the interval spans them all",),
    )


def _mean_interval(
    readings: Sequence[ViewReading], used: Sequence[int], volume_ml: float, warnings: tuple[str, ...] = ()
) -> CombinedReading:
    return CombinedReading(
        volume_ml=volume_ml,
        low_ml=statistics.fmean(readings[i].low_ml for i in used),
        high_ml=statistics.fmean(readings[i].high_ml for i in used),
        views_disagree=False,
        warnings=warnings,
    )


def combine_views(readings: Sequence[ViewReading]) -> CombinedReading:
    if not readings:
        raise ValueError("no views to combine")
    blank = [i for i, r in enumerate(readings) if r.empty_or_full]
    lines = [i for i, r in enumerate(readings) if not r.empty_or_full]
    if not blank or not lines:
        return _combine(readings, range(len(readings)))
    combined = _combine(readings, lines)
    warning = f"views-empty-or-full: {_described(readings, blank)} left out: the wall shows no liquid line"
    return dataclasses.replace(combined, warnings=(*combined.warnings, warning))


def _combine(readings: Sequence[ViewReading], used: Sequence[int]) -> CombinedReading:
    """The rules of the module's docstring over the views numbered ``used``."""
    if len(used) < 3:
        volume = statistics.fmean(readings[i].volume_ml for i in used)
        if max(readings[i].low_ml for i in used) <= min(readings[i].high_ml for i in used):
            return _mean_interval(readings, used, volume)
        return _spanning(readings, used, volume, "their intervals do not overlap")
    volume = statistics.median(readings[i].volume_ml for i in used)
    agreeing = [i for i in used if readings[i].holds(volume)]
    if 2 * len(agreeing) < len(used):
        return _spanning(readings, used, volume, "fewer than half of their intervals hold the median")
    others = [i for i in used if i not in agreeing]
    warnings = (f"views-outlying: {_described(readings, others)} left out of the interval: it does not hold the median",)
    return _mean_interval(readings, agreeing, volume, warnings if others else ())
