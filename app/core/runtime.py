"""Process-level tuning of a serving process (``vlp serve``)."""

from __future__ import annotations

import gc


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
