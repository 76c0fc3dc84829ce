"""Decoder benchmark on crops as in the deep-learning decoder paper: accuracy vs blur, peers,
timings.

Crops of 800 x 800 px with one lamp of ~600 px diameter, a narrow element of ~6 rows
(``render_crop``), random UIDs, random stripe orientation (rows / columns) and readout
direction. Sweeps: motion blur of length K diagonal (45 deg to the stripes) and perpendicular
to the stripes, defocus of radius K. Columns:

- ``classical``: the self-clocked ITF decoder, blind;
- ``cnn``: the learned decoder, blind (only if ``app.positioning.decoding.cnn`` and its model
  are installed);
- ``mf-blind``: the matched-filter decoder of ``decoding.registry`` over all 10,000 UIDs (blind;
  ~200 ms per crop, only with ``--mf-blind``, which also appends it to the blind chain);
- ``cnn+mf``: CNN proposals at any confidence, each confirmed by the matched filter as a
  one-lamp registry with its open-set check (the shipped network, then the heavy-blur one);
- ``blind-chain``: what ``decode_image`` does blind: classical, then cnn+mf;
- ``registry``: the registry-constrained decoder alone, registry of 100 lamps (true UID in it);
- ``reg-chain``: ``decode_image``'s chain with that registry (classical, registry, cnn+mf);
- ``zxing`` (zxing-cpp, ITF only) and ``zbar`` (pyzbar, I25 only, with ZBar's minimum length
  set to 4 through ``zbar_image_scanner_set_config(..., ZBAR_CFG_MIN_LEN, 4)``), given the
  same crop prepared as a barcode (:func:`peer_input`): bars vertical, inverted (ON stripes
  become dark bars), Otsu-binarised; the first text returned counts.

Success = the right UID; wrong = a wrong UID (not "no result"). Also: ROI time on 1600 x 1200
frames (sampling detector vs the full-resolution reference, centre errors) and decode time per
lamp (the registry chain on 20 clear and blurred crops, best of 5 runs each), both measured
first, before the sweep runs the peers. Writes ``<out>/decode.md`` and PNG plots
``<out>/decode_<sweep>.png``.

Run: ``.venv/bin/python -m bench.decode [--n 20] [--seed 0] [--out var/bench] [--quick]``
"""

from __future__ import annotations

import argparse
import ctypes
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from app.positioning.camera import CameraModel
from app.positioning.decoding.base import DecodeContext, Decoder
from app.positioning.decoding.classical import ITFDecoder
from app.positioning.decoding.image import installed_cnn_decoder
from app.positioning.decoding.registry import RegistryDecoder
from app.positioning.decoding.roi import LampRegion, detect_regions
from app.positioning.decoding.verified import verified_decoders
from app.positioning.geometry import Pose
from app.positioning.synth.render import RenderLamp, render_crop, render_frame
from tests.positioning.roi_reference import detect_regions_reference

FULL_K = {
    "diagonal": [0, 5, 9, 15, 20, 30, 40, 50, 70, 100],
    "perpendicular": [0, 5, 9, 15, 20, 30, 40, 50, 70, 100],
    "defocus": [0, 2, 4, 8, 12, 16, 20, 30, 40],
}
QUICK_K = {"diagonal": [0, 15, 50, 100], "perpendicular": [50], "defocus": [16]}
# (sweep, K): (blind goal %, registry goal %)
GOALS = {
    ("diagonal", 0): (100.0, 100.0),
    ("diagonal", 15): (99.0, 100.0),
    ("diagonal", 50): (90.0, 99.0),
    ("diagonal", 100): (60.0, 95.0),
    ("perpendicular", 50): (85.0, 99.0),
    ("defocus", 16): (95.0, 99.0),
}
COLORS = [(200, 60, 40), (40, 140, 40), (30, 30, 200), (160, 40, 160), (0, 140, 200),
          (90, 90, 90), (0, 200, 200), (200, 140, 0)]  # fmt: skip


# ---- peers --------------------------------------------------------------------------------


def zxing_reader() -> Callable[[np.ndarray], list[str]] | None:
    try:
        import zxingcpp
    except ImportError:
        return None

    def read(img: np.ndarray) -> list[str]:
        res = zxingcpp.read_barcodes(img, formats=zxingcpp.BarcodeFormat.ITF)  # type: ignore[arg-type]
        return [r.text for r in res]

    return read


