"""``GET /runs/{id}`` under concurrent clients, side by side with the kit's ``/health`` and with
``If-None-Match`` (304), at 20 and 100 clients: requests per second, p50/p99 latency, errors.

The orchestrator runs as its own process (uvicorn, like in the stack) on a fresh store, with the
cell entered by hand and a queue of runs whose engine is off, so only the API is measured; the
polled runs are change media (53 steps). The three targets take turns, ``--rounds`` times
``--seconds`` each, so a change in the shared machine's load falls on all three alike. The load
generator (``--load``) is wrk where it is installed (Debian's ``wrk``: C, one thread, one keep-alive
connection per client, on 127.0.0.1), else a bare asyncio HTTP/1.1 keep-alive client in this process.
With wrk, two more targets take their turns: the same views replayed by a bare ASGI app on the same server
(``bench.orchestrator.http_floor``), the floor under any application code.
On two cores the Python client saturates near 600 requests/s, far below the server, so its ratios say
more about the client than about the server; the results file names the generator. ``--source DIR`` serves another
checkout's orchestrator (e.g. an older commit, unpacked with ``git archive``) for a before/after.
Figures go to bench/results/orchestrator-get-run.md (``--label`` names another file).

Usage: ``python -m bench.orchestrator.bench_get_run_latency [--clients 20,100] [--seconds 5] [--rounds 3] [--load wrk|python]``
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from bench.orchestrator.common import source_name
from bench.results import write_markdown
from labpour.core.provenance import machine
from labpour.core.testing import free_port
from tests.orchestrator.conftest import FLASK  # the flask the polled runs work on, as the API tests enter it

ROOT = Path(__file__).resolve().parents[2]
TARGETS = ("/health", "GET /runs/{id}", "GET /runs/{id} + If-None-Match")
# The same views replayed by a bare ASGI app on the same server (bench.orchestrator.http_floor): the server's floor.
FLOOR_TARGETS = ("replayed view", "replayed view + If-None-Match")
LOADS = {
    "wrk": "wrk (one thread, one keep-alive connection per client)",
    "python": "this process's asyncio client (one keep-alive connection per client)",
}


def start_orchestrator(state_dir: str, source: Path | None = None) -> tuple[subprocess.Popen[bytes], str]:
    port = free_port()
    env = dict(
        os.environ,
        LABPOUR_ORCHESTRATOR_PORT=str(port),
        LABPOUR_ORCHESTRATOR_STATE_DIR=state_dir,
        LABPOUR_ORCHESTRATOR_ENGINE="false",
        LABPOUR_ORCHESTRATOR_LOG_LEVEL="WARNING",
    )
    if source is not None:
        env["PYTHONPATH"] = os.pathsep.join(str(source / part) for part in ("libs/core/src", "services/orchestrator/src"))
    proc = subprocess.Popen(
        [sys.executable, "-m", "labpour.orchestrator"],
        env=env,
        cwd=source or ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"
    wait_until_ok(proc, url + "/ready", 60, "orchestrator did not start")
    return proc, url


def wait_until_ok(proc: subprocess.Popen[bytes], url: str, timeout_s: float, failure: str) -> None:
    """Poll ``url`` until it answers 200; past ``timeout_s``, kill ``proc`` and exit with ``failure``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if httpx.get(url, timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    proc.kill()
    raise SystemExit(failure)


def start_floor(url: str, run_ids: list[str], folder: Path) -> tuple[subprocess.Popen[bytes], str]:
    """The bare replay server (bench.orchestrator.http_floor) with the orchestrator's answers for ``run_ids``."""
    answers = {}
    for run_id in run_ids:
        reply = httpx.get(f"{url}/runs/{run_id}")
        answers[f"/runs/{run_id}"] = {"headers": list(reply.headers.items()), "body": reply.text}
    (folder / "answers.json").write_text(json.dumps(answers))
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "bench.orchestrator.http_floor", str(port), str(folder / "answers.json")],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    floor = f"http://127.0.0.1:{port}"
    wait_until_ok(proc, f"{floor}/runs/{run_ids[0]}", 30, "the replay server did not start")
    return proc, floor


def stock(url: str, runs: int) -> list[str]:
    """Enter a flask and queue ``runs`` runs, half change media; return the change-media runs."""
    with httpx.Client(base_url=url, timeout=10) as client:
        client.put("/inventory/flask_1", json=FLASK).raise_for_status()
        ids = []
        for i in range(runs):
            reply = client.post("/runs", json={"workflow": "change-media" if i % 2 else "analyze-growth"})
            reply.raise_for_status()
            if i % 2:
                ids.append(reply.json()["run_id"])
        return ids


