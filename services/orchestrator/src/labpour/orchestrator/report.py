"""The demo's report: an HTML page with PNG figures made from finished runs.

Everything here is read from public APIs: the orchestrator's runs (step results, images) and the
gateway's execution records (the twin's true volumes at each step, the simulated robot time).
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from jinja2 import Environment, PackageLoader, StrictUndefined, select_autoescape
from matplotlib.patches import Rectangle

MASK_COLOURS = {"vessel": (0, 120, 255), "liquid": (255, 60, 0), "content": (255, 60, 0), "opening": (0, 200, 80)}

# The paper's mean execution times on the real UR5e (s), for comparison in the report.
PAPER_WORKFLOW_S = {"analyze-growth": 78.3, "change-media": 461.4, "passage": 841.2}

# The page is templates/report.html.j2, every value escaped by Jinja2 (the run's names and reasons are text).
TEMPLATES = Environment(
    loader=PackageLoader("labpour.orchestrator", "templates"),
    autoescape=select_autoescape(default=True, default_for_string=True),
    undefined=StrictUndefined,
    keep_trailing_newline=True,
)
ESTIMATE_HEAD = ["estimate", "camera mL", "inventory before mL", "fused mL (± sd)", "twin mL", "camera error", "fused error"]
DOSE_HEAD = ["added liquid", "target mL", "pours", "weighed mL", "received (twin) mL", "error mL", "spilled mL"]
POUR_HEAD = ["pour", "aimed at mL", "planned mL", "weighed mL", "received (twin) mL", "error"]


@dataclass
class RunRecord:
    run: dict[str, Any]
    wall_s: float
    executions: dict[str, dict[str, Any]] = field(default_factory=dict)  # execution id → record
    images: dict[str, bytes] = field(default_factory=dict)  # image path → PNG
    true_confluence: float | None = None  # the twin's, for comparison with the analysis


def doses(run: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per add-liquid module of a run (``GET /runs/{id}``): its target, how many pours it took,
    what the balance weighed and what the twin says arrived (the sum over its pours)."""
    rows: dict[str, dict[str, Any]] = {}
    for step in run.get("steps", []):
        if step["module"] != "add-liquid" or step["kind"] not in ("pour", "weigh") or step["status"] != "succeeded":
            continue
        tag = step["id"].split(".", 1)[0]
        row = rows.setdefault(
            tag,
            {
                "module": tag,
                "target_ml": None,
                "pours": 0,
                "weighed_ml": None,
                "received_ml": 0.0,
                "poured_ml": 0.0,
                "spilled_ml": 0.0,
                "first_planned_ml": None,
            },
        )
        result = step["result"]
        if step["kind"] == "pour":
            row["pours"] += 1
            if row["pours"] == 1:
                row["first_planned_ml"] = result["predicted_received_ml"]
            for key in ("received_ml", "poured_ml", "spilled_ml"):
                row[key] += float(result.get(key) or 0.0)
        elif "measured_ml" in result and "target_ml" in result:
            row["weighed_ml"], row["target_ml"] = result["measured_ml"], result["target_ml"]
    return list(rows.values())


def true_volume_before(record: RunRecord, step_index: int, name: str) -> float | None:
    """The twin's volume of ``name`` at a step: from the next pour/empty from it (the twin reports the
    source's volume before it), else from the execution records' final states before the step."""
    # In every workflow an estimate is followed by a pour from the estimated container.
    for step in record.run["steps"][step_index:]:
        if step["kind"] in ("pour", "empty"):
            if "twin_source_before_ml" in step["result"]:
                return float(step["result"]["twin_source_before_ml"])
            break
    for step in reversed(record.run["steps"][:step_index]):
        execution = record.executions.get(step.get("execution_id") or "")
        if not execution:
            continue
        objects = (execution.get("final_state") or {}).get("objects") or {}
        if name in objects:
            return float(objects[name].get("liquid_ml"))
    return None


