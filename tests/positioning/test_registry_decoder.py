"""Tests for the registry-constrained (matched-filter) ITF decoder."""

from __future__ import annotations

import numpy as np

from app.positioning.decoding.base import DecodeContext, stripe_profile
from app.positioning.decoding.registry import (
    RegistryDecoder,
    all_tau_levels,
    all_templates,
    estimate_frame_period,
    templates,
)
from app.positioning.decoding.roi import detect_regions
from app.positioning.itf import encode_uid
from app.positioning.synth.render import render_crop

REG = sorted({f"{int(x):04d}" for x in np.random.default_rng(7).choice(10000, 100, replace=False)})


def test_tau_table_matches_codec() -> None:
    table = all_tau_levels()
    assert table.shape == (10000, 55) and table.dtype == np.float64
    for i in range(10000):  # every UID (the table is built without the codec)
        row: list[float] = []
        for on, w in encode_uid(f"{i:04d}"):
            row += [1.0 if on else 0.0] * w
        assert np.array_equal(table[i], row), i


def test_templates_exact_and_the_10000_table_rounded_once() -> None:
    """The candidates' templates are float64, the rfft of the frame's levels; the table of all
    10,000 (the outsiders') holds the same values rounded to complex64, read-only."""
    idx = np.arange(3, 10000, 97)
    exact = templates(idx, 4)
    wave = np.repeat(all_tau_levels()[idx], 4, axis=1)
    want = np.fft.rfft(wave, axis=1)
    want[:, 0] = 0.0
    assert exact.dtype == np.complex128 and np.array_equal(exact, want)
    table = all_templates(4)
    assert table.dtype == np.complex64 and table.shape == (10000, 111)
    assert not table.flags.writeable
    assert np.array_equal(table[idx], exact.astype(np.complex64))
    assert float(np.abs(table[idx] - exact).max()) <= 1e-6 * float(np.abs(exact).max())
    assert np.array_equal(RegistryDecoder()._templates(tuple(f"{i:04d}" for i in idx)), exact)


def _crop(uid: str, seed: int, **kw: object):  # type: ignore[no-untyped-def]
    crop = render_crop(uid, size=480, diameter_px=360, narrow_rows=4.0, rng=seed, **kw)  # type: ignore[arg-type]
    reg = max(detect_regions(crop.image), key=lambda r: r.bbox[2] * r.bbox[3])
    return crop, reg


def test_blurred_crops_pick_the_right_uid() -> None:
    dec = RegistryDecoder()
    cases = [
        {"motion_blur_px": 30.0, "motion_angle_deg": 45.0},
        {"motion_blur_px": 25.0, "motion_angle_deg": 90.0},
        {"defocus_px": 10.0},
        {"motion_blur_px": 30.0, "motion_angle_deg": 0.0, "rotate90": True},
        {"readout_reversed": True, "motion_blur_px": 20.0, "motion_angle_deg": 45.0},
    ]
    for i, kw in enumerate(cases):
        uid = REG[7 * i + 3]
        crop, reg = _crop(uid, i, **kw)
        ctx = DecodeContext(row_time_us=crop.row_time_us, uids=frozenset(REG), exposure_us=25.0)
        res = dec.decode(crop.image, reg, ctx)
        assert res is not None and res.uid == uid, (kw, res)
        assert res.reversed == bool(kw.get("readout_reversed", False))
        assert 0.0 < res.confidence <= 1.0


def test_true_uid_missing_gives_no_answer() -> None:
    dec = RegistryDecoder()
    wrong = 0
    for i in range(4):
        uid = "0427" if "0427" not in REG else "0428"
        crop, reg = _crop(uid, 20 + i, motion_blur_px=20.0, motion_angle_deg=45.0)
        ctx = DecodeContext(row_time_us=crop.row_time_us, uids=frozenset(REG))
        res = dec.decode(crop.image, reg, ctx)
        wrong += res is not None
    assert wrong == 0


def test_partial_frame_and_unknown_row_time() -> None:
    dec = RegistryDecoder()
    uid = REG[11]
    # 200 px lamp, 6 rows per narrow: the frame (330 rows) does not fit in the lamp.
    crop = render_crop(uid, size=260, diameter_px=200, narrow_rows=6.0, rng=3)
    reg = detect_regions(crop.image)[0]
    ctx = DecodeContext(row_time_us=crop.row_time_us, uids=frozenset(REG))
    # The 33 tau seen match dozens of UIDs' codes: with the open set (a lamp in view may be
    # missing from the registry) no answer; trusting the registry to be complete, its UID.
    assert dec.decode(crop.image, reg, ctx) is None
    res = RegistryDecoder(partial_open_set=False).decode(crop.image, reg, ctx)
    assert res is not None and res.uid == uid
    # Row time unknown: the frame period comes from the profile's autocorrelation.
    crop2, reg2 = _crop(uid, 5, motion_blur_px=15.0, motion_angle_deg=45.0)
    period = estimate_frame_period(stripe_profile(crop2.image, reg2).values)
    assert period is not None and abs(period - 55 * 4.0) < 2.0
    res2 = dec.decode(crop2.image, reg2, DecodeContext(uids=frozenset(REG)))
    assert res2 is not None and res2.uid == uid and res2.unit_us is None


def test_no_candidates_no_result() -> None:
    crop, reg = _crop(REG[0], 1)
    assert RegistryDecoder().decode(crop.image, reg, DecodeContext(row_time_us=25.0)) is None


