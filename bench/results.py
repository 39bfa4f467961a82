"""What a benchmark writes: ``bench/results/<name>.md``, its figures under when, from which commit and on which
machine they were measured (the load average at the start and at the end: the machine may be shared), and the
command that measured them. docs/ link to these files instead of quoting figures."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Any

from labpour.core.provenance import machine, provenance

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"


class ResultLog:
    """The lines a benchmark prints, kept to be written with their provenance by ``write``."""

    def __init__(self, name: str, title: str) -> None:
        self.name, self.title = name, title
        self.started_on = machine()
        self.lines: list[str] = []

    def print(self, line: str) -> None:
        print(line, flush=True)
        self.lines.append(line)

    def write(self) -> Path:
        RESULTS.mkdir(parents=True, exist_ok=True)
        path = RESULTS / f"{self.name}.md"
        origin = provenance(ROOT)
        command = invocation()
        head = [
            f"# {self.title}",
            "",
            f"- date: {origin['date']}",
            f"- commit: {origin['commit']}",
            f"- machine at the start: {self.started_on}",
            f"- machine at the end: {origin['machine']}",
            f"- command: `{command}`",
            "",
            "```",
        ]
        path.write_text("\n".join([*head, *self.lines, "```"]) + "\n", encoding="utf-8")
        print(f"written to {path.relative_to(ROOT)}")
        return path


def invocation() -> str:
    """The command line that runs this benchmark, as ``python -m <module> <arguments>``."""
    main = sys.modules["__main__"]
    spec = getattr(main, "__spec__", None)
    return shlex.join(["python", "-m", spec.name if spec is not None else sys.argv[0], *sys.argv[1:]])


def arguments(args: Any) -> str:
    """A benchmark's arguments, defaults included, as a results line (so a reduced ``--runs`` shows)."""
    return "Arguments: " + ", ".join(f"{k}={v}" for k, v in sorted(vars(args).items())) + "."
