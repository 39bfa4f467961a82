# LabPour: `make demo` and `make test` work on a fresh machine; both set up .venv themselves.
SHELL := /bin/bash
.SHELLFLAGS := -o pipefail -c
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DISTS := libs/core[geometry] libs/render[scene] services/pour-planner[sim,report] services/robot-gateway[calibrate] services/vision[train] services/orchestrator[report,postgres]
# This machine's pip configuration names local wheel folders that may not exist; pip warns once per package.
PIP_NOISE := { grep -v "^WARNING: Location 'file://" || true; }
# The lock: every dependency's and tool's version, resolved by `make lock` from DISTS and requirements-dev.txt;
# `make venv` and the images' builds install under it (pip -c), so a fresh clone gets the versions CI tested.
LOCK := constraints.txt
INSTALL_INPUTS := Makefile requirements-dev.txt $(LOCK) $(wildcard libs/*/pyproject.toml) $(wildcard services/*/pyproject.toml)

.PHONY: venv lock browser test test-fast test-all test-slow demo up down status bench lint format clean vision-retrain \
	vision-data vision-level vision-paper planner-pool planner-report compose-test

venv: $(STAMP)

# Re-installs only when a pyproject, the dev requirements or this file changed.
$(STAMP): $(INSTALL_INPUTS)
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@echo "installing LabPour and its dependencies into $(VENV) (a few minutes on a fresh machine)"
	@$(PY) -m pip install -q --disable-pip-version-check -U pip 2>&1 | $(PIP_NOISE)
	@$(PY) -m pip install -q --disable-pip-version-check -c $(LOCK) $(addprefix -e ,$(DISTS)) -r requirements-dev.txt \
		2>&1 | $(PIP_NOISE)
	@touch $@

# Re-resolve the lock after a dependency changed in a pyproject.toml or requirements-dev.txt (needs the package
# index, a few minutes): pip resolves what `make venv` installs from package metadata alone (--dry-run, nothing
# installed; --ignore-installed so the venv's own packages do not stand in) and scripts/lock.py pins the result.
# Needs only the venv's pip, so it runs while the venv cannot be installed under the old lock.
lock:
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@mkdir -p var/lock
	$(PY) -m pip install -q --disable-pip-version-check --dry-run --ignore-installed --report var/lock/report.json \
		$(addprefix -e ,$(DISTS)) -r requirements-dev.txt 2>&1 | $(PIP_NOISE)
	$(PY) scripts/lock.py var/lock/report.json $(LOCK)

