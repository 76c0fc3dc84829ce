"""Process-level tuning of a serving process (``vlp serve``)."""

from __future__ import annotations

import gc
import sys


def tune_gc(threshold: tuple[int, int, int] | None) -> None:
    """Freeze what exists now (modules, classes, schemas: never garbage) out of the cyclic
    collector's sight and set its thresholds.

    With Python's defaults (700, 10, 10) a replica spent ~70 us of each fix's ~350 us in the
    collector: every 700 net allocations it walked the young objects, and the ~190,000 objects
    of the loaded app in its full collections. Requests make little cyclic garbage (reference
    counting frees the rest), so collecting the young generation every 10,000 net allocations
    costs ~2 us a fix and keeps memory flat. ``threshold=None`` keeps Python's defaults.
    """
    gc.collect()
    gc.freeze()
    if threshold is not None:
        gc.set_threshold(*threshold)


def tune_switch_interval(ms: float) -> None:
    """The interpreter's thread switch interval: how long a thread holding the GIL may keep it
    while another thread waits for it. The event loop shares the GIL with the pose-history
    writer, the MQTT bridge's callbacks and the worker threads of ``to_thread``: while one of
    them runs Python code, a fix that is ready to go out waits up to this long."""
    sys.setswitchinterval(ms / 1000.0)
