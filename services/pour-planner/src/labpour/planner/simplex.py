"""Nelder–Mead on two variables inside bounds, in plain floats.

Step for step what ``scipy.optimize.minimize(f, x0, method="Nelder-Mead", bounds=..., options={"xatol": ...,
"fatol": ...})`` does (scipy 1.17: reflection 1, expansion 2, contraction 0.5, shrink 0.5; an initial simplex 5 %
along each axis, 0.00025 for a zero coordinate, points above the upper bound reflected into the box and every point
clipped to it; at most 200 evaluations and iterations per variable), with the same floating-point operations in the
same order, so the same function gives the same minimum to the last bit. What it saves is scipy's array and wrapper
work per step: a plan's refinement takes about a hundred steps of a function that costs less than that work.
``tests/test_simplex.py`` holds it to scipy's answers.

The path of the simplex depends on the function's values only through comparisons (which point is lower, whether
the values are within ``fatol``). Given ``estimate``, a cheaper function within ``margin`` of ``f`` everywhere, each
point is evaluated by the estimate, and ``f`` is evaluated only where a comparison is closer than the two margins
could tell: the path, the answer and its value are those of ``f`` alone.
"""

from __future__ import annotations

from collections.abc import Callable

REFLECT, EXPAND, CONTRACT, SHRINK = 1, 2, 0.5, 0.5
INITIAL_STEP, INITIAL_ZERO_STEP = 0.05, 0.00025
MAX_STEPS_PER_VARIABLE = 200

Function = Callable[[float, float], float]


class _Exhausted(Exception):
    """The evaluation budget is spent."""


class _Value:
    """A point's value: its estimate, and the function's own value once a comparison needed it."""

    __slots__ = ("estimate", "exact", "point")

    def __init__(self, point: list[float], estimate: float, exact: float | None) -> None:
        self.point = point
        self.estimate = estimate
        self.exact = exact


def minimize_bounded(
    f: Function,
    x0: tuple[float, float],
    bounds: tuple[tuple[float, float], tuple[float, float]],
    xatol: float,
    fatol: float,
    estimate: Function | None = None,
    margin: float = 0.0,
) -> tuple[tuple[float, float], float]:
    """(argument, value) of the least point the simplex found; ``estimate`` (within ``margin`` of ``f``) spares
    evaluations of ``f`` without changing either."""
    lo0, lo1, hi0, hi1 = bounds[0][0], bounds[1][0], bounds[0][1], bounds[1][1]
    max_calls = max_iterations = MAX_STEPS_PER_VARIABLE * 2
    calls = 0
    gap = 2.0 * margin  # two estimates within this of each other may be in either order

    def clip(p0: float, p1: float) -> list[float]:
        # min(max(p, lo), hi) of each, written out (max keeps its first argument on a tie, min too)
        p0 = lo0 if lo0 > p0 else p0
        p1 = lo1 if lo1 > p1 else p1
        return [hi0 if hi0 < p0 else p0, hi1 if hi1 < p1 else p1]

    first = f if estimate is None else estimate

    def value(p: list[float]) -> _Value:
        nonlocal calls
        if calls >= max_calls:
            raise _Exhausted
        calls += 1
        v = first(p[0], p[1])
        return _Value(p, v, v if estimate is None else None)

    def exact(v: _Value) -> float:
        if v.exact is None:
            v.exact = f(v.point[0], v.point[1])
        return v.exact

    def less(a: _Value, b: _Value) -> bool:
        d = a.estimate - b.estimate
        if d < -gap:
            return True
        if d > gap:
            return False
        return exact(a) < exact(b)

    def less_equal(a: _Value, b: _Value) -> bool:
        return not less(b, a)

    def within(a: _Value, b: _Value, tol: float) -> bool:
        d = abs(a.estimate - b.estimate)
        if d < tol - gap:
            return True
        if d > tol + gap:
            return False
        return abs(exact(a) - exact(b)) <= tol

    start = clip(x0[0], x0[1])
    sim = [start]
    for k in range(2):
        y = list(start)
        y[k] = (1 + INITIAL_STEP) * y[k] if y[k] != 0 else INITIAL_ZERO_STEP
        sim.append(y)
    sim = [clip(2 * hi0 - p[0] if p[0] > hi0 else p[0], 2 * hi1 - p[1] if p[1] > hi1 else p[1]) for p in sim]
    inf = float("inf")
    fsim = [_Value(p, inf, inf) for p in sim]

    def ordered() -> None:
        # a stable sort of the three, as numpy's argsort of three values is (insertion sort on a strict order)
        for i in (1, 2):
            j = i
            while j > 0 and less(fsim[j], fsim[j - 1]):
                fsim[j - 1], fsim[j] = fsim[j], fsim[j - 1]
                sim[j - 1], sim[j] = sim[j], sim[j - 1]
                j -= 1

    try:
        for k in range(3):
            fsim[k] = value(sim[k])
    except _Exhausted:
        pass
    ordered()
    iterations = 1
    while calls < max_calls and iterations < max_iterations:
        try:
            b0, b1 = sim[0]
            s1, s2 = sim[1], sim[2]
            if (
                max(abs(s1[0] - b0), abs(s1[1] - b1), abs(s2[0] - b0), abs(s2[1] - b1)) <= xatol
                and within(fsim[0], fsim[1], fatol)
                and within(fsim[0], fsim[2], fatol)
            ):
                break
            xbar0, xbar1 = (b0 + s1[0]) / 2, (b1 + s1[1]) / 2
            w0, w1 = s2
            xr = clip((1 + REFLECT) * xbar0 - REFLECT * w0, (1 + REFLECT) * xbar1 - REFLECT * w1)
            fxr = value(xr)
            shrink = False
            if less(fxr, fsim[0]):
                xe = clip(
                    (1 + REFLECT * EXPAND) * xbar0 - REFLECT * EXPAND * w0,
                    (1 + REFLECT * EXPAND) * xbar1 - REFLECT * EXPAND * w1,
                )
                fxe = value(xe)
                sim[2], fsim[2] = (xe, fxe) if less(fxe, fxr) else (xr, fxr)
            elif less(fxr, fsim[1]):
                sim[2], fsim[2] = xr, fxr
            elif less(fxr, fsim[2]):
                xc = clip(
                    (1 + CONTRACT * REFLECT) * xbar0 - CONTRACT * REFLECT * w0,
                    (1 + CONTRACT * REFLECT) * xbar1 - CONTRACT * REFLECT * w1,
                )
                fxc = value(xc)
                if less_equal(fxc, fxr):
                    sim[2], fsim[2] = xc, fxc
                else:
                    shrink = True
            else:
                xcc = clip((1 - CONTRACT) * xbar0 + CONTRACT * w0, (1 - CONTRACT) * xbar1 + CONTRACT * w1)
                fxcc = value(xcc)
                if less(fxcc, fsim[2]):
                    sim[2], fsim[2] = xcc, fxcc
                else:
                    shrink = True
            if shrink:
                for j in (1, 2):
                    b0, b1 = sim[0]
                    sim[j] = clip(b0 + SHRINK * (sim[j][0] - b0), b1 + SHRINK * (sim[j][1] - b1))
                    fsim[j] = value(sim[j])
            iterations += 1
        except _Exhausted:
            pass
        ordered()
    best = sim[0]
    return (best[0], best[1]), exact(fsim[0])
