"""TrackBook and track_json (app.services.tracking): the fused track the live map receives."""

from __future__ import annotations

import json

import numpy as np

from app.services.tracking import TrackBook, track_json


def _book_with_robot() -> TrackBook:
    book = TrackBook()
    cov = np.diag([1e-4, 1e-4, 4e-4])
    for k in range(20):
        ts = 1_780_000_000.0 + 0.1 * k
        book.observe(
            7,
            "robot",
            ts,
            fix=(np.array([3.0 + 0.01 * k, 4.0, 0.3]), cov, 12.0, (0.5, -0.5)),
            odometry={"v": 0.1, "omega": 0.0},
            heading_deg=None,
        )
    return book


def test_track_json_has_plain_floats_equal_to_the_state() -> None:
    book = _book_with_robot()
    state = book.state(7)
    assert state is not None
    out = track_json(state, book.status_of(7))
    assert [out["x"], out["y"], out["z"]] == [float(v) for v in state.position]
    assert out["velocity"] == [float(v) for v in state.velocity[:2]]
    assert out["cov_xy"] == [[float(c) for c in row] for row in state.cov_xy]
    for v in (out["x"], out["y"], out["z"], *out["velocity"], *out["cov_xy"][0]):
        assert type(v) is float
    assert out["status"] == "ok" and out["ts"] == state.ts
    json.dumps(out)  # what the stream sends
