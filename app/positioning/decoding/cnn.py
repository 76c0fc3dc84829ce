"""Learned blind ITF decoder: a small 1-D CNN cleans the stripe profile, the exact codec decodes.

The BN-CNN of *Deep-learning decoder for blurred stripe images* (docs/references.md) classifies
an 800 x 800 crop into one of N fixed lamps. This decoder reads *any* of the 10,000 UIDs, so
adding a lamp needs no retraining:

1. :func:`lamp_profile`: the lamp's 1-D profile across the stripes, in *linear* light (the
   8-bit gamma is undone through a lookup table, so blur is a plain convolution of the code),
   the mean over the central ``chord_fraction`` of the disc's chord on each sensor line
   (vectorised, through row prefix sums; the fitted ellipse, or the bbox when the fit failed).
2. :func:`network_input`: the profile resampled to :data:`PROFILE_LENGTH` samples spanning the
   lamp, scaled by its 99th percentile (its 1st percentile subtracted first for models whose
   metadata says ``"input_norm": "p1p99"``); a second channel holds the position across the
   disc (-1 .. 1) so the net knows where the disc's edges dim the signal.
3. The network (shipped as ONNX, run through OpenCV's DNN module; no torch at run time) is a
   fully convolutional 1-D U-Net: one logit per sample, "is the LED ON at this line's exposure
   time". It is translation-equivariant, so the code's arbitrary phase needs nothing special;
   it learned to undo motion blur (up to ~100 px) and defocus on renderer output.
4. :func:`decode_probabilities`: the ON probability is cut at 0.5 into sub-sample runs, and
   :func:`app.positioning.itf.decode_linear` decodes them with every ITF rule (start / stop,
   exactly two wide elements per digit, the quiet, self-clocking, every whole frame in view
   voting, either direction). A wrong UID needs the network to draw a *valid* wrong code.
5. Confidence: the codec's margin times the network's certainty over the decoded frame
   (the mean of ``|2p - 1|``); :attr:`CnnDecoder.min_confidence` is calibrated on a blur
   sweep of rendered crops (see ``itf_cnn.json`` and ``training/README.md``).

Conventions follow :mod:`app.positioning.decoding.base`: images ``(H, W)`` indexed ``[row, col]``;
a line is a sensor line (an image row for ``stripes_along == "rows"``, a column for
``"cols"``); profiles run in increasing line coordinate and a code read against it is
``reversed``. ``tau_lines`` is the narrow element in lines.

OpenCV DNN nets are not thread-safe: one net per thread (``threading.local``), each loaded
lazily from the model file on first use.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from app.positioning.decoding.base import DecodeContext, LampDecode, itf_decode, runs_from_profile
from app.positioning.decoding.roi import LampRegion
from app.positioning.itf import DIGIT_PATTERNS, DecodeResult, decode_linear

FloatArray = NDArray[np.float64]
Float32Array = NDArray[np.float32]
ImageArray = NDArray[Any]

#: Samples of the network input (the profile across the lamp, resampled).
PROFILE_LENGTH = 512
#: Input channels: the scaled linear profile and the position across the disc.
IN_CHANNELS = 2
#: Output channels per sample: ON logit, cos and sin of the frame phase (2 pi pos / 55 tau).
OUT_CHANNELS = 3
MODELS_DIR = Path(__file__).resolve().parents[2] / "models_data"
MODEL_PATH = MODELS_DIR / "itf_cnn.onnx"
META_PATH = MODELS_DIR / "itf_cnn.json"

#: 8-bit grey (gamma 2.2, as the renderer and most cameras encode) -> linear light.
_LINEAR_LUT: Float32Array = ((np.arange(256, dtype=np.float64) / 255.0) ** 2.2).astype(np.float32)


def to_linear(image: ImageArray) -> Float32Array:
    """Linear light (same shape, float32, 0..1) of an 8-bit (or 0..255 float) grey image."""
    img = np.asarray(image)
    if img.dtype == np.uint8:
        return np.asarray(cv2.LUT(img, _LINEAR_LUT.reshape(1, 256)), dtype=np.float32)
    return np.asarray(np.clip(img.astype(np.float32) / 255.0, 0.0, 1.0) ** 2.2, np.float32)


@dataclass(frozen=True)
class LampProfile:
    """``values`` (n,) mean linear light per line, on lines ``first_line .. first_line + n - 1``
    (consecutive); ``center_line`` and ``half_extent`` the disc's centre and half-size across
    the stripes (lines) as used."""

    values: FloatArray
    first_line: int
    center_line: float
    half_extent: float


def _chords(
    ellipse: tuple[float, float, float, float, float], lines: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Chord ends (lo, hi) (n,) of an ellipse on rows ``lines`` (NaN where it misses)."""
    cu, cv, a, b, th = ellipse
    d = lines - cv
    c, s = np.cos(th), np.sin(th)
    qa = c * c / (a * a) + s * s / (b * b)
    qb = 2.0 * d * c * s * (1.0 / (a * a) - 1.0 / (b * b))
    qc = d * d * (s * s / (a * a) + c * c / (b * b)) - 1.0
    disc = qb * qb - 4.0 * qa * qc
    r = np.sqrt(np.where(disc >= 0, disc, np.nan))
    return cu + (-qb - r) / (2 * qa), cu + (-qb + r) / (2 * qa)


