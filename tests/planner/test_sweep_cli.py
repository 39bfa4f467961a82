"""The pool sweep's command line: resumable after a kill, no duplicates, manifest, and a local single-node Ray.

Real (coarse) simulations, so these are slow tests (``make test-all``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from labpour.core.testing import eventually

COARSE = [
    "--containers",
    "Gibco_500mL",
    "--per-container",
    "4",
    "--particle-radius",
    "0.004",
    "--angular-speed",
    "30",
    "--map-cell-radii",
    "2.5",
]


def sweep_cmd(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "labpour.planner.sim.sweep", "run", "--out", str(out), "--workers", "1", *COARSE, *extra]


def lines(path: Path) -> list[dict]:
    return [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()] if path.exists() else []


def keys(records: list[dict]) -> list[tuple]:
    return [(r["container"], r["requested_start_volume_ml"], r["stop_angle_deg"], r["hold_s"]) for r in records]


@pytest.mark.slow
def test_killed_sweep_continues_without_duplicates(tmp_path):
    out = tmp_path / "pool"
    proc = subprocess.Popen(sweep_cmd(out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)

    def a_pour_written() -> bool:
        assert proc.poll() is None, "sweep ended early"
        return len(lines(out / "pours.jsonl")) >= 1

    try:
        eventually(a_pour_written, 600, what="a finished pour in pours.jsonl", interval_s=1.0)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the sweep and the pour it was running
        proc.wait()
    first = lines(out / "pours.jsonl")
    subprocess.run(sweep_cmd(out, "--limit", "1"), check=True, capture_output=True, timeout=600)
    after = lines(out / "pours.jsonl")
    assert len(after) == len(first) + 1
    assert len(set(keys(after))) == len(after)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["pours"] == len(after) and manifest["engine"].startswith("pysplishsplash")
    assert "pour" in (out / "progress.log").read_text()
    # export writes the shippable files
    ship = tmp_path / "ship"
    subprocess.run(
        [sys.executable, "-m", "labpour.planner.sim.sweep", "export", "--out", str(out), "--to", str(ship)],
        check=True,
        capture_output=True,
    )
    assert len((ship / "pours.csv").read_text().splitlines()) == len(after) + 1
    assert (ship / "curves.npz").stat().st_size > 0


@pytest.mark.slow
def test_sweep_on_a_local_ray(tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "pool"
    subprocess.run(sweep_cmd(out, "--ray", "local", "--limit", "1"), check=True, capture_output=True, timeout=900)
    records = lines(out / "pours.jsonl")
    assert len(records) == 1 and records[0]["particles"] > 0
