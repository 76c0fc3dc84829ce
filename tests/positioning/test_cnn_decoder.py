"""Tests for the learned blind ITF decoder (shipped ONNX model run through OpenCV's DNN)."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from app.positioning.decoding.base import DecodeContext
from app.positioning.decoding.classical import DecoderChain, ITFDecoder
from app.positioning.decoding.cnn import (
    META_PATH,
    MODEL_PATH,
    PROFILE_LENGTH,
    CnnDecoder,
    LampProfile,
    decode_outputs,
    lamp_profile,
    ml_candidates,
    ml_decode,
    network_input,
)
from app.positioning.decoding.roi import LampRegion, detect_regions
from app.positioning.itf import frame_edges
from app.positioning.synth.render import render_crop

ROOT = Path(__file__).resolve().parents[2]


def _disc_region(size: int = 800, diameter: float = 600.0) -> LampRegion:
    c, r = (size - 1) / 2.0, diameter / 2.0
    box = (int(round(c - r)), int(round(c - r)), int(round(diameter)), int(round(diameter)))
    return LampRegion(box, (c, c), False, False, "rows", (c, c, r, r, 0.0), 0.0, 0.0)


def _region(image: np.ndarray) -> LampRegion:
    regions = detect_regions(image)
    return regions[0] if regions else _disc_region(image.shape[0], 0.75 * image.shape[0])


@pytest.fixture(scope="module")
def decoder() -> CnnDecoder:
    assert CnnDecoder.available(), f"model missing or unreadable: {MODEL_PATH}"
    return CnnDecoder()


def test_model_ships_and_loads_without_torch() -> None:
    assert MODEL_PATH.is_file() and MODEL_PATH.stat().st_size < 5_000_000
    code = (
        "import sys\n"
        "from app.positioning.decoding.cnn import CnnDecoder\n"
        "assert CnnDecoder.available()\n"
        "assert 'torch' not in sys.modules and 'onnxruntime' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, timeout=60)


def test_metadata() -> None:
    import json

    meta = json.loads(META_PATH.read_text())
    assert meta["input_length"] == PROFILE_LENGTH
    assert 0.0 <= meta["confidence_threshold"] < 1.0
    assert "per_level" in meta["validation"] and meta["trained"]


def test_decoder_protocol(decoder: CnnDecoder) -> None:
    assert decoder.name == "cnn"
    assert ITFDecoder().cost < decoder.cost < 3.0


@pytest.mark.parametrize(
    ("uid", "kw"),
    [
        ("0427", {}),
        ("9031", {"jpeg_quality": 80}),
        ("5566", {"motion_blur_px": 15.0, "motion_angle_deg": 45.0}),
        ("1208", {"motion_blur_px": 15.0, "motion_angle_deg": 45.0, "readout_reversed": True}),
        ("7310", {"motion_blur_px": 20.0, "motion_angle_deg": 90.0}),
        ("0042", {"defocus_px": 8.0}),
        ("3895", {"defocus_px": 8.0, "jpeg_quality": 85, "readout_reversed": True}),
    ],
)
def test_decodes_clear_and_blurred(decoder: CnnDecoder, uid: str, kw: dict[str, object]) -> None:
    crop = render_crop(uid, rng=int(uid), **kw)  # 800 x 800, lamp 600 px, 6 rows per narrow
    res = decoder.decode(crop.image, _region(crop.image), DecodeContext(crop.row_time_us))
    assert res is not None and res.kind == "itf" and res.decoder == "cnn"
    assert res.uid == uid
    assert res.reversed == bool(kw.get("readout_reversed", False))
    assert res.unit_us == pytest.approx(100.0, rel=0.1)
    assert 0.0 < res.confidence <= 1.0


def test_rotated_image(decoder: CnnDecoder) -> None:
    crop = render_crop("2718", rng=3, rotate90=True, motion_blur_px=10.0, motion_angle_deg=45.0)
    regions = detect_regions(crop.image)
    assert regions and regions[0].stripes_along == "cols"
    res = decoder.decode(crop.image, regions[0], DecodeContext())
    assert res is not None and res.uid == "2718"


def test_never_wrong_on_a_blur_sweep(decoder: CnnDecoder) -> None:
    rng = np.random.default_rng(21)
    wrong = right = 0
    for i in range(16):
        uid = f"{int(rng.integers(10000)):04d}"
        kw = [
            {"motion_blur_px": 50.0, "motion_angle_deg": 45.0},
            {"motion_blur_px": 50.0, "motion_angle_deg": 90.0},
            {"defocus_px": 16.0},
            {"motion_blur_px": 100.0, "motion_angle_deg": 45.0},
        ][i % 4]
        crop = render_crop(uid, rng=200 + i, readout_reversed=bool(i % 3 == 0), **kw)
        res = decoder.decode(crop.image, _region(crop.image), DecodeContext())
        wrong += res is not None and res.uid != uid
        right += res is not None and res.uid == uid
    assert wrong == 0
    assert right >= 2  # heavy blur: the model is small (see itf_cnn.json for the rates)


def test_rejects_noise_fdma_and_steady_lamps(decoder: CnnDecoder) -> None:
    rng = np.random.default_rng(4)
    ctx = DecodeContext()
    for i in range(6):
        noise = rng.integers(0, 256, (800, 800)).astype(np.uint8)
        assert decoder.decode(noise, _disc_region(), ctx) is None
        flat = np.full((800, 800), 20 + 30 * i, dtype=np.uint8)
        assert decoder.decode(flat, _disc_region(), ctx) is None
    for f in (1000.0, 2200.0, 4100.0):
        crop = render_crop(None, frequency_hz=f, rng=int(f))
        assert decoder.decode(crop.image, _region(crop.image), ctx) is None
    steady = render_crop(None, rng=9)
    assert decoder.decode(steady.image, _region(steady.image), ctx) is None


def test_batch_chain_and_threads(decoder: CnnDecoder) -> None:
    crops = [render_crop(u, rng=k) for k, u in enumerate(("1111", "2468", "8080"))]
    # batch over several lamps of one (stacked) image gives the same as one by one
    image = np.concatenate([c.image for c in crops], axis=0)
    regions = []
    for k in range(3):  # the detector merges touching crops: place the discs by hand
        c, r = 399.5, 300.0
        box = (100, 100 + 800 * k, 600, 600)
        ell = (c, c + 800 * k, r, r, 0.0)
        regions.append(LampRegion(box, (c, c + 800 * k), False, False, "rows", ell, 0.0, 0.0))
    many = decoder.decode_many(image, regions, DecodeContext())
    assert [r.uid if r else None for r in many] == ["1111", "2468", "8080"]
    # in a chain after the classical decoder
    blurred = render_crop("6543", rng=5, motion_blur_px=25.0, motion_angle_deg=90.0)
    chain = DecoderChain([ITFDecoder(), decoder])
    res = chain.decode(blurred.image, _region(blurred.image), DecodeContext())
    assert res is not None and res.uid == "6543"
    # thread-safe: one net per thread
    results: list[str | None] = []
    lock = threading.Lock()

    def work(k: int) -> None:
        c = crops[k % 3]
        r = decoder.decode(c.image, _region(c.image), DecodeContext())
        with lock:
            results.append(r.uid if r else None)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(results) == sorted(["1111", "2468", "8080"] * 2)


def test_ml_decode_on_ideal_outputs() -> None:
    """The maximum-likelihood reading is exact on clean network outputs, both directions."""
    rng = np.random.default_rng(8)
    for uid in ("0000", "9999", "1234", "5070"):
        edges, levels = frame_edges(uid)
        tau_s = float(rng.uniform(3.0, 8.0))
        i = np.arange(PROFILE_LENGTH, dtype=np.float64)
        pos = (float(rng.uniform(0, 55)) + i / tau_s) % 55.0
        on = levels[np.searchsorted(edges / 100.0, pos, side="right") - 1]
        ang = 2 * np.pi * pos / 55.0
        out = np.stack([np.where(on, 5.0, -5.0), np.cos(ang), np.sin(ang)])
        for rev in (False, True):
            o = out[:, ::-1] if rev else out
            ml = ml_decode(o)
            assert ml is not None and f"{ml.uid:04d}" == uid and ml.reversed == rev
            assert ml.tau_samples == pytest.approx(tau_s, rel=0.01)
            res = decode_outputs(o, PROFILE_LENGTH)
            assert res is not None and res.uid == uid
            cands = ml_candidates(o)
            assert cands[0] == uid and 1 < len(cands) <= 27 and len(set(cands)) == len(cands)
            assert ml_candidates(o, hypotheses=1, per_pair=1) == [uid]


def test_profile_matches_network_input_shape() -> None:
    crop = render_crop("0427", rng=1)
    prof = lamp_profile(crop.image, _region(crop.image))
    assert prof is not None and 500 < prof.values.size < 600
    x = network_input(prof)
    assert x.shape == (2, PROFILE_LENGTH) and x.dtype == np.float32
    assert x[1, 0] == pytest.approx(-1.0, abs=0.02) and x[1, -1] == pytest.approx(1.0, abs=0.02)


def test_network_input_p1p99_is_offset_and_gain_invariant() -> None:
    crop = render_crop("0427", rng=1)
    prof = lamp_profile(crop.image, _region(crop.image))
    assert prof is not None
    moved = LampProfile(0.4 * prof.values + 0.07, prof.first_line, prof.center_line,
                        prof.half_extent)  # fmt: skip
    a, b = network_input(prof, norm="p1p99"), network_input(moved, norm="p1p99")
    assert np.allclose(a, b, atol=1e-5)
    # the old normalisation is gain-invariant only (the shipped models' metadata chooses)
    assert not np.allclose(network_input(prof), network_input(moved), atol=1e-2)
    with pytest.raises(ValueError):
        network_input(prof, norm="p5")
