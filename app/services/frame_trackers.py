"""Each agent's lamps followed from one whole frame it posts to its next
(:class:`app.positioning.decoding.tracking.LampTracker`), so that a camera streaming frames
pays the decoders for a lamp every few frames, not in every frame.

A tracker serves one agent's frames in order: it starts again when a frame comes more than
``VLP_FRAME_TRACK_GAP_S`` after the last one or before it (a gap, frames out of order), when
the lamp registry or the agent's camera changed, and it is not used for batches of crops
(each is its own image) nor while another frame of the same agent is being decoded (that one
is decoded on its own). At most ``max_agents`` trackers are kept, the least recently used
dropped first.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

from app.positioning.decoding.tracking import LampTracker


@dataclass
class _Entry:
    # lamps whose centre the pose cannot use (cut by the border) only followed, not decoded;
    # a lamp seen only in partial views firmed up once their combined evidence decides
    tracker: LampTracker = field(
        default_factory=lambda: LampTracker(decode_unreliable=False, accumulate=True)
    )
    lock: threading.Lock = field(default_factory=threading.Lock)
    last_ts: float | None = None
    registry: Any = None
    camera: Any = None


class FrameTrackers:
    def __init__(self, gap_s: float = 1.0, max_agents: int = 10_000) -> None:
        self.gap_s = gap_s
        self.max_agents = max_agents
        self._lock = threading.Lock()
        self._entries: OrderedDict[int, _Entry] = OrderedDict()
        self.stats = {"tracked_frames": 0, "resets": 0, "busy": 0}

    def forget(self, agent_id: int) -> None:
        with self._lock:
            self._entries.pop(agent_id, None)

    def _entry(self, agent_id: int) -> _Entry:
        with self._lock:
            entry = self._entries.get(agent_id)
            if entry is None:
                entry = self._entries[agent_id] = _Entry()
                while len(self._entries) > self.max_agents:
                    self._entries.popitem(last=False)
            self._entries.move_to_end(agent_id)
            return entry

    @contextmanager
    def use(
        self, agent_id: int, ts: float, registry: Any, camera: Any
    ) -> Iterator[LampTracker | None]:
        """The agent's tracker for its frame taken at ``ts`` (unix s), reset where the frame
        does not follow the last one; None while another of its frames holds it."""
        entry = self._entry(agent_id)
        if not entry.lock.acquire(blocking=False):
            self.stats["busy"] += 1
            yield None
            return
        try:
            follows = (
                entry.last_ts is not None
                and 0.0 <= ts - entry.last_ts <= self.gap_s
                and entry.registry is registry
                and entry.camera is camera
            )
            if not follows:
                entry.tracker.reset()
                self.stats["resets"] += 1
            entry.registry, entry.camera = registry, camera
            self.stats["tracked_frames"] += 1
            yield entry.tracker
            entry.last_ts = ts
        except BaseException:
            entry.tracker.reset()  # a decode that failed half-way leaves no half-made tracks
            entry.last_ts = None
            raise
        finally:
            entry.lock.release()