def zbar_reader() -> Callable[[np.ndarray], list[str]] | None:
    try:
        from pyzbar import pyzbar as pz
        from pyzbar import wrapper as zw
    except (ImportError, OSError):
        return None

    def read(img: np.ndarray) -> list[str]:
        h, w = img.shape
        data = np.ascontiguousarray(img).tobytes()
        out: list[str] = []
        with pz._image_scanner() as scanner:
            for sym in set(zw.ZBarSymbol).difference({zw.ZBarSymbol.I25}):
                zw.zbar_image_scanner_set_config(scanner, sym, zw.ZBarConfig.CFG_ENABLE, 0)
            i25 = zw.ZBarSymbol.I25
            zw.zbar_image_scanner_set_config(scanner, i25, zw.ZBarConfig.CFG_ENABLE, 1)
            zw.zbar_image_scanner_set_config(scanner, i25, zw.ZBarConfig.CFG_MIN_LEN, 4)
            with pz._image() as zimg:
                zw.zbar_image_set_format(zimg, pz._FOURCC["L800"])
                zw.zbar_image_set_size(zimg, w, h)
                zw.zbar_image_set_data(zimg, ctypes.c_char_p(data), len(data), None)
                if zw.zbar_scan_image(scanner, zimg) > 0:
                    out = [d.data.decode("ascii", "replace")
                           for d in pz._decode_symbols(pz._symbols_for_image(zimg))]  # fmt: skip
        return out

    return read


