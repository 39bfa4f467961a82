# The checks of `make lint`, before each commit: `pre-commit install` once (pre-commit is the developer's own
# tool, e.g. `pipx install pre-commit`; CI runs `make lint`). Local hooks run the venv's own ruff and mypy, so
# nothing is downloaded at hook time and the versions are the lock's (constraints.txt).
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: ruff-format
        name: ruff format --check
        entry: .venv/bin/ruff format --check --force-exclude
        language: system
        types_or: [python, pyi]
      # mypy checks a package as a whole, so each runs on its src/ folder when any file under it changed.
      - id: mypy-core
        name: mypy --strict libs/core/src
        entry: .venv/bin/python -m mypy libs/core/src
        language: system
        files: ^libs/core/src/
        pass_filenames: false
      - id: mypy-render
        name: mypy --strict libs/render/src
        entry: .venv/bin/python -m mypy libs/render/src
        language: system
        files: ^libs/(core|render)/src/
        pass_filenames: false
      - id: mypy-planner
        name: mypy --strict services/pour-planner/src
        entry: .venv/bin/python -m mypy services/pour-planner/src
        language: system
        files: ^(libs/core|services/pour-planner)/src/
        pass_filenames: false
      - id: mypy-gateway
        name: mypy --strict services/robot-gateway/src
        entry: .venv/bin/python -m mypy --strict services/robot-gateway/src
        language: system
        files: ^(libs/core|libs/render|services/robot-gateway)/src/
        pass_filenames: false
      - id: mypy-vision
        name: mypy --strict services/vision/src
        entry: .venv/bin/python -m mypy --strict services/vision/src
        language: system
        files: ^(libs/core|libs/render|services/vision)/src/
        pass_filenames: false
      - id: mypy-orchestrator
        name: mypy --strict services/orchestrator/src
        entry: .venv/bin/python -m mypy --strict services/orchestrator/src
        language: system
        files: ^(libs/core|services/orchestrator)/src/
        pass_filenames: false
