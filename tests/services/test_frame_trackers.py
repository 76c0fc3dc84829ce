"""FrameTrackers: one tracker per agent, reset when frames stop following each other."""

from __future__ import annotations

from app.services.frame_trackers import FrameTrackers


def test_reset_on_gap_out_of_order_registry_and_camera() -> None:
    ft = FrameTrackers(gap_s=1.0, max_agents=2)
    reg, cam = object(), object()
    with ft.use(1, 100.0, reg, cam) as t:
        assert t is not None
    assert ft.stats["resets"] == 1  # a first frame
    with ft.use(1, 100.5, reg, cam):
        pass
    assert ft.stats["resets"] == 1
    for ts, r, c in (
        (102.0, reg, cam),
        (101.5, reg, cam),
        (101.6, object(), cam),
        (101.7, reg, object()),
    ):
        before = ft.stats["resets"]
        with ft.use(1, ts, r, c):
            pass
        assert ft.stats["resets"] == before + 1, (ts, r, c)


def test_busy_gives_none_and_lru_bound() -> None:
    ft = FrameTrackers(max_agents=2)
    reg, cam = object(), object()
    with ft.use(1, 1.0, reg, cam) as a, ft.use(1, 1.1, reg, cam) as b:
        assert a is not None and b is None
    assert ft.stats["busy"] == 1
    for agent in (2, 3):
        with ft.use(agent, 1.0, reg, cam):
            pass
    assert list(ft._entries) == [2, 3]  # noqa: SLF001 - the bound itself
    ft.forget(3)
    assert list(ft._entries) == [2]  # noqa: SLF001


def test_a_failed_decode_leaves_a_fresh_tracker() -> None:
    ft = FrameTrackers()
    reg, cam = object(), object()
    try:
        with ft.use(1, 1.0, reg, cam):
            raise RuntimeError("decode failed")
    except RuntimeError:
        pass
    before = ft.stats["resets"]
    with ft.use(1, 1.1, reg, cam):
        pass
    assert ft.stats["resets"] == before + 1