def peer_input(img: np.ndarray, stripes_along_cols: bool, binarise: bool = True) -> np.ndarray:
    """What the barcode readers get: the crop turned so its bars are vertical (readers scan
    along rows: bars must cross the scan line), inverted (a barcode's bars are *dark* and its
    quiet zones light; a lamp's ON stripes are bright on a dark background, so unchanged the
    readers see the spaces as bars and no valid start / stop), and binarised with Otsu's
    threshold for ZBar (it reads 0 of 12 clear crops in grey, 12 of 12 binarised); zxing-cpp
    gets the inverted grey crop (12 of 12; binarised, it misreads some). The lamp's quiet (10
    tau OFF) becomes the light quiet zone on both sides of one whole frame (the ITF symbol is
    4 + 36 + 5 = 45 tau) inside the disc."""
    bars_vertical = img if stripes_along_cols else np.rot90(img)
    inv = np.ascontiguousarray(255 - bars_vertical)
    if not binarise:
        return inv
    _, binary = cv2.threshold(inv, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    return np.ascontiguousarray(binary)


# ---- one crop ------------------------------------------------------------------------------


@dataclass
class Tally:
    ok: int = 0
    wrong: int = 0
    n: int = 0
    times_ms: list[float] = field(default_factory=list)

    def add(self, got: str | None, truth: str, ms: float) -> None:
        self.n += 1
        self.ok += got == truth
        self.wrong += got is not None and got != truth
        self.times_ms.append(ms)

    @property
    def pct(self) -> float:
        return 100.0 * self.ok / self.n if self.n else float("nan")

    @property
    def wrong_pct(self) -> float:
        return 100.0 * self.wrong / self.n if self.n else float("nan")


def _blur_kwargs(sweep: str, k: float, rotate90: bool) -> dict[str, float]:
    if k <= 0:
        return {}
    if sweep == "defocus":
        return {"defocus_px": float(k)}
    # Stripes parallel to rows (or to columns with rotate90); angle 0 = along +u.
    across = 0.0 if rotate90 else 90.0
    angle = across + (45.0 if sweep == "diagonal" else 0.0)
    return {"motion_blur_px": float(k), "motion_angle_deg": angle}


def _timed(fn: Callable[[], str | None]) -> tuple[str | None, float]:
    t = time.perf_counter()
    out = fn()
    return out, (time.perf_counter() - t) * 1e3


def _decode_with(dec: Decoder, img: np.ndarray, reg: LampRegion | None,
                 ctx: DecodeContext) -> str | None:  # fmt: skip
    if reg is None:
        return None
    res = dec.decode(img, reg, ctx)
    return res.uid if res is not None else None


def _chain(decs: list[Decoder], img: np.ndarray, reg: LampRegion | None,
           ctx: DecodeContext) -> str | None:  # fmt: skip
    for d in decs:
        uid = _decode_with(d, img, reg, ctx)
        if uid is not None:
            return uid
    return None


def run_point(
    sweep: str,
    k: float,
    n: int,
    rng: np.random.Generator,
    registry: list[str],
    decoders: dict[str, Callable[[np.ndarray, LampRegion | None, str], str | None]],
    peers: dict[str, Callable[[np.ndarray], list[str]]],
) -> dict[str, Tally]:
    tallies = {name: Tally() for name in [*decoders, *peers]}
    for _ in range(n):
        uid = registry[int(rng.integers(len(registry)))]
        rot = bool(rng.integers(2))
        rev = bool(rng.integers(2))
        crop = render_crop(uid, rng=int(rng.integers(1 << 31)), rotate90=rot,
                           readout_reversed=rev,
                           **_blur_kwargs(sweep, k, rot))  # type: ignore[arg-type]  # fmt: skip
        img = crop.image
        t = time.perf_counter()
        regs = detect_regions(img)
        roi_ms = (time.perf_counter() - t) * 1e3
        reg = max(regs, key=lambda r: r.bbox[2] * r.bbox[3]) if regs else None
        for name, fn in decoders.items():
            got, ms = _timed(lambda fn=fn, im=img, rg=reg, u=uid: fn(im, rg, u))  # type: ignore[misc]
            tallies[name].add(got, uid, ms + roi_ms)
        for name, peer in peers.items():
            t = time.perf_counter()
            texts = peer(peer_input(img, rot, binarise=name == "zbar"))
            ms = (time.perf_counter() - t) * 1e3
            got = texts[0] if texts else None
            tallies[name].add(got, uid, ms)
    return tallies


def decode_timing(
    chain: list[Decoder], regdec: RegistryDecoder, ctx: DecodeContext, registry: list[str]
) -> tuple[list[float], list[float], list[float], list[float]]:
    """Decode time per lamp (decode only) on clear and blurred crops: the registry chain and the
    registry decoder alone, best of 5 each; (chain wall, chain CPU, registry wall, registry
    CPU) ms per crop."""
    dec_t: list[float] = []
    reg_t: list[float] = []
    dec_c: list[float] = []
    reg_c: list[float] = []
    for i in range(20):
        uid = registry[i % len(registry)]
        crop = render_crop(uid, rng=1000 + i, motion_blur_px=float(i % 5) * 12,
                           motion_angle_deg=45.0)  # fmt: skip
        regs = detect_regions(crop.image)
        if not regs:
            continue
        img, reg0 = crop.image, regs[0]
        timed: list[tuple[Callable[[], object], list[float], list[float]]] = [
            (lambda im=img, rg=reg0: _chain(chain, im, rg, ctx), dec_t, dec_c),  # type: ignore[misc]
            (lambda im=img, rg=reg0: regdec.decode(im, rg, ctx), reg_t, reg_c),  # type: ignore[misc]
        ]
        for fn, wall, cpu in timed:
            best_w, best_c = np.inf, np.inf
            for _ in range(5):  # best of 5: the machine is shared (the minimum is what repeats)
                t, c = time.perf_counter(), time.process_time()
                fn()
                best_w = min(best_w, (time.perf_counter() - t) * 1e3)
                best_c = min(best_c, (time.process_time() - c) * 1e3)
            wall.append(best_w)
            cpu.append(best_c)
    return dec_t, dec_c, reg_t, reg_c


# ---- ROI timing ----------------------------------------------------------------------------


def roi_bench(frames: int, seed: int) -> dict[str, float]:
    cam = CameraModel(width=1600, height=1200, fx=1400.0, fy=1400.0, cx=799.5, cy=599.5)
    rng = np.random.default_rng(seed)
    t_fast: list[float] = []
    t_ref: list[float] = []
    e_fast: list[float] = []
    e_ref: list[float] = []
    found = [0, 0]
    total = 0
    for f in range(frames):
        lamps = [
            RenderLamp(f"{int(rng.integers(10000)):04d}",
                       [(i - 1.5) * 0.62 + rng.uniform(-0.2, 0.2),
                        (j - 1) * 0.62 + rng.uniform(-0.2, 0.2), 2.04])
            for i in range(4) for j in range(3)
        ]  # fmt: skip
        pose = Pose.from_ypr(0.0, 0.0, 0.0, yaw_deg=float(rng.uniform(-180, 180)))
        fr = render_frame(cam, pose, lamps, row_time_us=100 / 6, exposure_us=20.0, rng=f,
                          rotate90=bool(f % 4 == 3))  # fmt: skip
        truth = [t.center_uv for t in fr.truths if t.visible and not t.cut_by_border]
        total += len(truth)
        detectors: list[tuple[Callable[..., list[LampRegion]], list[float], list[float]]] = [
            (detect_regions, t_fast, e_fast),
            (detect_regions_reference, t_ref, e_ref),
        ]
        for k, (fn, times, errs) in enumerate(detectors):
            reps = []
            for _ in range(5):
                t = time.perf_counter()
                regs = fn(fr.image)
                reps.append((time.perf_counter() - t) * 1e3)
            times.append(float(np.median(reps)))
            for c in truth:
                inner = [r for r in regs if not r.cut_by_border]
                if not inner:
                    continue
                d = min(float(np.hypot(*(np.asarray(r.center) - c))) for r in inner)
                if d < 5:
                    errs.append(d)
                    found[k] += 1
    return {
        "fast_ms": float(np.median(t_fast)),
        "ref_ms": float(np.median(t_ref)),
        "ratio": float(np.median(t_ref) / np.median(t_fast)),
        "fast_err_mean": float(np.mean(e_fast)),
        "fast_err_max": float(np.max(e_fast)),
        "ref_err_mean": float(np.mean(e_ref)),
        "ref_err_max": float(np.max(e_ref)),
        "found_fast": found[0] / max(total, 1),
        "found_ref": found[1] / max(total, 1),
    }


# ---- plots ---------------------------------------------------------------------------------


def plot(
    path: Path,
    title: str,
    ks: list[float],
    series: dict[str, list[float]],
    xlabel: str = "K (px)",
    ylabel: str = "% right",
) -> None:
    w, h, ml, mr, mt, mb = 900, 560, 70, 190, 50, 60
    img = np.full((h, w, 3), 255, np.uint8)
    x0, x1, y0, y1 = ml, w - mr, h - mb, mt
    kmax = max(ks) if max(ks) > 0 else 1.0

    def px(k: float, v: float) -> tuple[int, int]:
        return int(x0 + (x1 - x0) * k / kmax), int(y0 + (y1 - y0) * v / 100.0)

    for v in range(0, 101, 20):
        p, q = px(0, v), px(kmax, v)
        cv2.line(img, p, q, (225, 225, 225), 1)
        cv2.putText(img, f"{v}", (x0 - 40, p[1] + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    for k in ks:
        p = px(k, 0)
        cv2.putText(img, f"{k:g}", (p[0] - 8, y0 + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.42,
                    (0, 0, 0), 1)  # fmt: skip
    cv2.rectangle(img, (x0, y1), (x1, y0), (0, 0, 0), 1)
    cv2.putText(img, title, (x0, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.65, (0, 0, 0), 1)
    cv2.putText(img, xlabel, ((x0 + x1) // 2, h - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (0, 0, 0), 1)  # fmt: skip
    cv2.putText(img, ylabel, (5, mt - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    for i, (name, vals) in enumerate(series.items()):
        col = COLORS[i % len(COLORS)]
        pts = [px(k, v) for k, v in zip(ks, vals, strict=True) if np.isfinite(v)]
        for a, b in zip(pts[:-1], pts[1:], strict=True):
            cv2.line(img, a, b, col, 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, p, 4, col, -1, cv2.LINE_AA)
        ly = mt + 20 + 24 * i
        cv2.line(img, (x1 + 15, ly), (x1 + 40, ly), col, 2)
        cv2.putText(img, name, (x1 + 48, ly + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    cv2.imwrite(str(path), img)


# ---- main ----------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=None, help="crops per point (quick 6, full 25)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="var/bench")
    ap.add_argument("--quick", action="store_true", help="a few points, under a minute")
    ap.add_argument("--mf-blind", action="store_true",
                    help="also run the 10,000-UID matched filter (~200 ms per crop), alone and "
                         "at the end of the blind chain")  # fmt: skip
    ap.add_argument("--no-peers", action="store_true")
    args = ap.parse_args(argv)
    n = args.n if args.n is not None else (6 if args.quick else 25)
    sweeps = QUICK_K if args.quick else FULL_K
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    rng = np.random.default_rng(args.seed)
    registry = sorted({f"{int(x):04d}" for x in rng.choice(10000, 100, replace=False)})
    rt = 100.0 / 6.0
    ctx_blind = DecodeContext(row_time_us=rt, exposure_us=25.0)
    ctx_reg = DecodeContext(row_time_us=rt, uids=frozenset(registry), exposure_us=25.0)
    classical = ITFDecoder()
    cnn = installed_cnn_decoder()
    regdec = RegistryDecoder()
    # Blind: every UID is a candidate, so "the true UID is missing" cannot happen and the
    # margin can stay lower than a registry's (min_ratio 2.0 there).
    mf = RegistryDecoder(name="itf-matched-blind", blind_all=True, top_pairs=96, stage2_max=600,
                         min_ratio=1.6)  # fmt: skip
    decoders: dict[str, Callable[[np.ndarray, LampRegion | None, str], str | None]] = {
        "classical": lambda im, r, u: _decode_with(classical, im, r, ctx_blind),
    }
    # The chains of decode_image (image_decoders): blind classical -> cnn+mf; with a registry
    # classical -> registry -> cnn+mf ("cnn", the network alone at its own threshold, is shown
    # for reference). The 10,000-UID matched filter only with --mf-blind.
    blind_chain: list[Decoder] = [classical]
    reg_chain: list[Decoder] = [classical, regdec]
    if cnn is not None:
        decoders["cnn"] = lambda im, r, u: _decode_with(cnn, im, r, ctx_blind)
        verified = verified_decoders()
        decoders["cnn+mf"] = lambda im, r, u: _chain(verified, im, r, ctx_blind)  # type: ignore[arg-type]
        blind_chain.extend(verified)
        reg_chain.extend(verified)
    if args.mf_blind:
        decoders["mf-blind"] = lambda im, r, u: _decode_with(mf, im, r, ctx_blind)
        blind_chain.append(mf)
    decoders["blind-chain"] = lambda im, r, u: _chain(blind_chain, im, r, ctx_blind)
    decoders["registry"] = lambda im, r, u: _decode_with(regdec, im, r, ctx_reg)
    decoders["reg-chain"] = lambda im, r, u: _chain(reg_chain, im, r, ctx_reg)
    # Open set: the same registry without the lamp in view; any UID returned is wrong.
    decoders["reg-missing"] = lambda im, r, u: _decode_with(
        regdec, im, r, DecodeContext(row_time_us=rt, uids=frozenset(registry) - {u},
                                     exposure_us=25.0))  # fmt: skip
    peers: dict[str, Callable[[np.ndarray], list[str]]] = {}
    if not args.no_peers:
        for name, make in (("zxing", zxing_reader), ("zbar", zbar_reader)):
            pfn = make()
            if pfn is not None:
                peers[name] = pfn
    # warm caches (templates of all UIDs, kernels)
    warm = render_crop(registry[0], rng=0)
    wreg = detect_regions(warm.image)
    if wreg:
        for dfn in decoders.values():
            dfn(warm.image, wreg[0], registry[0])

    # Timings first, in a process that has run only our own decoders (as a service worker):
    # after the sweep (ZBar, zxing-cpp, the 10,000-UID matched filter on hundreds of crops) the
    # same calls measured up to 0.4 ms slower per lamp, by the state those leave behind, not
    # by anything the decoders do.
    dec_t, dec_c, reg_t, reg_c = decode_timing(reg_chain, regdec, ctx_reg, registry)
    roi = roi_bench(6 if args.quick else 20, args.seed)
    lines: list[str] = []

    def emit(s: str = "") -> None:
        print(s)
        lines.append(s)

    names = [*decoders, *peers]
    emit(f"# Decode benchmark (seed {args.seed}, {n} crops per point, "
         f"{'quick' if args.quick else 'full'})")  # fmt: skip
    emit("")
    emit("Success % (wrong-UID %) per point; time = median ms per crop (ROI + decode).")
    results: dict[tuple[str, float], dict[str, Tally]] = {}
    for sweep, ks in sweeps.items():
        emit("")
        emit(f"## {sweep}")
        emit("| K | " + " | ".join(names) + " |")
        emit("|---|" + "---|" * len(names))
        for k in ks:
            tal = run_point(sweep, k, n, rng, registry, decoders, peers)
            results[(sweep, k)] = tal
            cells = [f"{tal[m].pct:.0f} ({tal[m].wrong_pct:.1f})" for m in names]
            emit(f"| {k} | " + " | ".join(cells) + " |")
        plot(out / f"decode_{sweep}.png", f"{sweep} blur: % right vs K ({n} per point)",
             [float(k) for k in ks],
             {m: [results[(sweep, k)][m].pct for k in ks] for m in names})  # fmt: skip
    emit("")
    emit("## Time per crop (median ms, all points)")
    emit("| decoder | median ms | p90 ms |")
    emit("|---|---|---|")
    for m in names:
        ts = [t for tal in results.values() for t in tal[m].times_ms]
        emit(f"| {m} | {np.median(ts):.2f} | {np.percentile(ts, 90):.2f} |")
    total = sum(tal[m].n for tal in results.values() for m in ("classical",))
    wrong_max = {m: max(tal[m].wrong_pct for tal in results.values()) for m in names}
    emit("")
    emit("## Goals (blind = blind-chain, registry = reg-chain)")
    emit("| point | blind % | goal | | registry % | goal | |")
    emit("|---|---|---|---|---|---|---|")
    for (sweep, k), (gb, gr) in GOALS.items():
        if (sweep, k) not in results:
            continue
        tal = results[(sweep, k)]
        b, r = tal["blind-chain"].pct, tal["reg-chain"].pct
        emit(f"| {sweep} K={k} | {b:.1f} | >= {gb:g} | {'PASS' if b >= gb else 'FAIL'} "
             f"| {r:.1f} | >= {gr:g} | {'PASS' if r >= gr else 'FAIL'} |")  # fmt: skip
    for m in ("blind-chain", "reg-chain", "registry", "reg-missing", "classical"):
        emit(f"| wrong UIDs, {m} (max over points) | {wrong_max[m]:.2f} % | < 0.1 % | "
             f"{'PASS' if wrong_max[m] < 0.1 else 'FAIL'} | | | |")  # fmt: skip
    emit("")
    emit("## Timing")
    emit("| item | value | goal | |")
    emit("|---|---|---|---|")
    emit(f"| ROI 1600x1200 (12 lamps), sampling detector | {roi['fast_ms']:.2f} ms | <= 1 ms | "
         f"{'PASS' if roi['fast_ms'] <= 1.0 else 'FAIL'} |")  # fmt: skip
    emit(f"| ROI reference detector | {roi['ref_ms']:.2f} ms | | |")
    emit(f"| speed ratio reference / sampling | {roi['ratio']:.1f} x | | |")
    emit(f"| centre error sampling mean / max | {roi['fast_err_mean']:.3f} / "
         f"{roi['fast_err_max']:.3f} px | < 1 px | "
         f"{'PASS' if roi['fast_err_max'] < 1.0 else 'FAIL'} |")  # fmt: skip
    emit(f"| centre error reference mean / max | {roi['ref_err_mean']:.3f} / "
         f"{roi['ref_err_max']:.3f} px | | |")  # fmt: skip
    emit(f"| lamps found sampling / reference | {100 * roi['found_fast']:.1f} / "
         f"{100 * roi['found_ref']:.1f} % | | |")  # fmt: skip
    emit(f"| decode per lamp, reg-chain (median, wall) | {np.median(dec_t):.2f} ms | <= 2 ms | "
         f"{'PASS' if np.median(dec_t) <= 2.0 else 'FAIL'} |")  # fmt: skip
    emit(f"| decode per lamp, reg-chain (median, CPU time) | {np.median(dec_c):.2f} ms | | |")
    emit(f"| decode per lamp, registry decoder alone (median, wall / CPU) | "
         f"{np.median(reg_t):.2f} / {np.median(reg_c):.2f} ms | | |")  # fmt: skip
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    emit(f"| load average at the end (1 / 5 / 15 min) | {load[0]:.2f} / {load[1]:.2f} / "
         f"{load[2]:.2f} on {os.cpu_count()} CPUs | | |")  # fmt: skip
    emit("")
    emit(f"crops per decoder: {total}; peers: {', '.join(peers) or 'none installed'}; "
         f"cnn: {'yes' if cnn is not None else 'not installed'}; "
         f"wall time {time.perf_counter() - t_start:.0f} s")  # fmt: skip
    (out / "decode.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