def lamp_profile(
    image: ImageArray,
    region: LampRegion,
    *,
    chord_fraction: float = 0.6,
    margin: float = 0.95,
) -> LampProfile | None:
    """Linear-light profile across the stripes of ``region`` (see the module doc).

    Lines are those within ``margin`` of the disc's half-size from its centre; on each, the
    central ``chord_fraction`` of the (``margin``-shrunk) disc chord is averaged. Without an
    ellipse the bbox gives the disc (centre and semi-axes). ``None`` if fewer than 16 lines.
    """
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError("image must be (H, W) grey")
    x, y, w, h = region.bbox
    if region.ellipse is not None:
        cu, cv, a, b, th = region.ellipse
        ell = (cu, cv, a * margin, b * margin, th)
        if region.stripes_along == "cols":
            ell = (cv, cu, a * margin, b * margin, np.pi / 2.0 - th)
    else:
        if region.stripes_along == "cols":
            x, y, w, h = y, x, h, w
        ell = (x + 0.5 * (w - 1), y + 0.5 * (h - 1), 0.5 * w * margin, 0.5 * h * margin, 0.0)
    if region.stripes_along == "cols":
        img = img.T
    n_lines, n_cols = img.shape
    if min(ell[2], ell[3]) <= 2.0:
        return None
    # Half-extent of the ellipse across the lines (v) from its centre.
    cth, sth = np.cos(ell[4]), np.sin(ell[4])
    ext = float(np.hypot(ell[2] * sth, ell[3] * cth))
    l0 = max(int(np.ceil(ell[1] - ext)), 0)
    l1 = min(int(np.floor(ell[1] + ext)), n_lines - 1)
    if l1 - l0 + 1 < 16:
        return None
    lines = np.arange(l0, l1 + 1, dtype=np.float64)
    lo, hi = _chords(ell, lines)
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * chord_fraction
    ok = np.isfinite(mid)
    c0 = np.where(ok, np.ceil(mid - half), 0.0)
    c1 = np.where(ok, np.floor(mid + half), -1.0)
    c0 = np.clip(c0, 0, n_cols - 1).astype(np.int64)
    c1 = np.clip(c1, -1, n_cols - 1).astype(np.int64)
    c1 = np.where(c1 < c0, c0, c1)  # at least one pixel (the chord's middle) per line
    cmin, cmax = int(c0.min()), int(c1.max())
    sub = to_linear(np.ascontiguousarray(img[l0 : l1 + 1, cmin : cmax + 1]))
    integral = np.asarray(cv2.integral(sub, sdepth=cv2.CV_64F), dtype=np.float64)
    rows = np.arange(sub.shape[0])
    ia, ib = c0 - cmin, c1 - cmin + 1
    sums = (integral[rows + 1, ib] - integral[rows + 1, ia]) - (
        integral[rows, ib] - integral[rows, ia]
    )
    values = sums / (c1 - c0 + 1).astype(np.float64)
    return LampProfile(np.asarray(values, np.float64), l0, float(ell[1]), ext)


#: Input normalisations of :func:`network_input` (a model's metadata ``input_norm``; absent:
#: ``p99``, the models trained before issue 19's domain). ``p99``: the profile divided by its
#: 99th percentile (gain-invariant); ``p1p99``: its 1st percentile subtracted first, then
#: divided by the 1st-99th percentile span (invariant to an offset too: ambient light, the
#: lamp's OFF level, a video-range black level).
INPUT_NORMS = ("p99", "p1p99")


