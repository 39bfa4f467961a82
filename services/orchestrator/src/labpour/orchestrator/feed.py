"""In-process fan-out of run events to the SSE streams of ``GET /runs/{id}/events``.

The store publishes every event a write committed, in commit order (writes are serialised by the
store's write lock), to the channel of its run. A channel exists while someone subscribes to the
run; it keeps the events as FastAPI ``ServerSentEvent`` objects with their JSON already encoded, so
fifty subscribers cost one JSON encoding (FastAPI's ``EventSourceResponse`` writes the SSE framing),
and wakes each subscriber on its own event loop. A subscriber reads the run's earlier events from
the database once, after subscribing, and then only what the channel holds: nothing polls the
database per client. Events written by another process reach a stream through the database read it
does after each quiet ``RESYNC_S`` (in the run routes).
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import json
import threading
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

from fastapi.sse import ServerSentEvent

from labpour.core.contracts.orchestrator import EventType

FINISHED_EVENT = EventType.RUN_FINISHED


@dataclass(frozen=True)
class Frame:
    seq: int
    type: str
    event: ServerSentEvent  # its id, its event name and its JSON, encoded once for every subscriber


def sse_frame(seq: int, run_id: str, type_: str, at: str, data: dict[str, Any]) -> Frame:
    payload = {"seq": seq, "run_id": run_id, "type": type_, "at": at, "data": data}
    return Frame(seq, type_, ServerSentEvent(id=str(seq), event=type_, raw_data=json.dumps(payload)))


class Subscription:
    def __init__(self, channel: _Channel, loop: asyncio.AbstractEventLoop) -> None:
        self.channel = channel
        self.loop = loop
        self.woken = asyncio.Event()

    def frames_after(self, seq: int) -> list[Frame] | None:
        """The channel's frames past ``seq``; None when some of them were already dropped (the caller
        reads those from the database). Clears the wake-up first, so a publish racing this read
        wakes the next ``wait``."""
        self.woken.clear()
        return self.channel.after(seq)

    async def wait(self, timeout_s: float) -> bool:
        """Until something was published to the run (True) or ``timeout_s`` passed (False)."""
        try:
            await asyncio.wait_for(self.woken.wait(), timeout_s)
        except TimeoutError:
            return False
        return True

    def wake(self) -> None:
        with contextlib.suppress(RuntimeError):  # that loop has closed: its stream is gone
            self.loop.call_soon_threadsafe(self.woken.set)


@dataclass
class _Channel:
    max_frames: int
    lock: threading.Lock = field(default_factory=threading.Lock)
    seqs: list[int] = field(default_factory=list)
    frames: list[Frame] = field(default_factory=list)
    dropped_through: int = 0  # frames up to this seq were dropped to bound the memory
    subscribers: set[Subscription] = field(default_factory=set)

    def append(self, frame: Frame) -> None:
        with self.lock:
            self.seqs.append(frame.seq)
            self.frames.append(frame)
            if len(self.frames) > self.max_frames:
                cut = len(self.frames) - self.max_frames
                self.dropped_through = self.seqs[cut - 1]
                del self.seqs[:cut], self.frames[:cut]

    def after(self, seq: int) -> list[Frame] | None:
        with self.lock:
            if seq < self.dropped_through:
                return None
            return self.frames[bisect.bisect_right(self.seqs, seq) :]


class RunFeed:
    def __init__(self, max_frames: int = 5000) -> None:
        self.max_frames = max_frames
        self._lock = threading.Lock()
        self._channels: dict[str, _Channel] = {}

    def publish(self, frames: Iterable[tuple[str, Frame]]) -> None:
        """Hand committed events (run id, frame), in commit order, to their runs' subscribers."""
        woken: dict[int, _Channel] = {}
        with self._lock:
            for run_id, frame in frames:
                channel = self._channels.get(run_id)
                if channel is not None:
                    channel.append(frame)
                    woken[id(channel)] = channel
            subscribers = [sub for channel in woken.values() for sub in channel.subscribers]
        for sub in subscribers:
            sub.wake()

    def listening(self, run_id: str) -> bool:
        return run_id in self._channels

    @contextmanager
    def subscribe(self, run_id: str) -> Iterator[Subscription]:
        """Subscribe the running event loop to ``run_id``'s events until the block ends."""
        loop = asyncio.get_running_loop()
        with self._lock:
            channel = self._channels.setdefault(run_id, _Channel(self.max_frames))
            sub = Subscription(channel, loop)
            channel.subscribers.add(sub)
        try:
            yield sub
        finally:
            with self._lock:
                channel.subscribers.discard(sub)
                if not channel.subscribers and self._channels.get(run_id) is channel:
                    del self._channels[run_id]
