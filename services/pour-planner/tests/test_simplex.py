"""The planner's Nelder–Mead gives scipy's answers to the last bit, on the kinds of function a plan refines."""

import math

import numpy as np
import pytest
from scipy.optimize import minimize

from labpour.planner.simplex import minimize_bounded

BOUNDS = ((2.0, 50.0), (0.2, 1.8))


def scipy_answer(f, x0, bounds, xatol, fatol):
    res = minimize(
        lambda p: f(float(p[0]), float(p[1])),
        np.array(x0),
        method="Nelder-Mead",
        bounds=list(bounds),
        options={"xatol": xatol, "fatol": fatol},
    )
    return (float(res.x[0]), float(res.x[1])), float(res.fun)


FUNCTIONS = {
    # a plan's cost: |received - target| + 0.3 spill, with a gush past some angle and a spill limit's penalty
    "cost": lambda a, h: abs(0.8 * a * (0.5 + h) - 30.0) + 0.3 * max(0.0, a - 30.0) * h + 100.0 * max(0.0, 0.1 * a - 4.0),
    "smooth": lambda a, h: (a - 17.3) ** 2 + 40.0 * (h - 1.1) ** 2 + 0.5 * a * h,
    "flat": lambda a, h: 7.0 if a < 20.0 else 7.0 + math.sin(a) * h,  # no slope at all where it starts
    "at the bound": lambda a, h: -a - h,  # the least point is a corner of the box
    "oscillating": lambda a, h: math.sin(3 * a) * math.cos(7 * h) + 0.01 * a,
}


@pytest.mark.parametrize("name", FUNCTIONS)
@pytest.mark.parametrize("x0", [(10.0, 1.0), (49.9, 1.79), (2.0, 0.2), (0.0, 1.0), (60.0, 3.0), (25.0, 0.0)])
def test_same_answer_as_scipy(name, x0):
    f = FUNCTIONS[name]
    bounds = ((-1.0, 50.0), (-0.5, 1.8)) if 0.0 in x0 else BOUNDS  # a zero coordinate inside the box
    assert minimize_bounded(f, x0, bounds, 1e-3, 1e-4) == scipy_answer(f, x0, bounds, 1e-3, 1e-4)


def test_same_answer_as_scipy_when_the_evaluations_run_out():
    calls = []

    def f(a, h):  # falls without end: the simplex keeps expanding
        calls.append(1)
        return a + 2.0 * h

    wide = ((-1e300, 1e300), (-1e300, 1e300))
    ours = minimize_bounded(f, (10.0, 1.0), wide, 1e-3, 1e-4)
    assert len(calls) == 400
    assert ours == scipy_answer(f, (10.0, 1.0), wide, 1e-3, 1e-4)


@pytest.mark.parametrize("name", FUNCTIONS)
@pytest.mark.parametrize("x0", [(10.0, 1.0), (49.9, 1.79), (2.0, 0.2), (60.0, 3.0)])
def test_an_estimate_within_its_margin_changes_nothing(name, x0):
    # the estimate is off by up to the margin, differently at every point: the path, the answer and its value are
    # still the function's own, the estimate deciding the comparisons it can and the function the rest
    f = FUNCTIONS[name]
    margin = 1e-6
    exact_calls = []

    def counted(a, h):
        exact_calls.append((a, h))
        return f(a, h)

    def estimate(a, h):
        return f(a, h) + margin * math.sin(1e4 * a + 1e3 * h)

    want = scipy_answer(f, x0, BOUNDS, 1e-3, 1e-4)
    assert minimize_bounded(counted, x0, BOUNDS, 1e-3, 1e-4, estimate=estimate, margin=margin) == want
    assert len(exact_calls) < 40  # the estimate decided most comparisons


def test_an_estimate_decides_near_ties_by_the_function():
    # two points a rounding apart whose estimates are in the wrong order: the function's own order decides
    f = FUNCTIONS["at the bound"]

    def estimate(a, h):
        return f(a, h) - 1e-7 * a  # lower the farther out: wrong for the order of points within 1e-7 of each other

    want = scipy_answer(f, (10.0, 1.0), BOUNDS, 1e-3, 1e-4)
    assert minimize_bounded(f, (10.0, 1.0), BOUNDS, 1e-3, 1e-4, estimate=estimate, margin=1e-4) == want