class Connection:
    """One keep-alive HTTP/1.1 connection: a GET, its status, its body read to the end."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer
        self.received = 0  # bytes of answers, head and body

    @classmethod
    async def open(cls, port: int) -> Connection:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        return cls(reader, writer)

    async def get(self, path: str, headers: str = "") -> tuple[int, bytes, dict[str, str]]:
        self.writer.write(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n{headers}\r\n".encode())
        raw = await self.reader.readuntil(b"\r\n\r\n")
        self.received += len(raw)
        head = raw.decode("latin-1")
        lines = head.split("\r\n")
        fields = {k.strip().lower(): v.strip() for k, _, v in (line.partition(":") for line in lines[1:] if line)}
        length = int(fields.get("content-length", "0"))
        body = await self.reader.readexactly(length) if length else b""
        self.received += length
        return int(lines[0].split(" ", 2)[1]), body, fields

    def close(self) -> None:
        self.writer.close()


def table_row(
    name: str, requests: int, rate: float, p50_ms: float, p99_ms: float, max_ms: float, errors: int, received: int
) -> str:
    """One target's row of the results table, whichever generator measured it."""
    return (
        f"| {name} | {requests} | {rate:.0f} | {p50_ms:.1f} | {p99_ms:.1f} | {max_ms:.1f} | {errors} | "
        f"{received / max(requests, 1):.0f} |"
    )


@dataclass
class Tally:
    latencies: list[float] = field(default_factory=list)
    errors: int = 0
    seconds: float = 0.0
    body_bytes: int = 0  # of one answer
    received: int = 0  # bytes of all answers, heads and bodies

    def line(self, name: str) -> str:
        ms = sorted(x * 1000 for x in self.latencies) or [0.0]
        p99 = ms[min(len(ms) - 1, int(0.99 * len(ms)))]
        return table_row(name, len(self.latencies), self.rate, statistics.median(ms), p99, ms[-1], self.errors, self.received)

    @property
    def rate(self) -> float:
        return len(self.latencies) / self.seconds


async def hammer(port: int, requests: list[tuple[str, str]], expect: int, clients: int, seconds: float, tally: Tally) -> None:
    """``clients`` connections, each sending the next of ``requests`` (path, headers) as soon as it has
    its answer, for ``seconds``; a status other than ``expect`` counts as an error."""
    connections = [await Connection.open(port) for _ in range(clients)]
    stop = time.monotonic() + seconds

    async def one(worker: int, conn: Connection) -> None:
        i = worker
        while time.monotonic() < stop:
            path, headers = requests[i % len(requests)]
            started = time.perf_counter()
            try:
                status, _, _ = await conn.get(path, headers)
            except (OSError, asyncio.IncompleteReadError, ValueError):
                status = 0
                conn.close()
                conn = connections[worker] = await Connection.open(port)
            tally.latencies.append(time.perf_counter() - started)
            tally.errors += status != expect
            i += clients

    started = time.monotonic()
    await asyncio.gather(*(one(w, c) for w, c in enumerate(connections)))
    tally.seconds += time.monotonic() - started
    for conn in connections:
        tally.received += conn.received
        conn.close()


async def measure(port: int, run_ids: list[str], clients: int, seconds: float, rounds: int) -> dict[str, Tally]:
    conn = await Connection.open(port)
    tags = {}
    for run_id in run_ids:
        _, body, fields = await conn.get(f"/runs/{run_id}")
        tags[run_id] = fields.get("etag")
    conn.close()
    size = len(body)
    plans = {
        TARGETS[0]: ([("/health", "")], 200),
        TARGETS[1]: ([(f"/runs/{r}", "") for r in run_ids], 200),
        TARGETS[2]: ([(f"/runs/{r}", f"If-None-Match: {tags[r]}\r\n") for r in run_ids], 304),
    }
    if any(tag is None for tag in tags.values()):  # a server without ETags: the conditional GET is a full one
        plans[TARGETS[2]] = (plans[TARGETS[2]][0], 200)
    tallies = {name: Tally() for name in TARGETS}
    for _ in range(rounds):
        for name, (requests, expect) in plans.items():
            await hammer(port, requests, expect, clients, seconds, tallies[name])
    tallies[TARGETS[1]].body_bytes = size
    return tallies


