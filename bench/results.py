"""What a benchmark writes: ``bench/results/<name>.md`` (and ``.json`` where it has figures to keep), its figures
under when, from which commit and on which machine they were measured (the load average at the start and at the
end: the machine may be shared), and the command that measured them. docs/ link to these files instead of quoting
figures.

The one writer of every benchmark's results: ``write_markdown`` and ``write_json`` give both files the same
provenance, and ``ResultLog`` keeps the lines a benchmark prints for ``write_markdown``."""

from __future__ import annotations

import json
import shlex
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from labpour.core.provenance import machine, provenance

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"


def invocation() -> str:
    """The command line that runs this benchmark, as ``python -m <module> <arguments>``."""
    main = sys.modules["__main__"]
    spec = getattr(main, "__spec__", None)
    return shlex.join(["python", "-m", spec.name if spec is not None else sys.argv[0], *sys.argv[1:]])


def arguments(args: Any) -> str:
    """A benchmark's arguments, defaults included, as a results line (so a reduced ``--runs`` shows)."""
    return "Arguments: " + ", ".join(f"{k}={v}" for k, v in sorted(vars(args).items())) + "."


def write_markdown(
    name: str,
    title: str,
    lines: Sequence[str],
    *,
    started_on: str,
    command: str | None = None,
    fenced: bool = False,
    out: Path = RESULTS,
) -> Path:
    """Write ``<out>/<name>.md``: the title, date, commit, the machine at the start (``started_on``, from
    ``machine()`` when the benchmark began) and at the end, the command (None: the one this process was started
    with), then ``lines`` (in a code block where ``fenced``: lines printed as the benchmark ran)."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.md"
    origin = provenance(ROOT)
    head = [
        f"# {title}",
        "",
        f"- date: {origin['date']}",
        f"- commit: {origin['commit']}",
        f"- machine at the start: {started_on}",
        f"- machine at the end: {origin['machine']}",
        f"- command: `{command or invocation()}`",
        "",
    ]
    body = ["```", *lines, "```"] if fenced else list(lines)
    path.write_text("\n".join([*head, *body]) + "\n", encoding="utf-8")
    return path


def write_json(
    name: str,
    figures: Mapping[str, Any],
    *,
    started_on: str | None = None,
    command: str | None = None,
    out: Path = RESULTS,
) -> Path:
    """Write ``<out>/<name>.json``: date, commit, machine (at the end), ``machine_at_start`` (where given) and the
    command beside ``figures``. A key of ``figures`` with a provenance key's name (e.g. a benchmark that records
    the machine as structured facts) replaces it."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.json"
    origin: dict[str, Any] = dict(provenance(ROOT))
    if started_on is not None:
        origin["machine_at_start"] = started_on
    origin["command"] = command or invocation()
    path.write_text(json.dumps({**origin, **figures}, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
    return path


class ResultLog:
    """The lines a benchmark prints, kept to be written with their provenance by ``write`` (and its figures by
    ``write_json``)."""

    def __init__(self, name: str, title: str, out: Path = RESULTS) -> None:
        self.name, self.title, self.out = name, title, out
        self.started_on = machine()
        self.lines: list[str] = []

    def print(self, line: str) -> None:
        print(line, flush=True)
        self.lines.append(line)

    def write(self) -> Path:
        path = write_markdown(self.name, self.title, self.lines, started_on=self.started_on, fenced=True, out=self.out)
        print(f"written to {path}")
        return path

    def write_json(self, figures: Mapping[str, Any]) -> Path:
        return write_json(self.name, figures, started_on=self.started_on, out=self.out)
