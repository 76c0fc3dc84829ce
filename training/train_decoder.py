"""Train the blind ITF stripe decoder (``app/positioning/decoding/cnn.py``) and export it to ONNX.

Data: a fast 1-D model of what :func:`app.positioning.decoding.cnn.lamp_profile` sees on a
rendered crop (the renderer's exact rolling-shutter integration of the lamp's code per sensor
line, the disc's brightness envelope over the chord band, the vertical part of a motion blur
line kernel and of a defocus disc, ROI errors, shot / read noise, gamma, 8-bit quantisation and
a JPEG round trip of a thin strip), with random UIDs, phases, reading directions, narrow
element 3.5..10.5 lines, lamp 300..760 px, motion blur 0..120 px at 0..90 deg to the stripes,
defocus radius 0..45 px; a few FDMA square waves and steady lamps (never an ITF code) too.
Target: per sample, the LED's level at that line's mid-exposure time.

Validation: real :func:`app.positioning.synth.render.render_crop` outputs (800 x 800, 600 px
lamp, 6 lines per narrow element, as in the deep-learning decoder paper) through the ROI detector
and the shipped decoder code, per blur level; the confidence threshold is calibrated there
(wrong UIDs < 0.1 %) and written to the metadata JSON next to the ONNX file.

Usage (CPU, about 15-20 minutes on 2 cores)::

    python training/train_decoder.py --samples 120000 --epochs 6 \
        --out app/models_data/itf_cnn.onnx --seed 1
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import pickle
import platform
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from app.positioning.decoding.cnn import (  # noqa: E402
    IN_CHANNELS,
    INPUT_NORMS,
    OUT_CHANNELS,
    PROFILE_LENGTH,
    CnnDecoder,
    LampProfile,
    decode_outputs,
    lamp_profile,
    network_input,
)
from app.positioning.decoding.roi import LampRegion, detect_regions  # noqa: E402
from app.positioning.synth.domain import (  # noqa: E402
    CHOICES,
    RANGES,
    Blur,
    Range,
    domain_crop,
    draw_imaging,
    tone_encode,
)
from app.positioning.synth.render import (  # noqa: E402
    LampSignal,
    fdma_signal,
    itf_signal,
    render_crop,
    steady_signal,
)

UNIT_US = 100.0
_LUT = ((np.arange(256) / 255.0) ** 2.2).astype(np.float32)


def log(msg: str) -> None:
    print(msg, flush=True)  # noqa: T201


# ----------------------------------------------------------------------------------------------
# Fast 1-D simulator
# ----------------------------------------------------------------------------------------------


def box_kernel(length: float) -> np.ndarray:
    """Anti-aliased box of ``length`` samples (sum 1)."""
    if length <= 1.0:
        return np.ones(1)
    half = length / 2.0
    n = int(math.ceil(half + 0.5))
    t = np.arange(-n, n + 1, dtype=np.float64)
    w = np.clip(np.minimum(t + 0.5, half) - np.maximum(t - 0.5, -half), 0.0, None)
    return w / w.sum()


def disc_marginal(radius: float) -> np.ndarray:
    """Vertical marginal of a disc kernel of ``radius`` (sum 1)."""
    if radius <= 0.5:
        return np.ones(1)
    n = int(math.ceil(radius))
    t = np.linspace(-n - 0.5, n + 0.5, 8 * (2 * n + 1) + 1)
    w = np.sqrt(np.clip(radius * radius - t * t, 0.0, None))
    w = np.add.reduceat(w[:-1], np.arange(0, w.size - 1, 8))
    return w / w.sum()


def draw_params(
    rng: np.random.Generator, heavy: float = 0.0, domain: float = 0.0
) -> dict[str, float | str]:
    """Random scene parameters for one training profile; a fraction ``heavy`` of them is drawn
    from the heavy-blur regime (across-stripe motion 25..95 lines, defocus radius 10..32 px);
    a fraction ``domain`` has its imaging drawn from issue 19's domain (:func:`draw_domain`)
    and shows down to 1 code period (the others at least 1.17)."""
    kind = "itf"
    u = rng.random()
    if u < 0.04:
        kind = "fdma"
    elif u < 0.06:
        kind = "steady"
    diameter = float(rng.uniform(300.0, 760.0))
    dom = domain > 0 and bool(rng.random() < domain)  # (no draw without it: old recipes repeat)
    if dom:
        max_narrow = min(12.0, diameter / 55.0)
        narrow = float(rng.uniform(2.5, max(max_narrow, 2.6)))
    else:
        max_narrow = min(10.5, 0.95 * 0.93 * diameter / 57.0)
        narrow = float(rng.uniform(3.5, max(max_narrow, 3.6)))
    mode = rng.random()
    k_motion, angle, radius = 0.0, 0.0, 0.0
    if rng.random() < heavy:
        h = rng.random()
        if h < 0.7:
            a = rng.random()
            angle = 45.0 if a < 0.35 else 90.0 if a < 0.7 else float(rng.uniform(20.0, 90.0))
            ky = float(rng.uniform(25.0, 95.0))
            k_motion = ky / math.sin(math.radians(angle))
        elif h < 0.92:
            radius = float(rng.uniform(10.0, 32.0))
        else:
            k_motion = float(rng.uniform(20.0, 80.0))
            angle = float(rng.uniform(30.0, 90.0))
            radius = float(rng.uniform(5.0, 20.0))
    elif mode < 0.12:
        pass
    elif mode < 0.62:
        k_motion = float(rng.uniform(0.0, 120.0))
        a = rng.random()
        angle = 45.0 if a < 0.3 else 90.0 if a < 0.6 else float(rng.uniform(0.0, 90.0))
    elif mode < 0.87:
        radius = float(rng.uniform(0.0, 45.0))
    else:
        k_motion = float(rng.uniform(0.0, 80.0))
        angle = float(rng.uniform(0.0, 90.0))
        radius = float(rng.uniform(0.0, 25.0))
    return {
        "kind": kind,
        "uid": f"{int(rng.integers(10000)):04d}",
        "freq": float(rng.uniform(1000.0, 1e6 / (UNIT_US / narrow) / 4.0)),
        "diameter": diameter,
        "narrow": narrow,
        "k_motion": k_motion,
        "angle": angle,
        "radius": radius,
        "domain": 1.0 if dom else 0.0,
    }


def draw_domain(rng: np.random.Generator) -> dict[str, float | str]:
    """The imaging of a training profile from issue 19's domain
    (:data:`app.positioning.synth.domain.RANGES` / ``CHOICES``): read and shot noise, ambient,
    OFF level, diffuser falloff, vignetting (a gradient and a curvature across the disc),
    brightness to saturation, exposure 0.2-1.5 tau, tone curve (gamma 1.8-2.6, sRGB, linear;
    the decoder still linearises with 2.2), JPEG 50-100 or none, a colour sensor (its noise
    raised by the white balance and demosaicing; Y of YUV in video range 16..235)."""

    def num(key: str) -> float:
        return RANGES[key].draw(rng)

    def choose(key: str) -> str:
        names = list(CHOICES[key])
        p = np.array([CHOICES[key][n] for n in names], dtype=np.float64)
        return names[int(rng.choice(len(names), p=p / p.sum()))]

    bayer = choose("sensor") == "bayer"
    jpeg = choose("jpeg") == "jpeg"
    return {
        "read_noise": num("read_noise"),
        "full_well_e": num("full_well_e"),
        "ambient": num("ambient"),
        "off_level": num("off_level"),
        "radial_falloff": num("radial_falloff"),
        "vignette_n": num("vignette_n"),
        "brightness": num("brightness"),
        "exposure_tau": num("exposure_tau"),
        "tone": choose("tone"),
        "gamma": num("gamma"),
        "jpeg_quality": float(round(num("jpeg_quality"))) if jpeg else 0.0,
        "noise_boost": float(rng.uniform(1.1, 1.8)) if bayer else 1.0,
        "video_range": 1.0 if bayer and choose("colour_output") == "yuv-video" else 0.0,
    }


def simulate(
    p: dict[str, float | str], rng: np.random.Generator
) -> tuple[LampProfile, np.ndarray, np.ndarray]:
    """One simulated profile, its ON labels (PROFILE_LENGTH,) at the network's samples and the
    frame position (tau units, 0..55; NaN for non-ITF lamps) there."""
    narrow = float(p["narrow"])
    r_true = float(p["diameter"]) / 2.0
    ky = float(p["k_motion"]) * math.sin(math.radians(float(p["angle"])))
    radius = float(p["radius"])
    sig: LampSignal
    if p["kind"] == "itf":
        sig = itf_signal(str(p["uid"]), UNIT_US)
    elif p["kind"] == "fdma":
        sig = fdma_signal(float(p["freq"]))
    else:
        sig = steady_signal()
    row_time = UNIT_US / narrow
    dom = draw_domain(rng) if float(p.get("domain", 0.0)) > 0 else None
    if dom is not None:
        exposure = UNIT_US * float(dom["exposure_tau"])
    else:
        exposure = UNIT_US * float(rng.choice([0.25, rng.uniform(0.05, 1.0)]))
    phase = float(rng.uniform(0.0, sig.period_us))
    direction = 1.0 if rng.random() < 0.5 else -1.0
    # ROI estimate (the detector widens the disc across the stripes under blur).
    r_est = r_true * rng.uniform(0.98, 1.03) + ky * rng.uniform(0.0, 0.35)
    r_est += radius * rng.uniform(0.0, 0.4)
    c_est = rng.normal(0.0, 0.5 + 0.03 * ky + 0.03 * radius)
    margin = 0.95
    half_ext = r_est * margin
    l0 = int(math.ceil(c_est - half_ext))
    l1 = int(math.floor(c_est + half_ext))
    kernel = np.convolve(box_kernel(ky), disc_marginal(radius))
    pad = kernel.size // 2 + 1
    y = np.arange(l0 - pad, l1 + pad + 1, dtype=np.float64)  # lines, 0 = true disc centre
    t_line = direction * y * row_time + phase
    m = sig.mean_over(t_line, exposure)
    if dom is not None:
        off_level = float(dom["off_level"])
    else:
        off_level = float(rng.choice([0.0, rng.uniform(0.0, 0.06)]))
    m = off_level + (1.0 - off_level) * m
    # Envelope: fraction of the chord band inside the disc x radial falloff x brightness.
    chord_true = np.sqrt(np.clip(r_true**2 - y**2, 0.0, None))
    band = 0.6 * np.sqrt(np.clip((r_est * margin) ** 2 - (y - c_est) ** 2, 1.0, None))
    inside = np.clip(chord_true / band, 0.0, 1.0)
    falloff = float(dom["radial_falloff"]) if dom is not None else float(rng.uniform(0.1, 0.4))
    xin = np.minimum(chord_true, band)
    env = 1.0 - falloff * (y**2 + xin**2 / 3.0) / r_true**2
    tilt = 1.0 + rng.normal(0.0, 0.05) * y / r_true
    if dom is not None:
        # vignetting cos^n over the disc: a lamp off the axis sees a gradient and a curvature
        # (half-diagonal of the field ~ 0.6 of the focal length: up to ~25 % at n = 4)
        vig = float(dom["vignette_n"]) * 0.5 * (0.3 * r_true / 400.0) ** 2
        tilt = (
            tilt
            * (1.0 + rng.normal(0.0, 1.0) * vig * 2.0 * y / r_true)
            * (1.0 - vig * (y / r_true) ** 2)
        )
        gain = float(dom["brightness"])
        ambient = float(dom["ambient"])
    else:
        gain = float(rng.uniform(0.45, 1.25))
        ambient = float(rng.uniform(0.0, 0.02))
    lin = ambient + gain * inside * env * tilt * m
    blurred = np.convolve(lin, kernel, mode="same")
    blurred[:pad] = blurred[pad]
    blurred[-pad:] = blurred[-pad - 1]
    v = blurred[pad:-pad]
    # Sensor on a thin strip: per-pixel noise scaled so that its mean over the strip has the
    # noise of the real chord band; gamma, 8 bit, optional JPEG; back to linear, mean.
    n_band = np.clip(2.0 * band[pad:-pad], 1.0, None)
    cols = 16
    if dom is not None:
        full_well, read = float(dom["full_well_e"]), float(dom["read_noise"])
        boost = float(dom["noise_boost"])
    else:
        full_well, read, boost = 4000.0, 0.004, float(rng.uniform(0.7, 3.0))
    noise_px = np.sqrt(np.clip(v, 0.0, None) / full_well + read**2)
    scale = np.sqrt(cols / n_band) * boost
    strip = v[:, None] + (noise_px * scale)[:, None] * rng.standard_normal((v.size, cols))
    if dom is not None:
        tone = str(dom["tone"])
        enc = tone_encode(strip.astype(np.float32), tone, float(dom["gamma"]))  # type: ignore[arg-type]
        if dom["video_range"]:
            enc = np.round(16.0 + enc.astype(np.float32) * (219.0 / 255.0)).astype(np.uint8)
    else:
        enc = np.round(np.clip(strip, 0.0, 1.0) ** (1.0 / 2.2) * 255.0).astype(np.uint8)
    if dom is not None and dom["jpeg_quality"] > 0:
        q = int(dom["jpeg_quality"])
        ok, buf = cv2.imencode(".jpg", enc, [int(cv2.IMWRITE_JPEG_QUALITY), q])
        if ok:
            enc = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    elif dom is None and rng.random() < 0.5:
        q = int(rng.integers(55, 96))
        ok, buf = cv2.imencode(".jpg", enc, [int(cv2.IMWRITE_JPEG_QUALITY), q])
        if ok:
            enc = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    values = _LUT[enc].mean(axis=1).astype(np.float64)
    prof = LampProfile(values, l0, c_est, half_ext)
    # Labels at the network's sample positions (level at mid-exposure).
    n = values.size
    pos = np.linspace(0.0, n - 1.0, PROFILE_LENGTH) + l0
    t_mid = direction * pos * row_time + phase + 0.5 * exposure
    labels = sig.level_at(t_mid)
    frame_pos = np.mod(t_mid, sig.period_us) / UNIT_US  # tau units, 0..55
    if p["kind"] == "steady":
        labels = np.ones_like(labels)
    if p["kind"] != "itf":
        frame_pos = np.full_like(frame_pos, np.nan)
    return prof, labels.astype(np.float32), frame_pos.astype(np.float32)


def blur_weight(p: dict[str, float | str]) -> float:
    """Loss weight of a training profile: heavy blur (across-stripe extent in lines) counts more."""
    ky = float(p["k_motion"]) * math.sin(math.radians(float(p["angle"])))
    extent = ky + 2.0 * float(p["radius"])
    return 1.0 + min(extent, 80.0) / 40.0


def make_dataset(
    n: int, seed: int, heavy: float = 0.0, domain: float = 0.0, norm: str = "p99"
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Inputs (n, IN_CHANNELS, L) float16, ON labels (n, L) uint8, frame positions (n, L),
    loss weights (n,)."""
    rng = np.random.default_rng(seed)
    xs = np.empty((n, IN_CHANNELS, PROFILE_LENGTH), dtype=np.float16)
    ys = np.empty((n, PROFILE_LENGTH), dtype=np.uint8)
    fs = np.empty((n, PROFILE_LENGTH), dtype=np.float16)
    ws = np.empty(n, dtype=np.float32)
    t0 = time.time()
    for i in range(n):
        p = draw_params(rng, heavy, domain)
        ws[i] = blur_weight(p)
        prof, lab, fpos = simulate(p, rng)
        xs[i] = network_input(prof, norm=norm)
        ys[i] = lab > 0.5
        fs[i] = fpos
        if (i + 1) % 20000 == 0:
            log(f"  simulated {i + 1}/{n} ({time.time() - t0:.0f} s)")
    return xs, ys, fs, ws


