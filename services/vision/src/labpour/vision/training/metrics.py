"""Metrics, tables and plots: per-class IoU, scale-invariant and absolute log RMSE, volume RMSE/MAPE/R²."""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from labpour.vision.log_depth import LOG_DEPTH_EPS


class SegmentationDepthMeter:
    """Accumulates IoU per mask class (over all pixels) and, per depth head (per image), the scale-invariant
    log RMSE and the absolute one. The scale-invariant figure forgives an image's overall scale error; the
    LVE does not (a 20 % depth scale error is a 70 % volume error), so both are reported."""

    def __init__(self, names: tuple[str, ...]) -> None:
        self.names = names
        self.intersection = np.zeros(len(names))
        self.union = np.zeros(len(names))
        self.silog: dict[str, list[float]] = {n: [] for n in names}
        self.log_rmse: dict[str, list[float]] = {n: [] for n in names}
        self.gap: list[float] = []  # log(liquid / vessel depth) inside the liquid: what the LVE reads as height

    def add(
        self,
        pred_masks: np.ndarray,
        true_masks: np.ndarray,
        mask_valid: np.ndarray,
        roi: np.ndarray,
        pred_depths: np.ndarray,
        true_depths: np.ndarray,
        depth_valid: np.ndarray,
    ) -> None:
        """Arrays batched: masks/depths N×3×H×W, valid N×3, roi N×H×W."""
        for n in range(pred_masks.shape[0]):
            keep = roi[n] > 0
            for k in range(len(self.names)):
                if mask_valid[n, k]:
                    p, t = pred_masks[n, k] & keep, true_masks[n, k].astype(bool) & keep
                    self.intersection[k] += np.count_nonzero(p & t)
                    self.union[k] += np.count_nonzero(p | t)
                if depth_valid[n, k]:
                    inside = (true_depths[n, k] > 0) & keep
                    if inside.sum() >= 10:
                        d = pred_depths[n, k][inside] - np.log(true_depths[n, k][inside] + LOG_DEPTH_EPS)
                        self.silog[self.names[k]].append(float(np.sqrt(max(np.mean(d * d) - np.mean(d) ** 2, 0))))
                        self.log_rmse[self.names[k]].append(float(np.sqrt(np.mean(d * d))))

            if depth_valid[n, 0] and depth_valid[n, 1]:
                inside = (true_depths[n, 0] > 0) & (true_depths[n, 1] > 0) & keep
                if inside.sum() >= 10:
                    liquid_log, vessel_log = (np.log(true_depths[n, k][inside] + LOG_DEPTH_EPS) for k in (1, 0))
                    true_gap = liquid_log - vessel_log
                    d = (pred_depths[n, 1][inside] - pred_depths[n, 0][inside]) - true_gap
                    self.gap.append(float(np.sqrt(np.mean(d * d))))

    def result(self) -> dict[str, float]:
        out: dict[str, float] = {}
        ious = []
        for k, name in enumerate(self.names):
            if self.union[k] > 0:
                out[f"iou_{name}"] = float(self.intersection[k] / self.union[k])
                ious.append(out[f"iou_{name}"])
            if self.silog[name]:
                out[f"silog_rmse_{name}"] = float(np.mean(self.silog[name]))
                out[f"log_rmse_{name}"] = float(np.mean(self.log_rmse[name]))
        if ious:
            out["mean_iou"] = float(np.mean(ious))
        silogs = [out[k] for k in out if k.startswith("silog_rmse_")]
        if self.gap:
            out["liquid_vessel_gap_log_rmse"] = float(np.mean(self.gap))
        if silogs:
            out["mean_silog_rmse"] = float(np.mean(silogs))
            out["mean_log_rmse"] = float(np.mean([out[k] for k in out if k.startswith("log_rmse_")]))
        return out


def volume_metrics(true_ml: np.ndarray, pred_ml: np.ndarray) -> dict[str, float]:
    true_ml, pred_ml = np.asarray(true_ml, float), np.asarray(pred_ml, float)
    if len(true_ml) == 0:
        return {"n": 0}
    err = pred_ml - true_ml
    ss_res = float(np.sum(err**2))
    ss_tot = float(np.sum((true_ml - true_ml.mean()) ** 2))
    return {
        "n": int(len(true_ml)),
        "rmse_ml": float(math.sqrt(np.mean(err**2))),
        "mae_ml": float(np.mean(np.abs(err))),
        "mape_pct": float(np.mean(np.abs(err) / np.maximum(true_ml, 1e-6)) * 100),
        "r2": float(1 - ss_res / ss_tot) if ss_tot > 0 else float("nan"),
        "mean_true_ml": float(true_ml.mean()),
    }