def _save(fig: Any, path: Path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


def timeline_figure(record: RunRecord, path: Path) -> str:
    steps = [s for s in record.run["steps"] if s["status"] == "succeeded"]
    modules = list(dict.fromkeys(s["module"] for s in steps))
    colours = {m: plt.get_cmap("tab20")(i % 20) for i, m in enumerate(modules)}
    fig, ax = plt.subplots(figsize=(11, 0.22 * len(steps) + 1.5))
    t = 0.0
    robot = 0.0
    for row, step in enumerate(steps):
        if step["simulated_s"] is not None:
            duration = step["simulated_s"]
            robot += duration
            ax.barh(row, max(duration, 0.2), left=t, color=colours[step["module"]], edgecolor="none")
        else:  # computing (vision, planner): its wall time, hatched
            duration = step["wall_s"] or 0.0
            ax.barh(row, max(duration, 0.2), left=t, color="white", edgecolor=colours[step["module"]], hatch="////")
        t += duration
    ax.set_yticks(range(len(steps)), [s["id"] for s in steps], fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("simulated robot time at real speed (s); hatched: computing steps at their wall time")
    ax.set_title(
        f"{record.run['workflow']}: {robot:.1f} s robot time (+{t - robot:.1f} s computing), "
        f"{record.wall_s:.1f} s wall time on the twin"
    )
    handles = [Rectangle((0, 0), 1, 1, color=colours[m]) for m in modules]
    ax.legend(handles, modules, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return _save(fig, path)


def pour_figure(step: dict[str, Any], plan: dict[str, Any], path: Path) -> str:
    traj = plan["trajectory"]
    times = [w["t_s"] for w in traj["waypoints"]]
    angles = [w["angle_deg"] for w in traj["waypoints"]]
    xs = [w["tcp_pose"][0] for w in traj["waypoints"]]
    zs = [w["tcp_pose"][2] for w in traj["waypoints"]]
    fig, axes = plt.subplots(1, 2, figsize=(8.4, 3.4))
    axes[0].plot(times, angles)
    axes[0].axhline(plan["stop_angle_deg"], ls="--", lw=0.8, color="grey")
    axes[0].set_xlabel("t (s)")
    axes[0].set_ylabel("pouring angle θ (deg)")
    axes[0].set_title("planned rotation")
    axes[1].plot(xs, zs, marker=".", ms=2)
    axes[1].plot([traj["exit_point"][0]], [traj["exit_point"][2]], "rx", label="liquid exit point")
    axes[1].set_xlabel("TCP x (m)")
    axes[1].set_ylabel("TCP z (m)")
    axes[1].set_title("TCP path (base frame)")
    axes[1].legend(fontsize=7)
    axes[1].axis("equal")
    fig.suptitle(
        f"{step['id']}: target {plan['target_volume_ml']:.1f} mL from {plan['start_volume_ml']:.0f} mL "
        f"({plan['container']} → {plan['receiver']})",
        fontsize=9,
    )
    return _save(fig, path)


def received_curve_figure(step: dict[str, Any], plan: dict[str, Any], path: Path) -> str | None:
    """The planner's received-volume curve (the nearest simulated pour) against the target and what the
    twin delivered; None when the plan carries no curve."""
    curve = plan.get("received_curve") or []
    if not curve:
        return None
    fig, ax = plt.subplots(figsize=(5.6, 3.4))
    ax.plot([p["t_s"] for p in curve], [p["received_ml"] for p in curve], label="nearest simulated pour")
    ax.axhline(plan["target_volume_ml"], ls="--", color="grey", label="target")
    ax.axhline(plan["predicted_received_ml"], ls=":", color="tab:green", label="planned")
    received = step["result"].get("received_ml")
    if received is not None:
        ax.axhline(received, color="tab:red", lw=1, label="received (twin)")
    ax.set_xlabel("t from the start of the rotation (s)")
    ax.set_ylabel("received volume (mL)")
    source = plan.get("curve_pour") or {}
    units = {"start_volume_ml": ("from", "{:.0f} mL"), "stop_angle_deg": ("stop", "{:.1f}°"), "hold_s": ("hold", "{:.1f} s")}
    detail = ", ".join(
        f"{units[k][0]} {units[k][1].format(v)}" if k in units else f"{k} {v:g}"
        for k, v in source.items()
        if isinstance(v, int | float)
    )
    ax.set_title(f"{step['id']}: received-volume curve" + (f"\n(simulated pour {detail})" if detail else ""), fontsize=9)
    ax.legend(fontsize=7)
    return _save(fig, path)


def volumes_figure(rows: list[dict[str, Any]], dosed: list[dict[str, Any]], path: Path) -> str:
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    if rows:
        labels = [r["step"].split(".")[0] for r in rows]
        x = range(len(rows))
        axes[0].bar([i - 0.3 for i in x], [r["camera_ml"] for r in rows], 0.2, label="camera (vision)")
        axes[0].bar([i - 0.1 for i in x], [r["prior_ml"] or 0 for r in rows], 0.2, label="inventory before")
        axes[0].bar(
            [i + 0.1 for i in x],
            [r["believed_ml"] for r in rows],
            0.2,
            label="fused (planned from)",
            yerr=[r["believed_sd_ml"] or 0 for r in rows],
            capsize=3,
        )
        axes[0].bar([i + 0.3 for i in x], [r["true_ml"] or 0 for r in rows], 0.2, label="twin's true volume")
        axes[0].set_xticks(list(x), labels, fontsize=7, rotation=15)
        axes[0].set_ylabel("mL")
        axes[0].set_title("volume estimates vs the twin")
        axes[0].legend(fontsize=7)
    if dosed:
        x = range(len(dosed))
        axes[1].bar([i - 0.3 for i in x], [d["target_ml"] or 0 for d in dosed], 0.2, label="target")
        axes[1].bar([i - 0.1 for i in x], [d["first_planned_ml"] or 0 for d in dosed], 0.2, label="first pour planned")
        axes[1].bar([i + 0.1 for i in x], [d["weighed_ml"] or 0 for d in dosed], 0.2, label="weighed (balance)")
        axes[1].bar([i + 0.3 for i in x], [d["received_ml"] for d in dosed], 0.2, label="received (twin)")
        axes[1].set_xticks(list(x), [f"{d['module']}\n{d['pours']} pours" for d in dosed], fontsize=7)
        axes[1].set_ylabel("mL")
        axes[1].set_title("poured vs target")
        axes[1].legend(fontsize=7)
    return _save(fig, path)


def camera_figure(views: list[dict[str, Any]], images: dict[str, bytes], path: Path) -> str | None:
    """The camera view with the vision service's masks over it (when it returned masks)."""
    from PIL import Image

    panels = []
    for view in views:
        png = images.get(view.get("image", ""))
        if png is None:
            continue
        base = Image.open(io.BytesIO(png)).convert("RGB")
        overlays = []
        for mask_name, mask_path in (view.get("masks") or {}).items():
            mask_png = images.get(mask_path)
            if mask_png is None:
                continue
            colour = MASK_COLOURS.get(mask_name, (255, 0, 255))
            mask = Image.open(io.BytesIO(mask_png)).convert("L").resize(base.size)
            overlays.append((mask, colour))
        panels.append((base, overlays, view))
    if not panels:
        return None
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 4))
    axes = axes if len(panels) > 1 else [axes]
    for ax, (base, overlays, view) in zip(axes, panels, strict=True):
        ax.imshow(base)
        for mask, colour in overlays:
            rgba = Image.new("RGBA", base.size, colour + (0,))
            rgba.putalpha(mask.point(lambda v: 110 if v > 127 else 0))
            ax.imshow(rgba)
        conf = view.get("confidence")
        ax.set_title(
            f"estimate {view['volume_ml']:.1f} mL" + (f", confidence {conf:.2f}" if conf is not None else ""), fontsize=9
        )
        ax.axis("off")
    return _save(fig, path)


def _fmt(value: float | None, spec: str) -> str:
    return "" if value is None else format(value, spec)


def write_report(records: list[RunRecord], out: Path, speed: str) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.glob("*.png"):  # figures of an earlier report (other step numbers) would linger beside it
        stale.unlink()
    sections: list[dict[str, Any]] = []
    summary_rows: list[list[str]] = []
    for record in records:
        run = record.run
        wf = run["workflow"]
        figures: list[tuple[str, str]] = [(timeline_figure(record, out / f"{wf}-timeline.png"), "step timeline")]
        estimates = []
        for step in run["steps"]:
            if step["kind"] == "estimate" and step["status"] == "succeeded":
                name = step["result"]["object"]
                true_ml = step["result"].get("twin_true_volume_ml")
                if true_ml is None:
                    true_ml = true_volume_before(record, step["index"], name)
                result = step["result"]
                estimates.append(
                    {
                        "step": step["id"],
                        "camera_ml": result.get("camera_volume_ml", result["volume_ml"]),
                        "prior_ml": result.get("prior_volume_ml"),
                        "believed_ml": result["volume_ml"],
                        "believed_sd_ml": result.get("volume_sd_ml"),
                        "true_ml": true_ml,
                    }
                )
                cam = camera_figure(step["result"].get("views", []), record.images, out / f"{wf}-{step['index']:03d}-camera.png")
                if cam:
                    figures.append((cam, f"camera view of {name} ({step['id']})"))
        pours = []
        by_id = {s["id"]: s for s in run["steps"]}
        for step in run["steps"]:
            if step["kind"] != "pour" or step["status"] != "succeeded":
                continue
            part = step["id"].rsplit(".", 1)[0]  # the pour's plan and weighing share its prefix
            plan = by_id.get(part + ".plan", {}).get("result", {}).get("plan")
            weighed = by_id.get(part + ".weigh")
            pours.append(
                {
                    "step": step["id"],
                    "target_ml": step["result"]["target_ml"],
                    "planned_ml": step["result"]["predicted_received_ml"],
                    "weighed_ml": (weighed or {}).get("result", {}).get("pour_measured_ml"),
                    "received_ml": step["result"].get("received_ml", 0.0),
                }
            )
            if plan:
                figures.append(
                    (pour_figure(step, plan, out / f"{wf}-{step['index']:03d}-pour.png"), f"planned pour {step['id']}")
                )
                curve = received_curve_figure(step, plan, out / f"{wf}-{step['index']:03d}-received-curve.png")
                if curve:
                    figures.append(
                        (
                            curve,
                            f"received volume over time of the simulated pour nearest to the plan of "
                            f"{step['id']}, with the target and the twin's received volume",
                        )
                    )
        dosed = doses(run)
        if estimates or dosed:
            figures.append((volumes_figure(estimates, dosed, out / f"{wf}-volumes.png"), "volumes"))
        analysis = next((s["result"] for s in run["steps"] if s["kind"] == "analyze" and s["status"] == "succeeded"), None)
        if analysis and analysis.get("image") in record.images:
            name = f"{wf}-microscope.png"
            (out / name).write_bytes(record.images[analysis["image"]])
            figures.insert(
                1,
                (
                    name,
                    f"microscope image: confluence {analysis.get('confluence_pct', 0):.1f} %, "
                    f"{analysis.get('cell_count')} cells (vision /analyze-cells)",
                ),
            )
        sim = run["simulated_robot_s"]
        summary_rows.append(
            [wf, run["status"], f"{record.wall_s:.1f}", f"{sim:.1f}", f"{PAPER_WORKFLOW_S.get(wf, float('nan')):.1f}"]
        )
        tables = [
            {
                "head": ESTIMATE_HEAD,
                "rows": [
                    [
                        e["step"],
                        f"{e['camera_ml']:.1f}",
                        _fmt(e["prior_ml"], ".1f"),
                        f"{e['believed_ml']:.1f} ± {_fmt(e['believed_sd_ml'], '.1f')}",
                        _fmt(e["true_ml"], ".1f"),
                        _fmt(None if e["true_ml"] is None else e["camera_ml"] - e["true_ml"], "+.1f"),
                        _fmt(None if e["true_ml"] is None else e["believed_ml"] - e["true_ml"], "+.1f"),
                    ]
                    for e in estimates
                ],
            },
            {
                "head": DOSE_HEAD,
                "rows": [
                    [
                        d["module"],
                        _fmt(d["target_ml"], ".1f"),
                        str(d["pours"]),
                        _fmt(d["weighed_ml"], ".2f"),
                        f"{d['received_ml']:.2f}",
                        _fmt(None if d["target_ml"] is None else d["received_ml"] - d["target_ml"], "+.2f"),
                        f"{d['spilled_ml']:.1f}",
                    ]
                    for d in dosed
                ],
            },
            {
                "head": POUR_HEAD,
                "rows": [
                    [
                        p["step"],
                        f"{p['target_ml']:.1f}",
                        f"{p['planned_ml']:.1f}",
                        _fmt(p["weighed_ml"], ".2f"),
                        f"{p['received_ml']:.2f}",
                        f"{p['received_ml'] - p['target_ml']:+.1f}",
                    ]
                    for p in pours
                ],
            },
        ]
        sections.append(
            {
                "workflow": wf,
                "run_id": run["run_id"],
                "flask": run["flask"],
                "status": run["status"],
                "steps": len(run["steps"]),
                "simulated_s": f"{sim:.1f}",
                "wall_s": f"{record.wall_s:.1f}",
                "reason": run.get("reason"),
                "true_confluence": f"{100 * record.true_confluence:.1f}"
                if analysis and record.true_confluence is not None
                else None,
                "analysis": json.dumps({k: v for k, v in analysis.items() if not isinstance(v, dict | list)})
                if analysis
                else None,
                "tables": [t for t in tables if t["rows"]],
                "figures": [{"name": name, "caption": caption} for name, caption in figures],
            }
        )
    page = TEMPLATES.get_template("report.html.j2").render(speed=speed, summary=summary_rows, sections=sections)
    index = out / "index.html"
    index.write_text(page)
    return index