# wrk cycles through the requests (path and headers) as the Python client does, and prints its totals.
WRK_SCRIPT = r"""
requests = {%s}
i = 0
request = function()
  i = i + 1
  local r = requests[(i %% #requests) + 1]
  return wrk.format("GET", r[1], r[2])
end
done = function(summary, latency, _)
  local e = summary.errors
  io.write(string.format("RESULT %%d %%d %%d %%d %%.1f %%.1f %%.1f\n", summary.requests, summary.duration,
    e.connect + e.read + e.write + e.timeout + e.status, summary.bytes,
    latency:percentile(50), latency:percentile(99), latency.max))
end
"""
WRK_RESULT = re.compile(r"RESULT (\d+) (\d+) (\d+) (\d+) ([\d.]+) ([\d.]+) ([\d.]+)")


@dataclass
class WrkTally:
    """wrk's totals over the rounds: requests, seconds, errors (socket errors and statuses outside 2xx–3xx),
    bytes; each round's latency percentiles (p50: their median; p99 and max: the worst round's)."""

    requests: int = 0
    seconds: float = 0.0
    errors: int = 0
    received: int = 0
    p50_ms: list[float] = field(default_factory=list)
    p99_ms: list[float] = field(default_factory=list)
    max_ms: list[float] = field(default_factory=list)
    body_bytes: int = 0

    def line(self, name: str) -> str:
        return table_row(
            name, self.requests, self.rate, statistics.median(self.p50_ms), max(self.p99_ms), max(self.max_ms), self.errors,
            self.received,
        )  # fmt: skip

    @property
    def rate(self) -> float:
        return self.requests / self.seconds


def lua_string(text: str) -> str:
    return json.dumps(text)  # a JSON string of ASCII text is a Lua string literal


def wrk_round(url: str, requests: list[tuple[str, str]], clients: int, seconds: float, tally: WrkTally, folder: Path) -> None:
    """One turn of wrk on ``requests`` (path, header lines as the Python client sends them)."""
    entries = []
    for path, headers in requests:
        pairs = (line.partition(":") for line in headers.split("\r\n") if line)
        fields = ", ".join(f"[{lua_string(k.strip())}] = {lua_string(v.strip())}" for k, _, v in pairs)
        entries.append(f"{{{lua_string(path)}, {{{fields}}}}}")
    script = folder / "requests.lua"
    script.write_text(WRK_SCRIPT % ", ".join(entries))
    command = ["wrk", "-t1", f"-c{clients}", f"-d{seconds:g}s", "-s", str(script), url]
    out = subprocess.run(command, capture_output=True, text=True, check=True).stdout
    found = WRK_RESULT.search(out)
    if found is None:
        raise SystemExit(f"wrk printed no totals: {out[-500:]}")
    done, duration_us, errors, received = (int(found.group(k)) for k in range(1, 5))
    tally.requests += done
    tally.seconds += duration_us / 1e6
    tally.errors += errors
    tally.received += received
    tally.p50_ms.append(float(found.group(5)) / 1000)
    tally.p99_ms.append(float(found.group(6)) / 1000)
    tally.max_ms.append(float(found.group(7)) / 1000)


