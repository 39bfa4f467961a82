"""Cross-validated RMSE of the planner's received-volume prediction on the pool, per pair, in three stages.

    python -m bench.planner.bench_surface_cv [--folds 10] [--seed 0] [--pool DIR]

For every pair the planner plans (``Planner``: at least ``MIN_POURS`` pours), the pours are dealt to ``--folds``
folds: pour i of the pair (in the pool's order) goes to fold ``permutation[i] % folds``, with the permutation
from ``numpy.random.default_rng(seed).permutation`` (``--seed`` 0 unless told, so every run deals the same
folds). Each fold is held out in turn and ``PairModel`` is built on the other pours, as the planner builds it,
and predicts the held-out pours' received volume (``PairModel.predict_rows``):

- ``no_hinges``: the monotone surfaces fitted without their excess hinges (``PairModel(..., hinges=False)``),
  without the residual correction;
- ``hinges``: the surfaces as the planner fits them (each keeps its hinges where its own 5-fold
  cross-validation within the training pours says they predict better), without the correction;
- ``corrected``: those surfaces with the residual correction (``surface.ResidualCorrection``): what plans use.

RMSE over every pour of the pair, each predicted once, by the model that did not see it. Results:
``bench/results/planner_surface_cv.md`` and ``.json``, with date, commit and machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bench.results import arguments, write_json, write_markdown
from labpour.core.provenance import machine
from labpour.planner.planner import MIN_POURS, PairModel
from labpour.planner.pool import Pool, PoolSlice, shipped_pool_dir

NAME = "planner_surface_cv"
VARIANTS = ("no_hinges", "hinges", "corrected")


def subset(sl: PoolSlice, index: NDArray[np.intp]) -> PoolSlice:
    """The pours ``index`` of a pair (every per-pour array taken at them)."""
    taken: dict[str, Any] = {
        f.name: getattr(sl, f.name)[index] for f in dataclasses.fields(sl) if isinstance(getattr(sl, f.name), np.ndarray)
    }
    return dataclasses.replace(sl, **taken, rows=[sl.rows[i] for i in index])


def folds_of(n: int, folds: int, seed: int) -> NDArray[np.intp]:
    """The fold of each of ``n`` pours: its place in a seeded permutation, modulo ``folds``."""
    return np.asarray(np.random.default_rng(seed).permutation(n) % folds, dtype=np.intp)


def cross_validate(sl: PoolSlice, folds: int, seed: int) -> dict[str, Any]:
    """Held-out received-volume predictions of every pour of ``sl`` in each variant, and their RMSE (mL)."""
    fold = folds_of(len(sl), folds, seed)
    x = sl.inputs
    predicted = {v: np.full(len(sl), np.nan) for v in VARIANTS}
    for k in range(folds):
        held = np.flatnonzero(fold == k)
        train = subset(sl, np.flatnonzero(fold != k))
        plain = PairModel(train, hinges=False)
        fitted = PairModel(train)
        predicted["no_hinges"][held] = plain.predict_rows(x[held], correction=False)[0]
        predicted["hinges"][held] = fitted.predict_rows(x[held], correction=False)[0]
        predicted["corrected"][held] = fitted.predict_rows(x[held])[0]
    full = PairModel(sl)
    return {
        "container": sl.container,
        "receiver": sl.receiver,
        "pours": len(sl),
        "received_ml_std": float(np.std(sl.received_ml)),
        "hinges_on_the_whole_pool": {"poured": bool(full.poured.excess_knots.size), "spill": bool(full.spill.excess_knots.size)},
        "rmse_ml": {v: math.sqrt(float(np.mean((p - sl.received_ml) ** 2))) for v, p in predicted.items()},
    }


def markdown(result: dict[str, Any]) -> list[str]:
    lines = [
        f"- pool: `{result['pool']}` ({result['pool_hash']}); {result['folds']}-fold cross-validation, folds from "
        f"`numpy.random.default_rng({result['seed']}).permutation` (pour i in fold permutation[i] mod {result['folds']})",
        f"- {result['arguments']}",
        "- no hinges: the surfaces fitted with `hinges=False`; hinges: as the planner fits them (kept where their own "
        "5-fold cross-validation says so); corrected: with the residual correction (`surface.ResidualCorrection`), as "
        "plans predict. Each pour predicted once, by the model built without its fold.",
        "",
        "| pair | pours | std of received mL | RMSE mL, no hinges | RMSE mL, hinges | RMSE mL, corrected | "
        "hinges kept on the whole pool (poured, spill) |",
        "|---|---|---|---|---|---|---|",
    ]
    for p in result["pairs"]:
        r, kept = p["rmse_ml"], p["hinges_on_the_whole_pool"]
        lines.append(
            f"| {p['container']} → {p['receiver']} | {p['pours']} | {p['received_ml_std']:.2f} | {r['no_hinges']:.2f} | "
            f"{r['hinges']:.2f} | {r['corrected']:.2f} | {'yes' if kept['poured'] else 'no'}, "
            f"{'yes' if kept['spill'] else 'no'} |"
        )
    return [*lines, ""]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--folds", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0, help="of the permutation that deals the pours to folds")
    ap.add_argument("--pool", type=Path, default=None, help="pool folder (default: the shipped pool)")
    args = ap.parse_args()
    started_on = machine()
    folder = (args.pool or shipped_pool_dir()).resolve()
    pool = Pool.load(folder)
    slices = [sl for c, r in pool.pairs() if (sl := pool.slice(c, r)) is not None and len(sl) >= MIN_POURS]
    result: dict[str, Any] = {
        "pool": "shipped" if args.pool is None else str(folder),
        "pool_hash": pool.digest,
        "folds": args.folds,
        "seed": args.seed,
        "arguments": arguments(args),
        "pairs": [],
    }
    for sl in slices:
        pair = cross_validate(sl, args.folds, args.seed)
        result["pairs"].append(pair)
        r = pair["rmse_ml"]
        print(f"{sl.container} → {sl.receiver}: " + ", ".join(f"{v} {r[v]:.2f} mL" for v in VARIANTS), flush=True)
    lines = markdown(result)
    title = "Planner surfaces: cross-validated RMSE of the received volume"
    path = write_markdown(NAME, title, lines, started_on=started_on)
    write_json(NAME, result, started_on=started_on)
    print(f"written: {path}, {path.with_suffix('.json')}")


if __name__ == "__main__":
    main()
