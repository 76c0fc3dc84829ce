"""The decoders on issue 19's images (``domain_images.py``): tone curves other than the
renderer's (linear, sRGB, gammas 1.8-2.6), and the open set where a view shows less than a
frame or a blur kernel suits a lookalike."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.positioning.decoding.base import DecodeContext
from app.positioning.decoding.classical import ITFDecoder
from app.positioning.decoding.registry import (
    RegistryDecoder,
    all_tau_levels,
    partial_ambiguous,
    window_matches,
)
from app.positioning.decoding.roi import LampRegion
from tests.positioning.domain_images import Case, crop_case

REG = sorted({f"{int(x):04d}" for x in np.random.default_rng(0).choice(10000, 100, replace=False)})


def _truth_region(case: Case) -> LampRegion:
    """The lamp's true disc as a region (the decoders alone, not the detector)."""
    lp = case.lamps[0]
    ext_u = math.hypot(lp.a * math.cos(lp.theta), lp.b * math.sin(lp.theta))
    ext_v = math.hypot(lp.a * math.sin(lp.theta), lp.b * math.cos(lp.theta))
    bbox = (int(lp.center[0] - ext_u), int(lp.center[1] - ext_v), int(2 * ext_u), int(2 * ext_v))
    return LampRegion(bbox=bbox, center=lp.center, cut_by_border=False, too_small=False,
                      stripes_along="cols" if case.imaging.rotate90 else "rows",
                      ellipse=(lp.center[0], lp.center[1], lp.a, lp.b, lp.theta), threshold=0.0,
                      background=0.0)  # fmt: skip


def _ctx(case: Case, uids: set[str] | None) -> DecodeContext:
    im = case.imaging
    return DecodeContext(row_time_us=100.0 / im.narrow_rows, exposure_us=100.0 * im.exposure_tau,
                         uids=frozenset(uids) if uids is not None else None)  # fmt: skip


@pytest.mark.parametrize("tone", ["linear", "2.2", "srgb", "2.6"])
def test_registry_decodes_blurred_crops_of_any_tone(tone: str) -> None:
    """Diagonal blur of 50 px: through gamma 2.2 alone, 1-4 of 12 linear crops decoded."""
    rng = np.random.default_rng(10)
    dec = RegistryDecoder()
    ok = 0
    for _ in range(4):
        uid = REG[int(rng.integers(len(REG)))]
        case = crop_case("diag50", rng, uid=uid, tone=tone)
        res = dec.decode(case.image, _truth_region(case), _ctx(case, set(REG)))
        assert res is None or res.uid == uid
        ok += res is not None
    assert ok >= 3


@pytest.mark.parametrize("tone", ["linear", "2.2", "srgb"])
def test_classical_reads_lightly_blurred_crops_of_any_tone(tone: str) -> None:
    """Diagonal blur of 15 px: the encoded profile read 3 of 12 gamma-encoded crops, the
    linearised one 10 of 12 (and linear crops need it read as it is)."""
    rng = np.random.default_rng(11)
    ok = 0
    for _ in range(6):
        uid = f"{int(rng.integers(10000)):04d}"
        case = crop_case("diag15", rng, uid=uid, tone=tone)
        res = ITFDecoder().decode(case.image, _truth_region(case), _ctx(case, None))
        assert res is None or res.uid == uid
        ok += res is not None
    assert ok >= 4


def test_window_matches_is_a_plain_search() -> None:
    lv = all_tau_levels().astype(np.uint8)
    rng = np.random.default_rng(12)
    cases = [(int(rng.integers(10000)), int(rng.integers(55)), int(rng.integers(5, 56)))
             for _ in range(6)]  # fmt: skip
    # windows of one byte or less, exactly one, one and a bit, the whole frame; wrapping
    cases += [(1234, 0, 1), (5081, 54, 7), (427, 50, 8), (9999, 48, 9), (1, 3, 55), (77, 30, 40)]
    for uid, start, length in cases:
        want = np.roll(lv[uid], -start)[:length]
        hits: set[int] = set()
        for frames in (lv, lv[:, ::-1]):
            twice = np.concatenate([frames, frames], axis=1)
            for s in range(55):
                hits |= set(np.flatnonzero((twice[:, s : s + length] == want).all(axis=1)).tolist())
        assert window_matches(uid, start, length).tolist() == sorted(hits)


def test_partial_views_that_leave_a_digit_open_are_ambiguous() -> None:
    assert not partial_ambiguous(1234, 0.0, False, 55.0)  # a whole frame
    assert partial_ambiguous(1234, 3.0, False, 30.0)  # 30 tau: dozens of UIDs match
    assert not partial_ambiguous(1234, 0.0, False, 50.0)  # start, data and stop seen
    # 9188 seen from tau 11: the first digit's first bars are missed (8188, 8288, 9288 ...)
    assert partial_ambiguous(9188, 11.0, False, 45.0)
    # read backwards, the view at phase p covers tau p + 55 - seen .. p + 55: the same tau
    assert partial_ambiguous(9188, 11.0 + 45.0, True, 45.0)
    assert not partial_ambiguous(1234, 50.0, True, 50.0)


@pytest.mark.parametrize("cond", ["diag50", "perp50", "defocus16", "partial"])
def test_lamps_outside_the_registry_are_not_taken_for_a_registered_one(cond: str) -> None:
    """Over the whole domain (noise, tone, OFF level, exposure up to 1.5 tau), the lamp in
    view missing from the registry, and a one-lamp registry of a wrong UID (the check the
    CNN's proposals go through): no answer."""
    rng = np.random.default_rng(13)
    dec = RegistryDecoder()
    for _ in range(3):
        uid = f"{int(rng.integers(10000)):04d}"
        case = crop_case(cond, rng, uid=uid, domain=True)
        reg = _truth_region(case)
        assert dec.decode(case.image, reg, _ctx(case, set(REG) - {uid})) is None
        other = f"{(int(uid) + 1) % 10000:04d}"
        assert dec.decode(case.image, reg, _ctx(case, {other})) is None