def network_input(
    profile: LampProfile, length: int = PROFILE_LENGTH, norm: str = "p99"
) -> Float32Array:
    """Network input (IN_CHANNELS, length) of a profile: the linear profile resampled to
    ``length`` samples from its first line to its last, normalised by ``norm`` (see
    :data:`INPUT_NORMS`); and the position of every sample across the disc,
    (line - centre) / half_extent."""
    if norm not in INPUT_NORMS:
        raise ValueError(f"norm must be one of {INPUT_NORMS}, not {norm!r}")
    v = profile.values
    n = v.size
    pos = np.linspace(0.0, n - 1.0, length)
    x = np.interp(pos, np.arange(n, dtype=np.float64), v)
    if norm == "p1p99":
        lo, hi = (float(q) for q in np.percentile(v, [1.0, 99.0]))
        x = (x - lo) / max(hi - lo, 1e-4)
    else:
        scale = float(np.percentile(v, 99.0))
        x = x / max(scale, 1e-4)
    t = (profile.first_line + pos - profile.center_line) / max(profile.half_extent, 1.0)
    return np.stack([np.clip(x, 0.0, 4.0), t]).astype(np.float32)


def decode_probabilities(
    prob: FloatArray, n_lines: int, *, min_votes: int = 1
) -> tuple[DecodeResult, float] | None:
    """Decode the network's ON probabilities (L,) of a profile of ``n_lines`` lines.

    Returns the codec result with ``tau`` in lines and the network's certainty over the
    decoded frame (mean ``|2p - 1|`` over the samples of the first agreeing frame), or
    ``None``.
    """
    p = np.asarray(prob, dtype=np.float64)
    widths, levels = runs_from_profile(p, 0.5)
    res = decode_linear(widths, levels, min_confidence=0.0)
    if res is None or res.votes < min_votes:
        return None
    scale = (n_lines - 1.0) / max(p.size - 1.0, 1.0)  # lines per sample
    # Samples spanned by the first frame that voted (28 runs from res.start, reading order).
    bounds = np.concatenate([[0.0], np.cumsum(widths)])
    s0 = res.start if not res.reversed else res.start - 27
    s0 = int(np.clip(s0, 0, widths.size - 1))
    s1 = int(np.clip(s0 + 28, 1, widths.size))
    a, b = int(bounds[s0]), int(np.ceil(bounds[s1]))
    seg = p[a : max(b, a + 1)]
    certainty = float(np.mean(np.abs(2.0 * seg - 1.0)))
    out = DecodeResult(
        uid=res.uid,
        reversed=res.reversed,
        confidence=res.confidence,
        tau=res.tau * scale,
        bias=res.bias * scale,
        start=res.start,
        votes=res.votes,
    )
    return out, certainty


# ---- maximum-likelihood decoding over all UIDs ------------------------------------------------

_CELLS = 4  # grid cells per tau
_FRAME_CELLS = 55 * _CELLS
_PAIR_CELLS = 18 * _CELLS
_LOGIT_CLIP = 6.0


def _pair_templates() -> Float32Array:
    """(100, 72) ON cells of an ITF digit pair (index 10 a + b: a in the bars, b in the
    spaces), 18 tau on a quarter-tau grid."""
    out = np.zeros((100, _PAIR_CELLS), dtype=np.float32)
    for a, pa in DIGIT_PATTERNS.items():
        for b, pb in DIGIT_PATTERNS.items():
            x = 0
            for k in range(5):
                out[10 * a + b, x * _CELLS : (x + pa[k]) * _CELLS] = 1.0
                x += pa[k] + pb[k]
    return out


def _fixed_template() -> Float32Array:
    """(220,) +1 on the frame's fixed bars, -1 on its fixed spaces, 0 over the digit pairs."""
    t = -np.ones(_FRAME_CELLS, dtype=np.float32)
    t[4 * _CELLS : 40 * _CELLS] = 0.0
    for lo, hi in ((0, 1), (2, 3), (40, 43), (44, 45)):
        t[lo * _CELLS : hi * _CELLS] = 1.0
    return t


_PAIRS = _pair_templates()
_FIXED = _fixed_template()
_PAIR_SPAN = _PAIRS - (1.0 - _PAIRS)  # +1 bars, -1 spaces