def _indices_by_vessel(vessels: list[str]) -> dict[str, list[int]]:
    groups: dict[str, list[int]] = defaultdict(list)
    for i, v in enumerate(vessels):
        groups[v].append(i)
    return groups


def per_container(true_ml: np.ndarray, pred_ml: np.ndarray, vessels: list[str]) -> dict[str, dict[str, float]]:
    groups = _indices_by_vessel(vessels)
    return {v: volume_metrics(np.asarray(true_ml)[idx], np.asarray(pred_ml)[idx]) for v, idx in sorted(groups.items())}


def ratio_interval(true_ml: np.ndarray, pred_ml: np.ndarray) -> tuple[list[float], float | None]:
    """The 5 % and 95 % quantiles of true / predicted on the even half of a held-out split, and how often the
    odd half falls inside them: the served 90 % interval is the estimate times these ratios."""
    ratio = np.asarray(true_ml, float) / np.maximum(np.asarray(pred_ml, float), 1.0)  # below 1 mL a ratio says nothing
    fit, check = ratio[0::2], ratio[1::2]
    q = [float(np.quantile(fit, 0.05)), float(np.quantile(fit, 0.95))]
    coverage = float(np.mean((check >= q[0]) & (check <= q[1]))) if len(check) else None
    return q, coverage


def within_container_correlation(true_ml: np.ndarray, pred_ml: np.ndarray, vessels: list[str]) -> float:
    """Mean over containers (3 samples or more) of the Pearson correlation of estimate and truth: whether the
    estimate follows the fill within one vessel, which a model answering each vessel's mean does not."""
    rs = []
    for idx in _indices_by_vessel(vessels).values():
        t, p = np.asarray(true_ml, float)[idx], np.asarray(pred_ml, float)[idx]
        if len(idx) >= 3 and t.std() > 0 and p.std() > 0:
            rs.append(float(np.corrcoef(t, p)[0, 1]))
    return float(np.mean(rs)) if rs else float("nan")


def markdown_table(overall: dict[str, float], by_container: dict[str, dict[str, float]], title: str) -> str:
    lines = [
        f"### {title}",
        "",
        "| container | n | mean true mL | RMSE mL | MAE mL | MAPE % | R² |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, m in [*by_container.items(), ("**all**", overall)]:
        if m.get("n", 0) == 0:
            continue
        lines.append(
            f"| {name} | {m['n']} | {m['mean_true_ml']:.1f} | {m['rmse_ml']:.2f} | {m['mae_ml']:.2f} | "
            f"{m['mape_pct']:.2f} | {m['r2']:.3f} |"
        )
    return "\n".join(lines) + "\n"


def save_scatter(true_ml: np.ndarray, pred_ml: np.ndarray, vessels: list[str], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 6), dpi=110)
    names = sorted(set(vessels))
    cmap = plt.get_cmap("tab20")
    for i, name in enumerate(names):
        idx = [j for j, v in enumerate(vessels) if v == name]
        ax.scatter(np.asarray(true_ml)[idx], np.asarray(pred_ml)[idx], s=12, color=cmap(i % 20), label=name)
    hi = float(max(np.max(true_ml), np.max(pred_ml), 1.0)) * 1.05
    ax.plot([0, hi], [0, hi], "k--", lw=1)
    ax.set(xlim=(0, hi), ylim=(0, hi), xlabel="true volume (mL)", ylabel="predicted volume (mL)", title=title)
    ax.legend(fontsize=6, loc="upper left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def save_table_png(markdown: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [line.strip("|").split("|") for line in markdown.splitlines() if line.startswith("|")]
    header, body = rows[0], list(rows[2:])
    fig, ax = plt.subplots(figsize=(9, 0.35 * (len(body) + 2)), dpi=110)
    ax.axis("off")
    table = ax.table(
        cellText=[[c.strip().strip("*") for c in r] for r in body], colLabels=[c.strip() for c in header], loc="center"
    )
    table.auto_set_font_size(False)
    table.set_fontsize(7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def save_curves(history: list[dict[str, float]], path: Path, keys: list[str], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    for key in keys:
        xs = [h["epoch"] for h in history if key in h]
        ys = [h[key] for h in history if key in h]
        if xs:
            ax.plot(xs, ys, marker="o", label=key)
    ax.set(xlabel="epoch", title=title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