def measure_with_wrk(
    url: str, run_ids: list[str], clients: int, seconds: float, rounds: int, floor: str | None = None
) -> dict[str, WrkTally]:
    """The three targets in turn, ``rounds`` times; with ``floor`` (the replay server's URL) its two as well."""
    tags = {r: httpx.get(f"{url}/runs/{r}").headers.get("etag") for r in run_ids}
    views = [(f"/runs/{r}", "") for r in run_ids]
    conditional = [(f"/runs/{r}", f"If-None-Match: {tags[r]}\r\n" if tags[r] else "") for r in run_ids]
    plans = {TARGETS[0]: (url, [("/health", "")]), TARGETS[1]: (url, views), TARGETS[2]: (url, conditional)}
    if floor is not None:
        plans |= {FLOOR_TARGETS[0]: (floor, views), FLOOR_TARGETS[1]: (floor, conditional)}
    tallies = {name: WrkTally() for name in plans}
    with tempfile.TemporaryDirectory() as folder:
        for _ in range(rounds):
            for name, (target, requests) in plans.items():
                wrk_round(target, requests, clients, seconds, tallies[name], Path(folder))
    tallies[TARGETS[1]].body_bytes = len(httpx.get(f"{url}/runs/{run_ids[0]}").content)
    return tallies


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clients", default="20,100", help="client counts, comma-separated (at most 200)")
    parser.add_argument("--seconds", type=float, default=5.0, help="seconds per target and round (at most 60)")
    parser.add_argument("--rounds", type=int, default=3, help="turns of the three targets (at most 10)")
    parser.add_argument("--runs", type=int, default=20, help="runs in the store, half change media (53 steps)")
    parser.add_argument("--source", type=Path, help="serve the orchestrator of this checkout instead")
    parser.add_argument("--source-commit", default="", help="the commit --source was taken from, for the results")
    parser.add_argument("--label", default="orchestrator-get-run", help="name of the results file")
    parser.add_argument(
        "--load",
        choices=tuple(LOADS),
        default="wrk" if shutil.which("wrk") else "python",
        help="load generator (default: wrk where it is installed)",
    )
    args = parser.parse_args()
    counts = [int(c) for c in args.clients.split(",")]
    if max(counts) > 200 or args.seconds > 60 or args.rounds > 10:
        raise SystemExit("bounded: at most 200 clients, 60 s a turn, 10 rounds")
    started_on = machine()
    results: dict[int, dict[str, Tally | WrkTally]] = {}
    with tempfile.TemporaryDirectory() as state_dir:
        proc, url = start_orchestrator(state_dir, args.source)
        floor_proc, floor = None, None
        port = int(url.rsplit(":", 1)[1])
        try:
            ids = stock(url, args.runs)
            asyncio.run(measure(port, ids, 10, 0.5, 1))  # warm-up
            if args.load == "wrk":
                floor_proc, floor = start_floor(url, ids, Path(state_dir))
            for clients in counts:
                if args.load == "wrk":
                    results[clients] = dict(measure_with_wrk(url, ids, clients, args.seconds, args.rounds, floor))
                else:
                    results[clients] = dict(asyncio.run(measure(port, ids, clients, args.seconds, args.rounds)))
        finally:
            for server in (proc, floor_proc):
                if server is not None:
                    server.terminate()
                    server.wait(10)
    size = results[counts[0]][TARGETS[1]].body_bytes
    lines = [
        f"Orchestrator from {source_name(args)}; {args.runs} runs queued (engine off), "
        f"{len(ids)} change-media runs polled, a view of {size} bytes; the three targets in turn, "
        f"{args.rounds} × {args.seconds:g} s each; load from {LOADS[args.load]}.",
        "",
    ]
    if args.load == "wrk":
        lines += [
            "The replayed rows are a bare ASGI app (`bench.orchestrator.http_floor`) on the same uvicorn, answering "
            "the same paths with the orchestrator's recorded headers and bytes and no application code: the server's "
            "own floor, and the most a 304 can gain over a 200 of these bytes on this server.",
            "",
        ]
    for clients, tallies in results.items():
        health, full, conditional = (tallies[t] for t in TARGETS)
        lines += [
            f"## {clients} clients",
            "",
            "| target | requests | per s | p50 ms | p99 ms | max ms | errors | bytes per answer |",
            "|---|---|---|---|---|---|---|---|",
            *(tally.line(name) for name, tally in tallies.items()),
            "",
            f"- `GET /runs/{{id}}` = {full.rate / health.rate:.2f} × `/health`",
            f"- with `If-None-Match` (304) = {conditional.rate / full.rate:.2f} × the full response, "
            f"{conditional.rate / health.rate:.2f} × `/health`",
        ]
        if FLOOR_TARGETS[0] in tallies:
            replayed, replayed_304 = (tallies[t] for t in FLOOR_TARGETS)
            lines += [
                f"- replayed: 304 = {replayed_304.rate / replayed.rate:.2f} × its 200; the orchestrator's 200 = "
                f"{full.rate / replayed.rate:.2f} × the replayed 200, its 304 = {conditional.rate / replayed_304.rate:.2f} × "
                "the replayed 304",
            ]
        lines.append("")
    text = "\n".join(lines)
    print(text)
    command = "python -m bench.orchestrator.bench_get_run_latency " + " ".join(sys.argv[1:])
    path = write_markdown(
        args.label, "GET /runs/{id} against the kit's /health", lines, started_on=started_on, command=command.strip()
    )
    print(f"written to {path.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