def _phase_fit(cos: FloatArray, sin: FloatArray) -> tuple[float, float, float] | None:
    """(f0, g, strength) of the phase head: frame position f(i) = f0 + g i (tau, mod 55);
    ``strength`` in [0, 1] is the weighted coherence of the fit."""
    e = cos + 1j * sin
    n = e.size
    amp = float(np.abs(e).sum())
    if amp <= 1e-6 or n < 64:
        return None
    g = 0.0
    for lag in (8, 32, 96):
        if lag >= n // 2:
            break
        acc = np.sum(e[lag:] * np.conj(e[:-lag]))
        step = float(np.angle(acc * np.exp(-2j * np.pi * g * lag / 55.0)))
        g += step * 55.0 / (2.0 * np.pi * lag)
    i = np.arange(n, dtype=np.float64)
    cands = g * (1.0 + np.linspace(-0.03, 0.03, 25))
    ph = np.exp(-2j * np.pi * cands[:, None] * i[None, :] / 55.0)
    sums = ph @ e
    k = int(np.argmax(np.abs(sums)))
    g = float(cands[k])
    f0 = float(np.angle(sums[k]) * 55.0 / (2.0 * np.pi)) % 55.0
    return f0, g, float(np.abs(sums[k]) / amp)


@dataclass(frozen=True)
class MlDecode:
    """Maximum-likelihood decode: ``uid`` (int 0..9999), ``reversed``, ``tau_samples``,
    ``margin`` (smallest pair margin, in tau of fully flipped clipped logits), ``fit`` (share
    of the visible logit mass the best template explains, -1..1), ``strength`` (phase head)."""

    uid: int
    reversed: bool
    tau_samples: float
    margin: float
    fit: float
    strength: float


@dataclass(frozen=True)
class _MlScores:
    """The scores of :func:`ml_decode`'s hypotheses (H of them): ``gs`` the phase slopes (H,),
    ``zsum`` the folded logits (H, 220), ``cover`` periods seen per cell (H, 220), ``s1`` /
    ``s2`` the 100 templates of each digit pair (H, 100), ``fixed`` the fixed part (H,),
    ``total`` the best frame's log-likelihood (H,)."""

    gs: FloatArray
    zsum: FloatArray
    cover: FloatArray
    s1: Float32Array
    s2: Float32Array
    fixed: Float32Array
    total: FloatArray
    strength: float


def _ml_scores(outputs: FloatArray) -> _MlScores | None:
    z = np.clip(np.asarray(outputs[0], dtype=np.float64), -_LOGIT_CLIP, _LOGIT_CLIP)
    fit0 = _phase_fit(np.asarray(outputs[1], np.float64), np.asarray(outputs[2], np.float64))
    if fit0 is None:
        return None
    f0, g, strength = fit0
    n = z.size
    if not 1.0 / 40.0 < abs(g) < 1.0 / 1.2:  # tau between 1.2 and 40 samples
        return None
    shifts = np.arange(-6, 7, dtype=np.float64) / _CELLS
    scales = 1.0 + np.arange(-4, 5, dtype=np.float64) * 0.005
    f0s = (f0 + shifts[:, None] + 0.0 * scales[None, :]).ravel()
    gs = (g * scales[None, :] + 0.0 * shifts[:, None]).ravel()
    # frame coordinate of the profile's ends per hypothesis -> periods to visit
    f_lo = np.minimum(f0s, f0s + gs * (n - 1))
    f_hi = np.maximum(f0s, f0s + gs * (n - 1))
    k0, k1 = int(np.floor(f_lo.min() / 55.0)), int(np.floor(f_hi.max() / 55.0))
    ks = np.arange(k0, k1 + 1, dtype=np.float64)
    x = (np.arange(_FRAME_CELLS, dtype=np.float64) + 0.5) / _CELLS
    f = x[None, None, :] + 55.0 * ks[None, :, None]  # (1, P, 220)
    pos = (f - f0s[:, None, None]) / gs[:, None, None]  # (H, P, 220) sample positions
    inside = (pos >= -0.5) & (pos <= n - 0.5)
    vals = np.interp(pos.ravel(), np.arange(n, dtype=np.float64), z).reshape(pos.shape)
    zsum = np.where(inside, vals, 0.0).sum(axis=1)  # (H, 220)
    cover = inside.sum(axis=1).astype(np.float64)  # (H, 220) periods seen per cell
    zs = zsum.astype(np.float32)
    s1 = zs[:, 4 * _CELLS : 22 * _CELLS] @ _PAIR_SPAN.T  # (H, 100)
    s2 = zs[:, 22 * _CELLS : 40 * _CELLS] @ _PAIR_SPAN.T
    fixed = zs @ _FIXED
    total = (fixed + s1.max(axis=1) + s2.max(axis=1)) / (np.abs(gs) * _CELLS)
    return _MlScores(gs, zsum, cover, s1, s2, fixed, np.asarray(total, np.float64), strength)


