"""CNN proposals confirmed by the matched filter: more heavy-blur reads, no wrong ones."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from app.positioning.decoding.base import DecodeContext, LampDecode
from app.positioning.decoding.cnn import CnnDecoder
from app.positioning.decoding.roi import LampRegion, detect_regions
from app.positioning.decoding.verified import VerifiedCnnDecoder
from app.positioning.synth.render import render_crop

pytestmark = pytest.mark.skipif(not CnnDecoder.available(), reason="CNN model not installed")


def _crop(uid: str, seed: int, **blur: float) -> tuple[np.ndarray, LampRegion]:
    img = render_crop(uid, rng=seed, **blur).image  # type: ignore[arg-type]
    regions = detect_regions(img)
    assert regions
    return img, max(regions, key=lambda r: r.bbox[2] * r.bbox[3])


DIAG_50 = {"motion_blur_px": 50.0, "motion_angle_deg": 135.0}


def test_heavy_blur_reads_are_confirmed_and_never_wrong() -> None:
    rng = np.random.default_rng(5)
    verified, plain = VerifiedCnnDecoder(), CnnDecoder()
    right = wrong = extra = 0
    for _ in range(8):
        uid = f"{int(rng.integers(10000)):04d}"
        img, region = _crop(uid, int(rng.integers(1 << 30)), **DIAG_50)
        got = verified.decode(img, region, DecodeContext())
        base = plain.decode(img, region, DecodeContext())
        ok = got is not None and got.uid == uid
        right += ok
        wrong += got is not None and got.uid != uid
        extra += ok and not (base is not None and base.uid == uid)
    assert wrong == 0
    assert right >= 4
    assert extra >= 1  # reads the CNN's own threshold drops


def test_a_wrong_proposal_is_refused() -> None:
    img, region = _crop("6715", 3, defocus_px=8.0)
    dec = VerifiedCnnDecoder()
    honest = dec.decode(img, region, DecodeContext())
    assert honest is not None and honest.uid == "6715" and honest.decoder == "cnn+mf"

    class Misreader(CnnDecoder):
        def decode(
            self, image: np.ndarray, region: LampRegion, context: DecodeContext
        ) -> LampDecode | None:
            res = super().decode(image, region, context)
            return None if res is None else replace(res, uid="6716", confidence=0.99)

    liar = VerifiedCnnDecoder(proposer=Misreader(min_confidence=0.0))
    assert liar.decode(img, region, DecodeContext()) is None


def test_candidates_never_admit_a_wrong_uid() -> None:
    """With the maximum likelihood's candidates as a small registry the matched filter still
    answers only what passes its open-set check: on heavy blur, right or nothing."""
    rng = np.random.default_rng(11)
    dec, alone = VerifiedCnnDecoder(candidates=27), VerifiedCnnDecoder()
    right = right_alone = 0
    for _ in range(6):
        uid = f"{int(rng.integers(10000)):04d}"
        img, region = _crop(uid, int(rng.integers(1 << 30)), motion_blur_px=90.0,
                            motion_angle_deg=60.0)  # fmt: skip
        got = dec.decode(img, region, DecodeContext())
        assert got is None or got.uid == uid
        right += got is not None
        base = alone.decode(img, region, DecodeContext())
        right_alone += base is not None and base.uid == uid
    assert right > right_alone  # 3 against 2 (2026-12-22)


def test_non_itf_lamps_give_nothing() -> None:
    img, region = _crop(None, 4, frequency_hz=2500.0)  # type: ignore[arg-type]
    assert VerifiedCnnDecoder().decode(img, region, DecodeContext()) is None
