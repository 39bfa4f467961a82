"""The benchmarks' one results writer (``bench.results``): Markdown and JSON with the same provenance."""

from __future__ import annotations

import json
from pathlib import Path

from bench.results import ResultLog, write_json, write_markdown


def test_markdown_heads_the_lines_with_date_commit_machine_and_command(tmp_path: Path) -> None:
    path = write_markdown(
        "demo", "A demo", ["| a | b |", "|---|---|"], started_on="host: at start", command="x --y", out=tmp_path
    )
    assert path == tmp_path / "demo.md"
    lines = path.read_text(encoding="utf-8").splitlines()
    assert lines[0] == "# A demo"
    assert lines[1] == ""
    assert lines[2].startswith("- date: ") and lines[2].endswith(" UTC")
    assert lines[3].startswith("- commit: ")
    assert lines[4] == "- machine at the start: host: at start"
    assert lines[5].startswith("- machine at the end: ") and "load average" in lines[5]
    assert lines[6] == "- command: `x --y`"
    assert lines[7:] == ["", "| a | b |", "|---|---|"]


def test_json_has_the_markdown_provenance_and_a_figure_may_replace_a_key(tmp_path: Path) -> None:
    figures = {"p50_ms": 1.5, "machine": {"host": "h", "cores": 2}}
    path = write_json("demo", figures, started_on="host: at start", command="x", out=tmp_path)
    record = json.loads(path.read_text(encoding="utf-8"))
    assert list(record)[:5] == ["date", "commit", "machine", "machine_at_start", "command"]
    assert record["machine_at_start"] == "host: at start"
    assert record["command"] == "x"
    assert record["p50_ms"] == 1.5
    assert record["machine"] == {"host": "h", "cores": 2}


def test_a_result_log_writes_what_it_printed_in_a_code_block_and_its_figures_beside(tmp_path: Path) -> None:
    log = ResultLog("demo", "A demo", out=tmp_path)
    log.print("first")
    log.print("second")
    md = log.write().read_text(encoding="utf-8").splitlines()
    assert md[0] == "# A demo"
    assert md[-4:] == ["```", "first", "second", "```"]
    record = json.loads(log.write_json({"n": 2}).read_text(encoding="utf-8"))
    assert record["n"] == 2
    assert record["machine_at_start"] == log.started_on
    assert record["commit"] == md[3].removeprefix("- commit: ")
