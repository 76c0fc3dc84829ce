"""LampTracker: a lamp decoded once keeps its identity while followed (decoded again every
``reverify_frames`` frames), moving lamps are followed by their predicted motion, failures
wait before a retry, FDMA lamps are followed with their frequency, a UID outside the registry
is not taken."""

from __future__ import annotations

from app.positioning.decoding.base import LampDecode
from app.positioning.decoding.roi import LampRegion
from app.positioning.decoding.tracking import LampTracker

W, H = 1600, 1200


def region(u: float, v: float, size: int = 120, *, cut: bool = False) -> LampRegion:
    x, y = int(u - size / 2), int(v - size / 2)
    return LampRegion((x, y, size, size), (u, v), cut, False, "rows", None, 128.0, 10.0)


class Decoder:
    """Answers by the region's row (v rounded to 100 px), counting its calls."""

    def __init__(self, answers: dict[int, LampDecode | None]) -> None:
        self.answers = answers
        self.calls: list[int] = []

    def __call__(self, reg: LampRegion) -> LampDecode | None:
        key = int(round(reg.center[1] / 100.0)) * 100
        self.calls.append(key)
        return self.answers.get(key)


def itf(uid: str, *, ambiguous: bool = False) -> LampDecode:
    return LampDecode("itf", uid, None, 0.9, "registry", ambiguous=ambiguous)


def test_identity_kept_while_followed_and_reverified() -> None:
    dec = Decoder({300: itf("1203"), 800: itf("4411")})
    tr = LampTracker(reverify_frames=5)
    for f in range(12):  # the camera pans 20 px a frame
        lamps = tr.step([region(300 + 20 * f, 300), region(300 + 20 * f, 800)], W, H, dec)
        assert [lp.uid for lp in lamps] == ["1203", "4411"]
        assert all(lp.method == ("registry" if f % 6 == 0 else "tracked") for lp in lamps), f
    assert tr.decodes == 4  # frames 0 and 6, both lamps
    assert all(lp.decode is not None and lp.decode.uid == lp.uid for lp in lamps)


def test_a_jump_is_a_new_lamp_and_reset_forgets() -> None:
    dec = Decoder({300: itf("1203"), 900: None})
    tr = LampTracker()
    tr.step([region(600, 300)], W, H, dec)
    lamps = tr.step([region(600, 900)], W, H, dec)  # 600 px away: not the same lamp
    assert lamps[0].uid is None and lamps[0].method == "undecoded"
    tr.reset()
    assert tr.step([region(600, 300)], W, H, dec)[0].method == "registry"


def test_a_failed_reverification_keeps_the_lamp() -> None:
    dec = Decoder({300: itf("1203")})
    tr = LampTracker(reverify_frames=1)
    tr.step([region(600, 300)], W, H, dec)
    tr.step([region(600, 300)], W, H, dec)  # tracked (age 1)
    dec.answers.clear()  # the next decode fails (a blurred frame)
    kept = tr.step([region(600, 300)], W, H, dec)[0]
    assert kept.uid == "1203" and kept.method == "undecoded" and kept.decode is not None


def test_failures_wait_one_two_then_three_frames() -> None:
    dec = Decoder({})
    tr = LampTracker(max_retry_skip=3)
    tried = []
    for _ in range(14):
        before = len(dec.calls)
        tr.step([region(500, 600)], W, H, dec)
        tried.append(len(dec.calls) > before)
    # tries at 0, then after skipping 1, 2, 3, 3 frames
    assert [i for i, t in enumerate(tried) if t] == [0, 2, 5, 9, 13]


def test_fdma_lamps_are_followed_with_their_frequency() -> None:
    fdma = LampDecode("fdma", None, 2500.0, 0.8, "fdma", measured_frequency_hz=2497.0)
    dec = Decoder({600: fdma})
    tr = LampTracker()
    first = tr.step([region(500, 600)], W, H, dec)[0]
    second = tr.step([region(505, 600)], W, H, dec)[0]
    assert first.uid is None and first.decode is fdma
    assert second.method == "tracked" and second.decode is fdma
    assert len(dec.calls) == 1


def test_uid_outside_the_registry_not_taken_and_ambiguity_kept() -> None:
    dec = Decoder({300: itf("9999"), 800: itf("4411", ambiguous=True)})
    tr = LampTracker()
    lamps = tr.step([region(600, 300), region(600, 800)], W, H, dec, frozenset({"4411"}))
    assert lamps[0].uid is None
    assert lamps[1].uid == "4411" and lamps[1].ambiguous
    again = tr.step([region(600, 300), region(600, 800)], W, H, dec, frozenset({"4411"}))
    assert again[1].method == "tracked" and again[1].ambiguous


def test_cut_lamps_only_followed_when_asked() -> None:
    dec = Decoder({600: itf("1203")})
    tr = LampTracker(decode_unreliable=False)
    lamps = tr.step([region(20, 600, cut=True)], W, H, dec)
    assert lamps[0].method == "at-border" and dec.calls == []


def test_a_cold_budget_answers_the_first_frame_with_the_largest_lamps() -> None:
    """Seven new lamps: with ``cold_budget`` 1 the four largest are decoded (a pose needs
    them), the others one a frame after; the output keeps the regions' order."""
    rows = [100, 200, 300, 400, 500, 600, 700]
    uids = {v: itf(f"{1000 + v}") for v in rows}
    sizes = [60, 140, 80, 150, 130, 70, 120]  # the four largest: rows 400, 200, 500, 700
    regions = [region(400 + 30 * k, v, s) for k, (v, s) in enumerate(zip(rows, sizes, strict=True))]

    dec = Decoder(uids)
    tr = LampTracker(cold_budget=1)
    first = tr.step(regions, W, H, dec)
    assert sorted(dec.calls) == [200, 400, 500, 700]
    assert [lp.uid is not None for lp in first] == [False, True, False, True, True, False, True]
    assert [lp.method for lp in first if lp.uid is None] == ["deferred"] * 3
    assert [lp.region.center[1] for lp in first] == rows  # the regions' order
    for frame in range(1, 4):
        dec.calls.clear()
        lamps = tr.step(regions, W, H, dec)
        assert len(dec.calls) == 1, frame  # one new lamp a frame, the largest waiting first
        assert sum(lp.uid is not None for lp in lamps) == 4 + frame
    assert dec.calls == [100]  # the smallest, last

    dec2 = Decoder(uids)  # without a budget: all seven at once
    assert all(lp.uid for lp in LampTracker().step(regions, W, H, dec2))
    assert len(dec2.calls) == 7


def test_a_cold_budget_keeps_decoding_until_four_are_firm() -> None:
    """Lamps that fail or answer tentatively do not count: decoding goes on until four are
    firm (then the budget applies)."""
    rows = [100, 200, 300, 400, 500, 600, 700]
    answers: dict[int, LampDecode | None] = {v: itf(f"{1000 + v}") for v in rows}
    answers[700] = None  # the largest fails
    answers[600] = itf("1600", ambiguous=True)  # the next one is only tentative
    sizes = [60, 70, 80, 90, 100, 110, 120]
    regions = [region(400 + 30 * k, v, s) for k, (v, s) in enumerate(zip(rows, sizes, strict=True))]
    dec = Decoder(answers)
    lamps = LampTracker(cold_budget=1).step(regions, W, H, dec)
    assert dec.calls == [700, 600, 500, 400, 300, 200]  # largest first, until four are firm
    assert sum(lp.uid is not None and not lp.ambiguous for lp in lamps) == 4