# The console's browser test drives Debian's chromium (Playwright comes with requirements-dev.txt). Installed
# here where it can be (root with apt-get, as in CI); elsewhere that test is skipped and says why.
browser:
	@if ! command -v chromium >/dev/null 2>&1 && [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
		echo "installing chromium for the console's browser test (apt-get)"; \
		{ apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; } \
			|| echo "chromium could not be installed: the console's browser test will be skipped"; \
	fi

test: venv browser
	$(PY) -m pytest

# The fast tier: no live stack (e2e) and no simulation (sim); markers by directory in conftest.py.
test-fast: venv
	$(PY) -m pytest -m "not slow and not e2e and not sim"

# Slow tests (marked `slow`) are left out of `make test`; this runs them too.
test-all: venv browser
	$(PY) -m pytest -m "slow or not slow"

test-slow: venv browser
	$(PY) -m pytest -m slow

demo: venv
	$(PY) -m labpour.orchestrator.demo

up: venv
	$(PY) -m labpour.core.stack up

down:
	@if [ -x $(PY) ]; then $(PY) -m labpour.core.stack down; fi

status: venv
	$(PY) -m labpour.core.stack status

# Long, and not part of `make test`: builds every image, then runs the stack, the demo and a down / up on a
# Docker engine (one it starts if none answers), and removes all of it (scripts/compose/compose-test.sh).
compose-test:
	scripts/compose/compose-test.sh

bench: venv
	$(PY) -m bench

# The same checks as .pre-commit-config.yaml. scripts/format-all.sh formats the tree and applies ruff's fixes.
lint: venv
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m mypy libs/core/src
	$(PY) -m mypy libs/render/src
	$(PY) -m mypy services/pour-planner/src
	$(PY) -m mypy --strict services/robot-gateway/src
	$(PY) -m mypy --strict services/vision/src
	$(PY) -m mypy --strict services/orchestrator/src

format: venv
	scripts/format-all.sh

VISION_MODELS := services/vision/src/labpour/vision/models

# Long jobs (hours on this CPU); each shows progress, resumes where it stopped, and writes files to look at.
# Render the synthetic dataset, train SDE and LVE, evaluate, export ONNX into the vision package (docs/vision.md).
vision-retrain: venv
	nice -n 10 $(PY) -m labpour.vision.retrain --count 5451 --sde-minutes 120 --lve-minutes 30

# The level reader's renders (600 views of the catalogue, 1,000 from the cell camera's mount and 200 from its
# two sides of the media bottle and flask at the twin's 8 spp: about 40 min on two cores shared with other work,
# each folder's generate_summary.json says how long; resumable),
# then its training and export (under 20 min: the three members side by side).
vision-data: venv
	nice -n 10 $(PY) -m labpour.vision.level.data --out var/vision/level --count 600 --workers 2
	nice -n 10 $(PY) -m labpour.vision.level.data --out var/vision/level-cell --count 1000 --seed 9000 --workers 2 \
		--vessels Gibco_500mL,Cell_Flask_160mL --elevation-deg 40,50 --distance-m 0.25,0.35
	nice -n 10 $(PY) -m labpour.vision.level.data --out var/vision/level-twin --count 200 --seed 12000 --workers 2 \
		--spp 8 --vessels Gibco_500mL,Cell_Flask_160mL --elevation-deg 42,48 --distance-m 0.27,0.33 \
		--azimuth-deg "160,200;250,290"

LEVEL_TRAIN := $(PY) -m labpour.vision.level.train --data var/vision/level var/vision/level-cell var/vision/level-twin \
	--out var/vision/runs/level --epochs 30 --members 3 --no-liquid-probability --column-stem --calibrate-on level-cell
# The strips once, then one process per member (one thread each: the reader is small), then the ensemble.
vision-level: vision-data
	nice -n 10 $(LEVEL_TRAIN) --prepare-only
	for member in 0 1 2; do nice -n 10 $(LEVEL_TRAIN) --member $$member --threads 1 & done; wait
	nice -n 10 $(LEVEL_TRAIN) --export $(VISION_MODELS)

# The paper's SDE + LVE on the level renders (docs/vision.md, "Method sde_lve"): ground-truth maps for the LVEs
# (raster renders at the SDE's camera, minutes), the SDE continued from the shipped one, then the depth LVEs trained on
# ground-truth maps and all three continued on the new SDE's maps, depth_volume last for 24 epochs on a cosine
# schedule; exported into the vision package (about 3 hours; time budgets, not epochs, end the other steps here).
LEVEL_RENDERS := --data var/vision/level --data var/vision/level-cell --data var/vision/level-twin
vision-paper: vision-data
	nice -n 10 $(PY) -m labpour.vision.level.data --out var/vision/lve-gt --count 2400 --seed 30000 --workers 2 \
		--width 320 --height 240 --focal-px 304.125 --spp 1 --method raster
	nice -n 10 $(PY) -m labpour.vision.level.data --out var/vision/lve-gt-cell --count 1200 --seed 40000 --workers 2 \
		--width 320 --height 240 --focal-px 304.125 --spp 1 --method raster \
		--vessels Gibco_500mL,Cell_Flask_160mL --elevation-deg 40,50 --distance-m 0.25,0.35
	nice -n 10 $(PY) -m labpour.vision.train sde $(LEVEL_RENDERS) --out var/vision/runs/sde-level \
		--init $(VISION_MODELS)/sde.onnx --lr 1e-3 --epochs 10 --max-minutes 50 --export $(VISION_MODELS)
	for variant in depth_volume depth; do \
		nice -n 10 $(PY) -m labpour.vision.train lve --variant $$variant --loss relative --mirror \
			--data var/vision/lve-gt --data var/vision/lve-gt-cell $(LEVEL_RENDERS) --source gt \
			--out var/vision/runs/lve-$$variant-gt --epochs 4 --max-minutes 12 || exit 1; \
	done
	nice -n 10 $(PY) -m labpour.vision.train lve --variant depth_volume --loss relative --mirror $(LEVEL_RENDERS) \
		--init var/vision/runs/lve-depth_volume-gt/lve_depth_volume.pt --out var/vision/runs/lve-depth_volume \
		--epochs 30 --max-minutes 10
	nice -n 10 $(PY) -m labpour.vision.train lve --variant depth_volume --loss relative --mirror $(LEVEL_RENDERS) \
		--init var/vision/runs/lve-depth_volume/lve_depth_volume.pt --out var/vision/runs/lve-depth_volume-lr3e-4 \
		--lr 3e-4 --epochs 30 --max-minutes 8
	nice -n 10 $(PY) -m labpour.vision.train lve --variant depth_volume --loss relative --mirror $(LEVEL_RENDERS) \
		--init var/vision/runs/lve-depth_volume-lr3e-4/lve_depth_volume.pt --out var/vision/runs/lve-depth_volume-cos \
		--lr 5e-4 --schedule cosine --epochs 24 --export $(VISION_MODELS)
	nice -n 10 $(PY) -m labpour.vision.train lve --variant depth --loss relative --mirror $(LEVEL_RENDERS) \
		--init var/vision/runs/lve-depth-gt/lve_depth.pt --out var/vision/runs/lve-depth \
		--epochs 30 --max-minutes 8 --export $(VISION_MODELS)
	nice -n 10 $(PY) -m labpour.vision.train lve --variant masks --loss relative --mirror $(LEVEL_RENDERS) \
		--init $(VISION_MODELS)/lve_masks.onnx --out var/vision/runs/lve-masks \
		--epochs 30 --max-minutes 5 --export $(VISION_MODELS)

# Extend the SPlisHSPlasH pour pool and export it into the planner package (docs/planner.md).
planner-pool: venv
	nice -n 10 $(PY) -m labpour.planner.sim.sweep run --out var/planner/pool --workers 2 \
		--continue-from services/pour-planner/src/labpour/planner/data/pool
	$(PY) -m labpour.planner.sim.sweep export --out var/planner/pool --to services/pour-planner/src/labpour/planner/data/pool

# The planner's figures (cost maps, spill vs received, leave-one-out, exit-point drift) from the shipped pool.
planner-report: venv
	$(PY) -m labpour.planner.analysis report --out services/pour-planner/reports

clean:
	rm -rf $(VENV) var .pytest_cache .ruff_cache .mypy_cache
