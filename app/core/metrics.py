"""Prometheus metrics of the service (exposed at ``/metrics``)."""

from __future__ import annotations

from collections.abc import Callable

from prometheus_client import Counter, Gauge, Histogram

OBSERVATIONS = Counter(
    "vlp_observations_total", "Observations received, by result", ["result", "reason"]
)
SOLVE_SECONDS = Histogram(
    "vlp_solve_seconds",
    "Pose solve time",
    ["method"],
    buckets=(0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1),
)
DECODE_SECONDS = Histogram(
    "vlp_decode_seconds",
    "Image decode time per frame",
    buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5),
)
SOLVE_BATCH = Histogram(
    "vlp_solve_batch_size",
    "Observations solved together in one batch (across agents)",
    buckets=(1, 2, 4, 8, 16, 32, 64, 128, 256),
)
BUS_PUBLISH_FAILURES = Counter("vlp_bus_publish_failures_total", "Live messages not published")
WS_CLIENTS = Gauge("vlp_ws_clients", "Connected live-stream WebSocket clients")
WS_QUEUE_MAX = Gauge("vlp_ws_send_queue_max", "Deepest live-stream send queue (messages)")
WS_QUEUE_TOTAL = Gauge("vlp_ws_send_queue_total", "Messages waiting in all send queues")
WS_DROPPED = Gauge("vlp_ws_dropped_clients", "Live-stream clients dropped for being too slow")

_source: list[Callable[[], tuple[int, list[int], int]]] = []


def bind_live_source(source: Callable[[], tuple[int, list[int], int]]) -> None:
    """Read (clients, queue depths, dropped) from the current app's hub at scrape time."""
    _source[:] = [source]
    WS_CLIENTS.set_function(lambda: _read()[0])
    WS_QUEUE_MAX.set_function(lambda: max(_read()[1], default=0))
    WS_QUEUE_TOTAL.set_function(lambda: sum(_read()[1]))
    WS_DROPPED.set_function(lambda: _read()[2])


def _read() -> tuple[int, list[int], int]:
    return _source[0]() if _source else (0, [], 0)
