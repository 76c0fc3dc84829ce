"""Partial views of a lamp accumulated over frames (:mod:`app.positioning.decoding.partial`,
``LampTracker(accumulate=True)``): the combined rule on views with known fits, the tracker's
bounded state, and rendered drives of a lamp that never shows a whole code period, registered
(firm and right after a few frames) and missing from the registry (never firm)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.positioning.decoding.base import LampDecode
from app.positioning.decoding.image import RegistryLamp, decode_image
from app.positioning.decoding.partial import PartialView, ViewRule, Views, combine_views
from app.positioning.decoding.roi import LampRegion
from app.positioning.decoding.tracking import LampTracker
from app.positioning.synth.domain import Blur, Range, domain_crop, draw_imaging

CANDS = ("0001", "0002", "0003")


def view(rho: list[float], out: dict[int, float], floor: float = 0.3) -> PartialView:
    """A view with these candidate fits and outsiders kept (the rest fit ``floor``)."""
    uids = np.array(sorted(out, key=lambda u: -out[u]), dtype=np.int16)
    rhos = np.array([out[int(u)] for u in uids], dtype=np.float32)
    fits = {**out}

    def rescore(q: np.ndarray) -> np.ndarray:
        return np.array([fits.get(int(u), floor) for u in q], dtype=np.float64)

    return PartialView(CANDS, np.array(rho, dtype=np.float32), uids, rhos, floor, 30.0,
                       int(np.argmax(rho)), False, 6.0, rescore)  # fmt: skip


def test_two_views_decide_what_neither_does_alone() -> None:
    # each view alone: the second candidate within a ratio of 1.6 (< 2)
    a = view([0.95, 0.92, 0.5], {5000: 0.6})
    b = view([0.95, 0.92, 0.5], {5001: 0.6})
    assert combine_views([a]).uid is None
    both = combine_views([a, b])
    assert both.uid == "0001" and both.ratio == pytest.approx(((1 - 0.92**2) / (1 - 0.95**2)) ** 2)


def test_a_missing_lamp_that_fits_every_view_blocks_its_lookalike() -> None:
    # outsider 7777 (the true lamp) fits both views as well as the registered 0001; the
    # second view did not keep it, the pool scores it there all the same
    a = view([0.97, 0.5, 0.5], {7777: 0.97, 5000: 0.5})
    b = view([0.96, 0.5, 0.5], {5001: 0.5})
    b_fits = {7777: 0.965, 5001: 0.5}
    b = PartialView(b.cands, b.rho, b.out_uids, b.out_rho, b.floor, b.seen_tau, b.best,
                    b.reversed_, b.tau_lines,
                    lambda q: np.array([b_fits.get(int(u), 0.3) for u in q]))  # fmt: skip
    dec = combine_views([a, b])
    assert dec.uid is None and dec.best_uid == "0001" and dec.open_ratio < 1.5


def test_an_outsider_matching_every_view_blocks_even_unkept() -> None:
    # 7777 matches the best candidate's code over what both views see (their lookalikes), but
    # neither view's outsider search kept it: it is scored all the same
    fits = {7777: 0.97}

    def with_like(v: PartialView, like: list[int]) -> PartialView:
        return PartialView(v.cands, v.rho, v.out_uids, v.out_rho, v.floor, v.seen_tau, v.best,
                           v.reversed_, v.tau_lines,
                           lambda q: np.array([fits.get(int(u), 0.3) for u in q]),
                           lambda uid: np.array(like, dtype=np.intp))  # fmt: skip

    a = with_like(view([0.97, 0.5, 0.5], {5000: 0.5}), [1, 7777, 8000])
    b = with_like(view([0.97, 0.5, 0.5], {5001: 0.5}), [7777, 9000])
    dec = combine_views([a, b])
    assert dec.uid is None and dec.open_ratio == pytest.approx(1.0, abs=1e-4), dec
    # without it among the lookalikes of one view, the views decide
    c = with_like(view([0.97, 0.5, 0.5], {5001: 0.5}), [9000])
    assert combine_views([a, c]).uid == "0001"


def test_views_and_outsider_pool_stay_bounded() -> None:
    rule = ViewRule(max_views=3, pool_new=4, pool_max=6)
    acc = Views()
    for k in range(10):
        acc = acc.add(view([0.9, 0.5, 0.4], {6000 + 10 * k + i: 0.5 for i in range(8)}), rule)
    assert len(acc.views) == 3 and acc.pool.size <= 6 and acc.pool_rho.shape == (acc.pool.size, 3)


def _region(u: float, v: float) -> LampRegion:
    return LampRegion((int(u) - 60, int(v) - 60, 120, 120), (u, v), False, False, "rows", None,
                      128.0, 10.0)  # fmt: skip


def test_tracker_firms_up_a_lamp_seen_only_partially() -> None:
    calls = []

    def decode(reg: LampRegion) -> LampDecode:
        calls.append(reg.center)
        ev = view([0.95, 0.92, 0.5], {5000 + len(calls): 0.6})
        return LampDecode("itf", "0001", None, 0.3, "itf-registry", ambiguous=True, evidence=ev)

    tr = LampTracker(accumulate=True)
    first = tr.step([_region(400, 300)], 1600, 1200, decode)[0]
    assert first.uid == "0001" and first.ambiguous  # one view: tentative
    second = tr.step([_region(410, 300)], 1600, 1200, decode)[0]
    assert second.uid == "0001" and not second.ambiguous and second.method == "views"
    third = tr.step([_region(420, 300)], 1600, 1200, decode)[0]
    assert third.method == "tracked" and not third.ambiguous and len(calls) == 2
    # without accumulation the lamp stays tentative and is not decoded again
    plain = LampTracker()
    for k in range(3):
        got = plain.step([_region(400 + 10 * k, 300)], 1600, 1200, decode)[0]
        assert got.ambiguous


def test_at_most_one_tentative_lamp_gathers_a_view_per_frame() -> None:
    calls: list[float] = []

    def decode(reg: LampRegion) -> LampDecode:
        calls.append(reg.center[1])
        ev = view([0.9, 0.89, 0.5], {5000: 0.5})  # never decides (ratio 1.1)
        return LampDecode("itf", "0001", None, 0.3, "itf-registry", ambiguous=True, evidence=ev)

    tr = LampTracker(accumulate=True)
    lamps = [_region(400, 300), _region(400, 800)]
    tr.step(lamps, 1600, 1200, decode)
    assert len(calls) == 2  # new lamps: both decoded
    for _ in range(4):
        calls.clear()
        tr.step(lamps, 1600, 1200, decode)
        assert len(calls) == 1


# ---- rendered drives -------------------------------------------------------------------------

REGISTRY = sorted(f"{int(x):04d}" for x in np.random.default_rng(19).choice(10000, 100, False))


def drive(uid: str, seed: int, frames: int = 6) -> list[object]:
    """A lamp showing ``periods`` of a code period sliding across 480 px crops, a fresh code
    phase in every frame (as ``bench.partial_views`` draws them)."""
    gen = np.random.default_rng(seed)
    draw = draw_imaging(gen, narrow_rows=Range(5.0, 8.0))
    period_px = 55.0 * draw.narrow_rows
    periods = float(gen.uniform(0.55, 0.9))
    size = int(math.ceil(max(480.0, 1.3 * period_px) / 2)) * 2
    out = []
    for k in range(frames):
        out.append(domain_crop(
            uid, draw, blur=Blur(motion_px=2.0, to_stripes_deg=30.0), size=size,
            diameter_px=periods * period_px, unit_us=100.0, offset_px=(8.0 * k - 24.0, 0.0),
            phase_us=float(gen.uniform(0.0, 5500.0)), rng=gen,
        ))  # fmt: skip
    return out


def run(frames: list[object], registry: list[str]) -> list[tuple[str | None, bool]]:
    lamps = [RegistryLamp(u, unit_us=100.0) for u in registry]
    tr = LampTracker(accumulate=True)
    got = []
    for r in frames:
        res = decode_image(r.image, row_time_us=r.row_time_us, exposure_us=r.exposure_us,  # type: ignore[attr-defined]
                           registry=lamps, tracker=tr)  # fmt: skip
        assert len(res.lamps) == 1
        got.append((res.lamps[0].uid, res.lamps[0].ambiguous))
    return got


@pytest.mark.parametrize("seed", [4, 5, 8])
def test_rendered_partial_lamp_gets_its_firm_uid_and_its_absence_no_lookalike(seed: int) -> None:
    uid = REGISTRY[seed * 7]
    frames = drive(uid, seed)
    got = run(frames, REGISTRY)
    assert got[0][0] is None or got[0][1], got  # the first view alone: not firm
    firm = [u for u, amb in got if u is not None and not amb]
    assert firm and all(u == uid for u in firm), got
    assert got[-1] == (uid, False), got
    # the same frames with the lamp missing from the registry: never a firm UID
    missing = [u for u in REGISTRY if u != uid]
    assert all(u is None or amb for u, amb in run(frames, missing)), run(frames, missing)