def _pair_uid(a: int, b: int) -> int:
    return (a // 10) * 1000 + (a % 10) * 100 + (b // 10) * 10 + (b % 10)


def ml_candidates(
    outputs: Float32Array | FloatArray, *, hypotheses: int = 3, per_pair: int = 3
) -> list[str]:
    """The UIDs the maximum likelihood of :func:`ml_decode` ranks highest, best first: on each
    of its ``hypotheses`` best alignments, every combination of the ``per_pair`` best
    templates of the two digit pairs (at most ``hypotheses x per_pair^2`` UIDs). For a
    verifier that decides among them (``app.positioning.decoding.verified``); empty where
    :func:`ml_decode` finds no alignment or no whole frame."""
    sc = _ml_scores(np.asarray(outputs, dtype=np.float64))
    if sc is None:
        return []
    scored: list[tuple[float, int]] = []
    for h in np.argsort(-sc.total)[: max(hypotheses, 1)]:
        if sc.cover[h, 4 * _CELLS : 40 * _CELLS].min() < 1:
            continue
        top_a = np.argsort(-sc.s1[h])[:per_pair]
        top_b = np.argsort(-sc.s2[h])[:per_pair]
        norm = float(np.abs(sc.gs[h])) * _CELLS
        for a in top_a:
            for b in top_b:
                total = float(sc.fixed[h] + sc.s1[h, a] + sc.s2[h, b]) / norm
                scored.append((total, _pair_uid(int(a), int(b))))
    out: list[str] = []
    for _, uid in sorted(scored, key=lambda t: -t[0]):
        u = f"{uid:04d}"
        if u not in out:
            out.append(u)
    return out


def ml_decode(outputs: FloatArray) -> MlDecode | None:
    """Maximum likelihood over all 10,000 UIDs on the ON logits, aligned by the phase head.

    Hypotheses: the phase fit's (f0, g) shifted by -1.5..1.5 tau and scaled by +-2 %. For each,
    the clipped ON logits are gathered on a quarter-tau frame grid and summed over every visible
    period; the frame's log-likelihood is then the fixed part (start, stop, quiet) plus the
    best of the 100 templates of each digit pair (pairs are 18 tau each whatever the digits,
    so they separate). Exact for the 10,000 UIDs, ~1 ms.
    """
    sc = _ml_scores(outputs)
    if sc is None:
        return None
    gs, zsum, cover, s1, s2, total, strength = (
        sc.gs, sc.zsum, sc.cover, sc.s1, sc.s2, sc.total, sc.strength
    )  # fmt: skip
    best = int(np.argmax(total))
    # every cell of the pairs must have been seen (a whole frame in view)
    if cover[best, 4 * _CELLS : 40 * _CELLS].min() < 1:
        return None
    p1 = np.sort(s1[best])[::-1]
    p2 = np.sort(s2[best])[::-1]
    a = int(np.argmax(s1[best]))
    b = int(np.argmax(s2[best]))
    tau_s = 1.0 / abs(float(gs[best]))
    # margins: score units are logit x cells; one tau fully flipped = 2 clip x cells x periods
    per = max(float(cover[best, 4 * _CELLS : 40 * _CELLS].mean()), 1.0)
    norm = 2.0 * _LOGIT_CLIP * _CELLS * per
    margin = float(min(p1[0] - p1[1], p2[0] - p2[1]) / norm)
    span = np.where(_FIXED != 0, _FIXED, 0.0).astype(np.float64)
    span[4 * _CELLS : 22 * _CELLS] = _PAIR_SPAN[a]
    span[22 * _CELLS : 40 * _CELLS] = _PAIR_SPAN[b]
    mass = float(np.abs(zsum[best]).sum())
    fit = float((zsum[best] * span).sum() / mass) if mass > 0 else -1.0
    uid = _pair_uid(a, b)
    return MlDecode(uid, bool(gs[best] < 0), tau_s, margin, fit, strength)


@dataclass(frozen=True)
class CnnResult:
    """A decode of one profile from the network's outputs: ``tau_lines`` the narrow element in
    lines; ``method`` "runs" (codec on the thresholded ON probability) or "ml" (maximum
    likelihood over all UIDs on the ON logits, aligned by the phase head)."""

    uid: str
    reversed: bool
    confidence: float
    tau_lines: float
    votes: int
    method: str


def ml_confidence(ml: MlDecode) -> float:
    """Confidence in [0, 1] of a maximum-likelihood decode: the smallest pair margin
    (saturating at 0.6 tau flipped) times how well the best template explains the logits (the
    fit, which drops when the phase head misaligned the frame: 0 at 0.7, 1 from 0.95)."""
    m = float(np.clip(ml.margin / 0.6, 0.0, 1.0))
    fit = float(np.clip((ml.fit - 0.7) / 0.25, 0.0, 1.0))
    return m * fit


def decode_outputs(outputs: Float32Array | FloatArray, n_lines: int) -> CnnResult | None:
    """Decode the network's outputs (OUT_CHANNELS, L) for a profile of ``n_lines`` lines.

    Two readings: the codec on the thresholded ON probability ("runs") and the maximum
    likelihood over all UIDs ("ml"). If both decode they must agree (else ``None``: never
    guess) and the confidence is raised; otherwise the one that decodes is reported.
    """
    out = np.asarray(outputs, dtype=np.float64)
    scale = (n_lines - 1.0) / max(out.shape[1] - 1.0, 1.0)  # lines per sample
    runs = decode_probabilities(_sigmoid(out[0]), n_lines)
    ml = ml_decode(out)
    r_res: CnnResult | None = None
    m_res: CnnResult | None = None
    if runs is not None:
        res, certainty = runs
        r_res = CnnResult(
            res.uid, res.reversed, confidence(res, certainty), res.tau, res.votes, "runs"
        )
    if ml is not None:
        m_res = CnnResult(
            f"{ml.uid:04d}", ml.reversed, ml_confidence(ml), ml.tau_samples * scale, 1, "ml"
        )
    if r_res is not None and m_res is not None:
        if r_res.uid != m_res.uid or r_res.reversed != m_res.reversed:
            return None
        # both read the same logits, so agreement is weak extra evidence: the ML confidence,
        # raised by the codec's margin only as far as the ML margin allows
        conf = max(m_res.confidence, r_res.confidence * float(np.sqrt(m_res.confidence)))
        return CnnResult(r_res.uid, r_res.reversed, conf, r_res.tau_lines, r_res.votes, "runs+ml")
    if r_res is not None:  # the ML reading found no whole frame: discount the runs alone
        return CnnResult(
            r_res.uid, r_res.reversed, 0.8 * r_res.confidence, r_res.tau_lines, r_res.votes, "runs"
        )
    return m_res


class _NetHolder:
    """One OpenCV DNN net per thread, loaded lazily from ``path``."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._local = threading.local()

    def net(self) -> Any:
        net = getattr(self._local, "net", None)
        if net is None:
            net = cv2.dnn.readNetFromONNX(str(self.path))
            self._local.net = net
        return net


_HOLDERS: dict[str, _NetHolder] = {}
_HOLDERS_LOCK = threading.Lock()


def _holder(path: Path) -> _NetHolder:
    key = str(path)
    with _HOLDERS_LOCK:
        h = _HOLDERS.get(key)
        if h is None:
            h = _NetHolder(path)
            _HOLDERS[key] = h
        return h


def load_metadata(path: Path = META_PATH) -> dict[str, Any]:
    """The model's metadata JSON (empty dict if missing or unreadable)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _sigmoid(x: Float32Array | FloatArray) -> FloatArray:
    return np.asarray(1.0 / (1.0 + np.exp(-np.clip(x.astype(np.float64), -30, 30))))


@dataclass
class CnnDecoder:
    """Blind learned ITF decoder (any UID); see the module doc.

    ``min_confidence`` defaults to the calibrated threshold in the model's metadata.
    ``cost`` 2.0 puts it after the classical decoders (0.5, 1.0) and before a
    registry-constrained one (use a cost > 2).
    """

    name: str = "cnn"
    cost: float = 2.0
    model_path: Path = MODEL_PATH
    chord_fraction: float = 0.6
    margin: float = 0.95
    min_confidence: float | None = None
    _threshold: float = field(default=0.0, init=False, repr=False)
    _norm: str = field(default="p99", init=False, repr=False)

    def __post_init__(self) -> None:
        meta = load_metadata(Path(self.model_path).with_suffix(".json"))
        norm = meta.get("input_norm", "p99")
        self._norm = norm if norm in INPUT_NORMS else "p99"
        if self.min_confidence is None:
            thr = meta.get("confidence_threshold", 0.0)
            self._threshold = float(thr) if isinstance(thr, int | float) else 0.0
        else:
            self._threshold = float(self.min_confidence)

    @property
    def threshold(self) -> float:
        """The confidence below which a decode is dropped."""
        return self._threshold

    @property
    def input_norm(self) -> str:
        """The model's input normalisation (:data:`INPUT_NORMS`, from its metadata)."""
        return self._norm

    @classmethod
    def available(cls, model_path: Path = MODEL_PATH) -> bool:
        """The model file exists and OpenCV's DNN module loads it."""
        if not Path(model_path).is_file():
            return False
        try:
            _holder(Path(model_path)).net()
        except cv2.error:
            return False
        return True

    def infer(self, inputs: Float32Array) -> Float32Array:
        """Raw outputs (B, OUT_CHANNELS, L) for network inputs (B, IN_CHANNELS, L)."""
        x = np.ascontiguousarray(inputs[:, :, None, :], dtype=np.float32)
        net = _holder(Path(self.model_path)).net()
        net.setInput(x)
        out = np.asarray(net.forward(), dtype=np.float32)
        return out.reshape(x.shape[0], OUT_CHANNELS, -1)

    def decode(
        self, image: ImageArray, region: LampRegion, context: DecodeContext
    ) -> LampDecode | None:
        return self.decode_many(image, [region], context)[0]

    def decode_many(
        self, image: ImageArray, regions: Sequence[LampRegion], context: DecodeContext
    ) -> list[LampDecode | None]:
        """Decode several lamps of one image with one batched network call."""
        profiles = [
            lamp_profile(image, r, chord_fraction=self.chord_fraction, margin=self.margin)
            for r in regions
        ]
        idx = [i for i, p in enumerate(profiles) if p is not None]
        out: list[LampDecode | None] = [None] * len(regions)
        if not idx:
            return out
        batch = np.stack(
            [network_input(profiles[i], norm=self._norm) for i in idx]  # type: ignore[arg-type]
        )
        raw = self.infer(batch)
        for k, i in enumerate(idx):
            prof = profiles[i]
            assert prof is not None
            out[i] = self._result(raw[k], prof.values.size, context)
        return out

    def propose(
        self, image: ImageArray, region: LampRegion, context: DecodeContext, *, top: int = 0
    ) -> tuple[LampDecode | None, list[str]]:
        """:meth:`decode` and, from the same network pass, the ``top`` UIDs the maximum
        likelihood ranks highest (:func:`ml_candidates`; none when ``top`` is 0), for a
        verifier to choose among."""
        prof = lamp_profile(image, region, chord_fraction=self.chord_fraction, margin=self.margin)
        if prof is None:
            return None, []
        raw = self.infer(network_input(prof, norm=self._norm)[None])[0]
        res = self._result(raw, prof.values.size, context)
        cands = ml_candidates(raw)[:top] if top > 0 else []
        return res, cands

    def _result(self, raw: Float32Array, n_lines: int, context: DecodeContext) -> LampDecode | None:
        res = decode_outputs(raw, n_lines)
        if res is None:
            return None
        conf = res.confidence
        if conf < self._threshold:
            return None
        return itf_decode(self.name, res.uid, conf, res.reversed, res.tau_lines, res.votes, context)


def confidence(res: DecodeResult, certainty: float) -> float:
    """Combined confidence in [0, 1]: the network's certainty over the frame, scaled up by the
    codec's width margin and by a second agreeing frame."""
    codec = float(np.clip(res.confidence, 0.0, 1.0))
    votes = min(res.votes, 2)
    return float(np.clip(certainty * (0.5 + 0.5 * codec) * (0.85 + 0.15 * (votes - 1)), 0, 1))