# ----------------------------------------------------------------------------------------------
# Network
# ----------------------------------------------------------------------------------------------


class Block(nn.Module):
    """Conv (1 x k) + BN + ReLU on (B, C, 1, L)."""

    def __init__(self, ci: int, co: int, k: int = 5, dilation: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(
            ci, co, (1, k), padding=(0, dilation * (k // 2)), dilation=(1, dilation), bias=False
        )
        self.bn = nn.BatchNorm2d(co)
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.conv(x)))


class StripeUNet(nn.Module):
    """1-D U-Net (as 1 x L 2-D convolutions, which OpenCV's DNN reads). Per sample: the ON
    logit and (cos, sin) of the frame phase (2 pi x frame position / 55 tau)."""

    def __init__(self, widths: tuple[int, ...] = (12, 16, 24, 32, 48)) -> None:
        super().__init__()
        w = widths
        self.enc = nn.ModuleList()
        self.down = nn.ModuleList()
        self.enc.append(nn.Sequential(Block(IN_CHANNELS, w[0], 7), Block(w[0], w[0], 7)))
        for i in range(1, len(w)):
            self.down.append(nn.Conv2d(w[i - 1], w[i], (1, 2), stride=(1, 2)))
            dil = 1 if i < 3 else 2
            self.enc.append(nn.Sequential(Block(w[i], w[i], 5, dil), Block(w[i], w[i], 5, dil)))
        self.up = nn.ModuleList()
        self.dec = nn.ModuleList()
        for i in range(len(w) - 1, 0, -1):
            self.up.append(nn.ConvTranspose2d(w[i], w[i - 1], (1, 2), stride=(1, 2)))
            self.dec.append(Block(2 * w[i - 1], w[i - 1], 5))
        self.head = nn.Conv2d(w[0], OUT_CHANNELS, (1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        h = self.enc[0](x)
        skips.append(h)
        for down, enc in zip(self.down, self.enc[1:], strict=True):
            h = enc(down(h))
            skips.append(h)
        skips.pop()
        for up, dec in zip(self.up, self.dec, strict=True):
            h = dec(torch.cat([skips.pop(), up(h)], dim=1))
        return self.head(h)


def load_folded_onnx(model: StripeUNet, path: Path) -> None:
    """Start from a shipped ONNX model, whose export folded every BatchNorm into its conv.

    The folded conv weights go back into the convs and the folded biases into the BatchNorms,
    set to the identity (mean 0, variance 1 - eps, scale 1), so the torch model computes what
    the ONNX one does in eval mode; train it with ``freeze_bn`` to keep it that way.
    """
    import onnx
    from onnx import numpy_helper

    graph = onnx.load(str(path)).graph
    init = {i.name: np.array(numpy_helper.to_array(i)) for i in graph.initializer}
    named = {k for k, _ in model.named_parameters()}
    folded = [
        (init[n.input[1]], init[n.input[2]])
        for n in graph.node
        if n.op_type == "Conv" and n.input[1] not in named
    ]
    blocks = [m for _, m in model.named_modules() if isinstance(m, Block)]
    if len(folded) != len(blocks):
        raise ValueError(f"{path}: {len(folded)} folded convs for {len(blocks)} blocks")
    with torch.no_grad():
        for block, (w, b) in zip(blocks, folded, strict=True):
            want = tuple(block.conv.weight.shape)
            if want != w.shape:
                raise ValueError(f"{path}: conv shape {w.shape}, the model has {want}")
            block.conv.weight.copy_(torch.from_numpy(w))
            block.bn.weight.fill_(1.0)
            block.bn.bias.copy_(torch.from_numpy(b))
            block.bn.running_mean.zero_()
            block.bn.running_var.fill_(1.0 - block.bn.eps)
        for name, param in model.named_parameters():
            if name in init:
                param.copy_(torch.from_numpy(init[name]))


def freeze_batchnorm(model: nn.Module) -> None:
    """BatchNorms in eval mode (fixed statistics) while the rest trains."""
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.eval()


# ----------------------------------------------------------------------------------------------
# Validation on real rendered crops
# ----------------------------------------------------------------------------------------------

SWEEP: list[tuple[str, dict[str, float]]] = [
    ("clear", {}),
    ("diag K=15", {"motion_blur_px": 15.0, "motion_angle_deg": 45.0}),
    ("diag K=30", {"motion_blur_px": 30.0, "motion_angle_deg": 45.0}),
    ("diag K=50", {"motion_blur_px": 50.0, "motion_angle_deg": 45.0}),
    ("diag K=75", {"motion_blur_px": 75.0, "motion_angle_deg": 45.0}),
    ("diag K=100", {"motion_blur_px": 100.0, "motion_angle_deg": 45.0}),
    ("perp K=15", {"motion_blur_px": 15.0, "motion_angle_deg": 90.0}),
    ("perp K=50", {"motion_blur_px": 50.0, "motion_angle_deg": 90.0}),
    ("perp K=100", {"motion_blur_px": 100.0, "motion_angle_deg": 90.0}),
    ("defocus r=8", {"defocus_px": 8.0}),
    ("defocus r=16", {"defocus_px": 16.0}),
    ("defocus r=30", {"defocus_px": 30.0}),
    ("defocus r=40", {"defocus_px": 40.0}),
    # issue 19's domain (app.positioning.synth.domain draws, narrow 5-8 rows, as bench.domain)
    ("dom clear", {"_dom": 0.0}),
    ("dom diag K=15", {"_dom": 1.0, "motion_blur_px": 15.0, "motion_angle_deg": 45.0}),
    ("dom diag K=50", {"_dom": 1.0, "motion_blur_px": 50.0, "motion_angle_deg": 45.0}),
    ("dom diag K=100", {"_dom": 1.0, "motion_blur_px": 100.0, "motion_angle_deg": 45.0}),
    ("dom perp K=50", {"_dom": 1.0, "motion_blur_px": 50.0, "motion_angle_deg": 90.0}),
    ("dom defocus r=16", {"_dom": 1.0, "defocus_px": 16.0}),
    ("dom 1-1.5 periods", {"_dom": 2.0}),
    ("dom jpeg60 K=30-60", {"_dom": 3.0}),
    # negatives: any UID returned is wrong
    ("neg fdma", {"_fdma": 1.0}),
    ("neg steady", {"_steady": 1.0}),
    ("neg noise", {"_noise": 1.0}),
]
NEGATIVE = ("neg fdma", "neg steady", "neg noise")


def truth_region(size: int, diameter: float) -> LampRegion:
    """The crop's lamp as the ROI detector would report it when it works."""
    c = (size - 1) / 2.0
    r = diameter / 2.0
    box = (int(round(c - r)), int(round(c - r)), int(round(diameter)), int(round(diameter)))
    return LampRegion(box, (c, c), False, False, "rows", (c, c, r, r, 0.0), 0.0, 0.0)


def domain_val_crop(
    kw: dict[str, float], uid: str, rng: np.random.Generator
) -> tuple[np.ndarray, LampRegion]:
    """A validation crop of issue 19's domain (as ``bench.domain``'s cells: narrow 5-8 rows,
    the lamp 1.6-2.4 code periods, or 1-1.5 for ``_dom`` 2; ``_dom`` 3 the JPEG 60 cell) and
    the ground-truth region of its lamp."""
    kind = int(kw["_dom"])
    fixed: dict[str, object] = {"narrow_rows": Range(5.0, 8.0)}
    if kind == 3:
        fixed.update(jpeg_quality=60, read_noise=Range(0.01, 0.03, log=True),
                     full_well_e=Range(2000.0, 6000.0, log=True))  # fmt: skip
    draw = draw_imaging(rng, **fixed)  # type: ignore[arg-type]
    if kind == 3:
        blur = Blur(motion_px=float(rng.uniform(30, 60)), to_stripes_deg=float(rng.uniform(30, 90)))
    else:
        blur = Blur(
            motion_px=kw.get("motion_blur_px", 0.0),
            to_stripes_deg=kw.get("motion_angle_deg", 90.0),
            defocus_px=kw.get("defocus_px", 0.0),
        )
    periods = float(rng.uniform(1.0, 1.5) if kind == 2 else rng.uniform(1.6, 2.4))
    diameter = min(periods * 55.0 * draw.narrow_rows, 760.0)
    size = max(800, int(np.ceil(diameter * 1.25 / 2)) * 2)
    r = domain_crop(uid, draw, blur=blur, size=size, diameter_px=diameter, unit_us=UNIT_US, rng=rng)
    return r.image, truth_region(size, diameter)


def render_sweep(per_level: int, seed: int, norm: str = "p99") -> list[dict[str, object]]:
    """Rendered validation profiles: per level, random UIDs / phases / directions."""
    rng = np.random.default_rng(seed)
    out: list[dict[str, object]] = []
    t0 = time.time()
    for name, kw in SWEEP:
        for _ in range(per_level):
            uid = f"{int(rng.integers(10000)):04d}"
            rev = bool(rng.random() < 0.5)
            jpeg = int(rng.integers(70, 96)) if rng.random() < 0.5 else None
            seed = int(rng.integers(1 << 31))
            if name == "neg noise":
                img = np.random.default_rng(seed).integers(0, 256, (800, 800)).astype(np.uint8)
                reg = truth_region(800, 600.0)
                prof = lamp_profile(img, reg)
                x = None if prof is None else network_input(prof, norm=norm)
                n_lines = 0 if prof is None else prof.values.size
                out.append({"level": name, "uid": None, "reversed": False, "detected": False,
                            "n_lines": n_lines, "x": x})  # fmt: skip
                continue
            if name.startswith("dom "):
                img, truth = domain_val_crop(kw, uid, np.random.default_rng(seed))
                regions = [r for r in detect_regions(img) if not r.too_small]
                reg = max(regions, key=lambda q: q.bbox[2] * q.bbox[3]) if regions else truth
                prof = lamp_profile(img, reg)
                x = None if prof is None else network_input(prof, norm=norm)
                n_lines = 0 if prof is None else prof.values.size
                out.append({"level": name, "uid": uid, "reversed": False,
                            "detected": bool(regions), "n_lines": n_lines, "x": x})  # fmt: skip
                continue
            extra: dict[str, float] = {}
            if name == "neg fdma":
                extra = {"frequency_hz": float(rng.uniform(800.0, 6000.0)),
                         "motion_blur_px": float(rng.choice([0.0, 15.0, 40.0])),
                         "motion_angle_deg": 45.0}  # fmt: skip
            crop_uid: str | None = None if name.startswith("neg") else uid
            kw_r = {} if name.startswith("neg") else kw
            crop = render_crop(
                crop_uid,
                rng=seed,
                readout_reversed=rev,
                jpeg_quality=jpeg,
                **kw_r,  # type: ignore[arg-type]
                **extra,  # type: ignore[arg-type]
            )
            if name.startswith("neg"):
                uid = None  # type: ignore[assignment]
            regions = detect_regions(crop.image)
            detected = bool(regions) and not regions[0].too_small
            reg = regions[0] if detected else truth_region(800, 600.0)
            prof = lamp_profile(crop.image, reg)
            out.append(
                {
                    "level": name,
                    "uid": uid,
                    "reversed": rev,
                    "detected": detected,
                    "n_lines": 0 if prof is None else prof.values.size,
                    "x": None if prof is None else network_input(prof, norm=norm),
                }
            )
        log(f"  rendered {name} ({time.time() - t0:.0f} s)")
    return out


def evaluate(model: nn.Module, sweep: list[dict[str, object]]) -> list[dict[str, object]]:
    """Per crop: decoded UID (or None) and confidence, through the shipped decoding code."""
    model.eval()
    rows = []
    xs = [s["x"] for s in sweep if s["x"] is not None]
    with torch.no_grad():
        out = model(torch.from_numpy(np.stack(xs).astype(np.float32))[:, :, None, :])
    outs = out.numpy().reshape(len(xs), OUT_CHANNELS, -1)
    k = 0
    for s in sweep:
        uid, conf, method = None, 0.0, ""
        if s["x"] is not None:
            dec = decode_outputs(outs[k], int(s["n_lines"]))  # type: ignore[call-overload]
            k += 1
            if dec is not None:
                uid, conf, method = dec.uid, dec.confidence, dec.method
        rows.append({**s, "pred": uid, "conf": conf, "method": method, "x": None})
    return rows


def table(rows: list[dict[str, object]], threshold: float) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for name, _ in SWEEP:
        sel = [r for r in rows if r["level"] == name]
        acc = [r for r in sel if r["conf"] >= threshold]  # type: ignore[operator]
        if name in NEGATIVE:
            right = len(sel) - sum(r["pred"] is not None for r in acc)
        else:
            right = sum(r["pred"] == r["uid"] for r in acc)
        wrong = sum(r["pred"] is not None and r["pred"] != r["uid"] for r in acc)
        out[name] = {
            "n": len(sel),
            "correct": right / max(len(sel), 1),
            "wrong": wrong / max(len(sel), 1),
            "roi_detected": sum(bool(r["detected"]) for r in sel) / max(len(sel), 1),
            "by_ml": sum(r["method"] == "ml" for r in acc) / max(len(sel), 1),
        }
    return out


def calibrate(rows: list[dict[str, object]], max_wrong: float = 0.0005) -> float:
    """Smallest confidence threshold with at most ``max_wrong`` wrong UIDs over the sweep."""
    dec = [r for r in rows if r["pred"] is not None]
    wrong_conf = sorted((float(r["conf"]) for r in dec if r["pred"] != r["uid"]), reverse=True)
    allowed = int(max_wrong * len(rows))
    if len(wrong_conf) <= allowed:
        return 0.0
    return float(wrong_conf[allowed]) + 1e-6


# ----------------------------------------------------------------------------------------------


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--samples", type=int, default=120_000)
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--val-per-level", type=int, default=60)
    ap.add_argument("--out", type=Path, default=ROOT / "app" / "models_data" / "itf_cnn.onnx")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--time-limit", type=float, default=17.0, help="minutes of training")
    ap.add_argument("--checkpoint", type=Path, default=None, help="save the torch weights here")
    ap.add_argument(
        "--eval-only",
        type=Path,
        default=None,
        help="load these torch weights, skip training: validate, calibrate, export",
    )
    ap.add_argument("--dump", type=Path, default=None, help="write the validation rows (JSON)")
    ap.add_argument("--init", type=Path, default=None, help="fine-tune from these torch weights")
    ap.add_argument(
        "--init-onnx",
        type=Path,
        default=None,
        help="fine-tune from a shipped ONNX model (BatchNorm statistics frozen)",
    )
    ap.add_argument(
        "--heavy",
        type=float,
        default=0.0,
        help="fraction of training profiles drawn from the heavy-blur regime",
    )
    ap.add_argument(
        "--val-cache",
        type=Path,
        default=None,
        help="pickle of the rendered validation sweep (read if present, else written)",
    )
    ap.add_argument("--no-epoch-val", action="store_true", help="validate only at the end")
    ap.add_argument(
        "--freeze-bn",
        action="store_true",
        help="keep the BatchNorm statistics fixed (continuing an --init-onnx run via --init)",
    )
    ap.add_argument(
        "--domain",
        type=float,
        default=0.0,
        help="fraction of training profiles with issue 19's imaging domain (draw_domain)",
    )
    ap.add_argument(
        "--norm",
        choices=INPUT_NORMS,
        default="p99",
        help="input normalisation (cnn.INPUT_NORMS; written to the metadata's input_norm)",
    )
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    t_start = time.time()
    n_sim = args.samples if args.eval_only is None else 0
    log(f"simulating {n_sim} training profiles")
    xs, ys, fs, ws = make_dataset(n_sim, args.seed, args.heavy, args.domain, args.norm)
    if args.val_cache is not None and args.val_cache.is_file():
        log(f"validation crops from {args.val_cache}")
        sweep = pickle.loads(args.val_cache.read_bytes())
    else:
        log(f"rendering validation crops ({args.val_per_level} per level)")
        sweep = render_sweep(args.val_per_level, args.seed + 1000, args.norm)
        if args.val_cache is not None:
            args.val_cache.write_bytes(pickle.dumps(sweep))

    model = StripeUNet()
    n_params = sum(p.numel() for p in model.parameters())
    log(f"model: {n_params} parameters")
    if args.eval_only is not None:
        model.load_state_dict(torch.load(args.eval_only))
        args.epochs = 0
    elif args.init is not None:
        log(f"fine-tuning from {args.init}")
        model.load_state_dict(torch.load(args.init))
    elif args.init_onnx is not None:
        log(f"fine-tuning from {args.init_onnx} (BatchNorm frozen)")
        load_folded_onnx(model, args.init_onnx)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    steps_per_epoch = args.samples // args.batch
    total = max(steps_per_epoch * args.epochs, 1)
    limit_s = args.time_limit * 60.0

    def lr_at(step: int, elapsed: float) -> float:
        # warm-up then cosine, on whichever runs out first: steps or the time limit
        f = max(step / total, elapsed / limit_s)
        if f < 0.05:
            return float(args.lr * (0.1 + 0.9 * f / 0.05))
        return float(args.lr * (0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * min(f, 1.0)))))

    bce = nn.BCEWithLogitsLoss(reduction="none")
    gen = np.random.default_rng(args.seed + 7)
    t_train = time.time()
    step = 0
    stop = False
    for epoch in range(args.epochs) if args.eval_only is None else []:
        model.train()
        if args.init_onnx is not None or args.freeze_bn:
            freeze_batchnorm(model)
        order = gen.permutation(args.samples)
        run = [0.0, 0.0]
        for b in range(steps_per_epoch):
            idx = np.sort(order[b * args.batch : (b + 1) * args.batch])
            x = torch.from_numpy(xs[idx].astype(np.float32))
            y = torch.from_numpy(ys[idx].astype(np.float32))
            f = torch.from_numpy(fs[idx].astype(np.float32))
            w = torch.from_numpy(ws[idx])
            w = w / w.mean()
            flip = torch.from_numpy(gen.random(idx.size) < 0.5)
            x[flip] = torch.flip(x[flip], dims=[2])
            x[flip, 1] = -x[flip, 1]
            y[flip] = torch.flip(y[flip], dims=[1])
            f[flip] = torch.flip(f[flip], dims=[1])
            out = model(x[:, :, None, :]).reshape(idx.size, OUT_CHANNELS, -1)
            loss_on = (bce(out[:, 0], y).mean(dim=1) * w).mean()
            ok = torch.isfinite(f)
            ang = torch.nan_to_num(f) * (2.0 * math.pi / 55.0)
            err = (out[:, 1] - torch.cos(ang)) ** 2 + (out[:, 2] - torch.sin(ang)) ** 2
            loss_ph = (err * ok * w[:, None]).sum() / (ok * w[:, None]).sum().clamp(min=1)
            loss = loss_on + 0.3 * loss_ph
            for g in opt.param_groups:
                g["lr"] = lr_at(step, time.time() - t_train)
            opt.zero_grad()
            loss.backward()
            opt.step()
            step += 1
            run[0] += float(loss_on.detach())
            run[1] += float(loss_ph.detach())
            if (b + 1) % 200 == 0:
                log(f"epoch {epoch + 1} step {b + 1}/{steps_per_epoch} bce {run[0] / 200:.4f} "
                    f"phase {run[1] / 200:.4f} lr {lr_at(step, time.time() - t_train):.2e} "
                    f"({(time.time() - t_train) / 60:.1f} min)")  # fmt: skip
                run = [0.0, 0.0]
            if time.time() - t_train > limit_s:
                log("time limit reached")
                stop = True
                break
        if args.no_epoch_val:  # validated once, after training
            if stop:
                break
            continue
        rows = evaluate(model, sweep)
        tab = table(rows, 0.0)
        log(f"epoch {epoch + 1} validation (no threshold): " + ", ".join(
            f"{k} {v['correct']:.2f}/{v['wrong']:.3f}" for k, v in tab.items()))  # fmt: skip
        if stop:
            break
    train_min = (time.time() - t_train) / 60.0
    if args.checkpoint is not None:
        args.checkpoint.parent.mkdir(parents=True, exist_ok=True)
        torch.save(model.state_dict(), args.checkpoint)

    rows = evaluate(model, sweep)
    thr = calibrate(rows)
    tab = table(rows, thr)
    log(f"confidence threshold {thr:.4f}")
    for k, v in tab.items():
        log(
            f"  {k:14s} correct {v['correct']:.3f} wrong {v['wrong']:.4f} "
            f"roi {v['roi_detected']:.2f} by-ml {v['by_ml']:.2f}"
        )
    if args.dump is not None:
        args.dump.write_text(json.dumps(rows))

    args.out.parent.mkdir(parents=True, exist_ok=True)
    model.eval()
    dummy = torch.zeros(1, IN_CHANNELS, 1, PROFILE_LENGTH)
    torch.onnx.export(
        model, (dummy,), str(args.out), opset_version=13, dynamo=False,
        input_names=["profile"], output_names=["out"],
        dynamic_axes={"profile": {0: "batch"}, "out": {0: "batch"}},
    )  # fmt: skip
    # Check OpenCV's DNN reads it and agrees with torch.
    net = cv2.dnn.readNetFromONNX(str(args.out))
    xb = np.stack([s["x"] for s in sweep[:8] if s["x"] is not None]).astype(np.float32)
    net.setInput(xb[:, :, None, :])
    cv_out = np.asarray(net.forward()).reshape(xb.shape[0], -1)
    with torch.no_grad():
        th_out = model(torch.from_numpy(xb)[:, :, None, :]).numpy().reshape(xb.shape[0], -1)
    diff = float(np.abs(cv_out - th_out).max())
    size_mb = args.out.stat().st_size / 1e6
    log(f"exported {args.out} ({size_mb:.2f} MB); cv2.dnn max |diff| {diff:.2e}")

    training = {
        "samples": args.samples,
        "epochs": args.epochs,
        "batch": args.batch,
        "lr": args.lr,
        "seed": args.seed,
        "init": (
            f"{args.init_onnx} (--init-onnx; BatchNorm frozen)"
            if args.init_onnx is not None
            else None
            if args.init is None
            else "fine-tuned from the previous run's weights"
        ),
        "heavy_blur_fraction": args.heavy,
        "domain_fraction": args.domain,
        "loss_weight": "1 + min(across-stripe blur lines + 2 x defocus radius, 80) / 40",
        "train_minutes": round(train_min, 1),
        "total_minutes": round((time.time() - t_start) / 60.0, 1),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "data": "1-D renderer-faithful simulation; see training/train_decoder.py",
    }
    old_meta = args.out.with_suffix(".json")
    if args.eval_only is not None and old_meta.is_file():  # keep the record of the training run
        training = json.loads(old_meta.read_text()).get("training", training)
    meta = {
        "model": "itf_cnn",
        "description": (
            "1-D U-Net over the lamp's linear-light stripe profile (2 channels: profile / p99, "
            "position across the disc) resampled to input_length samples; output one logit per "
            "sample: LED ON at that line's mid-exposure. Decoded by the exact VLP-ITF v1 codec "
            "(app.positioning.itf.decode_linear), so any of the 10,000 UIDs."
        ),
        "input_length": PROFILE_LENGTH,
        "input_norm": args.norm,
        "input_channels": IN_CHANNELS,
        "input_layout": "NCHW (batch, 2, 1, input_length) float32",
        "output": "NCHW (batch, 3, 1, input_length): ON logit, cos and sin of the frame phase",
        "onnx_opset": 13,
        "parameters": n_params,
        "trained": dt.date.today().isoformat(),
        "training": training,
        "confidence_threshold": thr,
        "validation": {
            "crops": "render_crop 800x800, lamp 600 px, 6 lines/narrow, random UID/phase/"
            "direction, half JPEG q70-95; ROI from detect_regions (ground-truth disc where it "
            "finds none)",
            "per_level": tab,
        },
        "cv2_max_abs_diff": diff,
    }
    args.out.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
    dec = CnnDecoder(model_path=args.out)
    log(f"CnnDecoder.available(): {dec.available(args.out)}; threshold {dec.threshold:.4f}")
    log(f"done in {(time.time() - t_start) / 60:.1f} min")


if __name__ == "__main__":
    main()
