"""One answer from several views of the same container (the paper averaged two).

The volume is the mean of the views' readings. Where their 90 % intervals overlap, the views agree and the
interval is the mean of theirs. Where they do not, at least one view is wrong and nothing in the images says
which: the answer is flagged and its interval spans every view's, so whoever fuses it gives it the weight
of what is known, not the weight of either view.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class ViewReading:
    volume_ml: float
    low_ml: float
    high_ml: float


@dataclass(frozen=True)
class CombinedReading:
    volume_ml: float
    low_ml: float
    high_ml: float
    views_disagree: bool
    warnings: tuple[str, ...]


def combine_views(readings: Sequence[ViewReading]) -> CombinedReading:
    if not readings:
        raise ValueError("no views to combine")
    n = len(readings)
    volume = sum(r.volume_ml for r in readings) / n
    if max(r.low_ml for r in readings) <= min(r.high_ml for r in readings):
        return CombinedReading(
            volume_ml=volume,
            low_ml=sum(r.low_ml for r in readings) / n,
            high_ml=sum(r.high_ml for r in readings) / n,
            views_disagree=False,
            warnings=(),
        )
    described = ", ".join(f"view {i + 1} {r.volume_ml:.0f} mL [{r.low_ml:.0f}, {r.high_ml:.0f}]" for i, r in enumerate(readings))
    return CombinedReading(
        volume_ml=volume,
        low_ml=min(r.low_ml for r in readings),
        high_ml=max(r.high_ml for r in readings),
        views_disagree=True,
        warnings=(f"views-disagree: {described}; their intervals do not overlap, so the interval spans them all",),
    )