def test_heavy_blur_trims_the_rim_and_rejects_missing_lamps() -> None:
    """800 x 800 crops (600 px lamp, 6 rows per narrow) under heavy motion blur: the
    blurred rim is trimmed (pass 2) and the right UID found; with the lamp missing from the
    registry, the open-set check (a better UID outside the registry) gives no answer. More
    cases in test_registry_decoder_blur.py."""
    dec = RegistryDecoder()
    cases = [(50.0, 90.0), (50.0, 90.0), (100.0, 45.0)]
    for i, (k, ang) in enumerate(cases):
        uid = REG[13 * i + 5]
        crop = render_crop(uid, rng=40 + i, motion_blur_px=k, motion_angle_deg=ang)
        reg = max(detect_regions(crop.image), key=lambda r: r.bbox[2] * r.bbox[3])
        ctx = DecodeContext(row_time_us=crop.row_time_us, uids=frozenset(REG), exposure_us=25.0)
        res = dec.decode(crop.image, reg, ctx)
        assert res is not None and res.uid == uid, (k, ang)
        missing = DecodeContext(row_time_us=crop.row_time_us, uids=frozenset(REG) - {uid},
                                exposure_us=25.0)  # fmt: skip
        assert dec.decode(crop.image, reg, missing) is None


def test_open_set_check_and_exact_search_agree_with_the_staged_one() -> None:
    crop, reg = _crop(REG[30], 9, motion_blur_px=20.0, motion_angle_deg=45.0)
    values = stripe_profile(crop.image, reg).values
    exact = RegistryDecoder().match_profile(values, REG, 4.0, exposure_tau=0.25)
    staged = RegistryDecoder(exact=False).match_profile(values, REG, 4.0, exposure_tau=0.25)
    assert exact is not None and staged is not None
    assert exact.uid == staged.uid == REG[30]
    assert exact.rho >= staged.rho - 1e-9
    # without the open-set check the true lamp missing may be mistaken for a lookalike; with
    # it the decoder never answers here
    others = [u for u in REG if u != REG[30]]
    assert RegistryDecoder().match_profile(values, others, 4.0, exposure_tau=0.25).uid is None  # type: ignore[union-attr]


def test_symmetric_grid_is_linspace_exactly() -> None:
    from app.positioning.decoding.registry import symmetric_grid

    for n in range(0, 3000):
        assert np.array_equal(symmetric_grid(n), np.linspace(-1.0, 1.0, n)), n


def test_tau_groups_and_median_match_numpy() -> None:
    from app.positioning.decoding.registry import tau_groups, tau_median

    for taus in ([4.0] * 5, [4.0, 4.0, 6.0], [6.0, 4.0, 4.0, 6.0], [4.0000001, 4.0]):
        assert tau_median(list(taus)) == float(np.median(taus))
        want: dict[float, list[int]] = {}
        for i, t in enumerate(taus):
            want.setdefault(round(t, 6), []).append(i)
        assert tau_groups(list(taus), len(taus)) == want
        assert tau_groups(np.asarray(taus), len(taus)) == want
    assert tau_groups(4.0, 3) == {4.0: [0, 1, 2]}


def _score_reference(dec: RegistryDecoder, fold, m_spec, dirs):  # type: ignore[no-untyped-def]
    """:meth:`RegistryDecoder._score` as first written (kept to pin its arithmetic)."""
    from app.positioning.decoding.registry import spec_weights
    from app.positioning.itf import FRAME_TAU

    nb = FRAME_TAU * dec.bins_per_tau
    num = np.fft.irfft(np.conj(fold.y_spec[dirs]) * m_spec, nb, axis=1)
    if fold.full:
        var = (m_spec.real**2 + m_spec.imag**2) @ spec_weights(m_spec.shape[1], nb) / nb
        den = var[:, None]
    else:
        m = np.fft.irfft(m_spec, nb, axis=1)
        m2 = np.fft.rfft(m * m, axis=1)
        cc = np.conj(fold.w_spec[dirs])
        s1 = np.fft.irfft(cc * m_spec, nb, axis=1)
        s2 = np.fft.irfft(cc * m2, nb, axis=1)
        den = s2 - s1 * s1 / np.maximum(fold.n[dirs], 1)[:, None]
    rho = num / np.sqrt(np.maximum(fold.syy[dirs][:, None] * den, 1e-18))
    best = np.argmax(rho, axis=1)
    return rho[np.arange(rho.shape[0]), best], best


def test_fold_and_score_bit_identical_to_the_reference_formulas() -> None:
    from app.positioning.decoding.registry import all_templates, kernel_one

    crop, reg = _crop(REG[5], 3, motion_blur_px=24.0, motion_angle_deg=45.0)
    values = stripe_profile(crop.image, reg, margin=1.0).values
    dec = RegistryDecoder()
    g = all_templates(dec.bins_per_tau)[[int(u) for u in REG[:12]]]
    k = kernel_one("box", 2.5, g.shape[1], 0.25)
    dirs = np.tile(np.array([0, 1], dtype=np.intp), 6)
    for part in (values, values[: values.size // 3]):  # a whole period, then a partial one
        y, _ = dec._prepare(part, 6.0)
        fold = dec._fold(y, 6.0)
        nb = fold.y_spec.shape[1] * 2 - 2
        pos = np.arange(y.size, dtype=np.float64) * (dec.bins_per_tau / 6.0)
        b = np.minimum(np.mod(pos, nb).astype(np.intp), nb - 1)
        cnt = np.bincount(b, minlength=nb)
        seen = cnt > 0
        mean = np.where(seen, np.bincount(b, weights=y, minlength=nb) / np.maximum(cnt, 1), 0.0)
        mean[seen] -= float(mean[seen].sum()) / max(int(seen.sum()), 1)
        assert np.array_equal(fold.y_spec[0], np.fft.rfft(mean))
        assert fold.full == (part is values)
        m_spec = g * k
        got, want = dec._score(fold, m_spec, dirs), _score_reference(dec, fold, m_spec, dirs)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
