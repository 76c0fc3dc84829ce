"""VLP-ITF v1 light code: encoder and self-clocked decoder (spec ``vlp-itf-v1.md`` sections 2-3).

A lamp UID (four decimal digits, a string) is sent as an Interleaved 2 of 5 frame of 28
elements, 55 tau long, repeated back to back forever:
``start (bar N, space N, bar N, space N) | 20 data elements | stop (bar W, space N, bar N) |
quiet (space Q)`` with N = 1 tau, W = 3 tau, Q = 10 tau.

Conventions:

- Timing is in microseconds (``unit_us`` = tau). Decoders are *self-clocked*: widths may be in
  any unit (microseconds, sensor rows, pixels); the estimated tau is returned in that unit.
- An element is ``(is_on, width)``; ``True`` = LED ON (a bar, a bright stripe), ``False`` =
  OFF (a space, a dark stripe). Sequences are given in the order they were observed (time
  increasing for a sensor read top-down); a reversed observation decodes with
  ``reversed=True``.
- Array shapes: a cyclic frame is ``(28,)``; batched frames are ``(B, 28)``.
- Pure: numpy and the standard library only.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

NARROW = 1
WIDE = 3
QUIET = 10
FRAME_ELEMENTS = 28
FRAME_TAU = 55
ON_TAU = 24

#: Interleaved 2 of 5 digit patterns (1 = narrow, 3 = wide), spec section 2.
DIGIT_PATTERNS: dict[int, tuple[int, int, int, int, int]] = {
    0: (1, 1, 3, 3, 1),
    1: (3, 1, 1, 1, 3),
    2: (1, 3, 1, 1, 3),
    3: (3, 3, 1, 1, 1),
    4: (1, 1, 3, 1, 3),
    5: (3, 1, 3, 1, 1),
    6: (1, 3, 3, 1, 1),
    7: (1, 1, 1, 3, 3),
    8: (3, 1, 1, 3, 1),
    9: (1, 3, 1, 3, 1),
}

# 5-bit wide mask (bit k set = element k is wide, k = 0..4) -> digit, -1 if not a digit.
_MASK_TO_DIGIT: IntArray = np.full(32, -1, dtype=np.int64)
for _d, _pat in DIGIT_PATTERNS.items():
    _MASK_TO_DIGIT[sum(1 << k for k, w in enumerate(_pat) if w == WIDE)] = _d

# Decision limits on width / tau (after bias correction).
_N_MIN = 0.4  # a narrow must be wider than this
_NW_SPLIT = 2.0  # narrow below, wide above
_W_MAX = 4.8  # a wide must be narrower than this
_Q_MIN = 5.5  # the quiet must lie in (_Q_MIN, _Q_MAX)
_Q_MAX = 17.0
_BIAS_MAX = 0.6  # |bar/space width bias| allowed, in tau


def validate_uid(uid: str) -> str:
    """Return ``uid`` if it is four decimal digits, else raise ``ValueError``."""
    if not (isinstance(uid, str) and len(uid) == 4 and uid.isascii() and uid.isdigit()):
        raise ValueError(f"UID must be four decimal digits, got {uid!r}")
    return uid


def encode_uid(uid: str) -> list[tuple[bool, int]]:
    """One frame as 28 ``(is_on, width_in_tau)`` elements in emission order (55 tau)."""
    digits = [int(c) for c in validate_uid(uid)]
    out: list[tuple[bool, int]] = [(True, 1), (False, 1), (True, 1), (False, 1)]
    for first, second in ((digits[0], digits[1]), (digits[2], digits[3])):
        for k in range(5):
            out.append((True, DIGIT_PATTERNS[first][k]))
            out.append((False, DIGIT_PATTERNS[second][k]))
    out += [(True, WIDE), (False, NARROW), (True, NARROW), (False, QUIET)]
    return out


def frame_signal(uid: str, unit_us: float = 100.0) -> tuple[FloatArray, BoolArray]:
    """Durations (28,) in microseconds and levels (28,) of one frame, in emission order."""
    if not 0.0 < unit_us:
        raise ValueError("unit_us must be positive")
    elems = encode_uid(uid)
    durations = np.array([w for _, w in elems], dtype=np.float64) * float(unit_us)
    levels = np.array([on for on, _ in elems], dtype=np.bool_)
    return durations, levels


def frame_edges(uid: str, unit_us: float = 100.0) -> tuple[FloatArray, BoolArray]:
    """Element boundaries (29,) in microseconds from 0 to ``55 * unit_us`` and levels (28,).

    Element ``i`` spans ``[edges[i], edges[i + 1])``.
    """
    durations, levels = frame_signal(uid, unit_us)
    return np.concatenate([[0.0], np.cumsum(durations)]), levels


def all_uids() -> list[str]:
    """The 10,000 UIDs ``"0000"`` .. ``"9999"``."""
    return [f"{i:04d}" for i in range(10000)]


@dataclass(frozen=True)
class DecodeResult:
    """A decoded frame.

    ``tau`` is the estimated unit in the input's width unit; ``bias`` is the estimated excess
    width of bars over nominal (spaces are short by the same), also in that unit. ``start`` is
    the index in the input sequence of the frame's first start bar (for a reversed
    observation, of the last element seen of the frame's start). ``confidence`` in [0, 1] is
    the smallest classification margin over the frame; ``votes`` counts agreeing windows.
    """

    uid: str
    reversed: bool
    confidence: float
    tau: float
    bias: float = 0.0
    start: int = 0
    votes: int = 1


@dataclass(frozen=True)
class BatchDecode:
    """Vectorised decode of ``B`` cyclic frames; every array is (B,).

    ``uid`` is the integer UID (0..9999) or -1 where the frame was rejected.
    """

    uid: IntArray
    reversed: BoolArray
    confidence: FloatArray
    tau: FloatArray
    bias: FloatArray
    start: IntArray

    @property
    def ok(self) -> BoolArray:
        return np.asarray(self.uid >= 0)


def _digits_from_wide(wide: BoolArray) -> IntArray:
    """Integer UID (B,) from a wide mask (B, 27) of a frame in emission order; -1 if invalid."""
    bits = 1 << np.arange(5)
    data = wide[:, 4:24]
    bars = data[:, 0::2]  # (B, 10): d1 then d3
    spaces = data[:, 1::2]  # (B, 10): d2 then d4
    d1 = _MASK_TO_DIGIT[(bars[:, :5] * bits).sum(axis=1)]
    d2 = _MASK_TO_DIGIT[(spaces[:, :5] * bits).sum(axis=1)]
    d3 = _MASK_TO_DIGIT[(bars[:, 5:] * bits).sum(axis=1)]
    d4 = _MASK_TO_DIGIT[(spaces[:, 5:] * bits).sum(axis=1)]
    valid = (d1 >= 0) & (d2 >= 0) & (d3 >= 0) & (d4 >= 0)
    value = d1 * 1000 + d2 * 100 + d3 * 10 + d4
    return np.where(valid, value, -1).astype(np.int64)


def _start_stop_ok(wide: BoolArray) -> BoolArray:
    """(B,) start N N N N and stop W N N on a wide mask (B, 27) in emission order."""
    return np.asarray(~wide[:, :4].any(axis=1) & wide[:, 24] & ~wide[:, 25] & ~wide[:, 26])


def _log_margin(
    value: FloatArray, nominal: FloatArray, lo: FloatArray | float, hi: FloatArray | float
) -> FloatArray:
    """1 at ``nominal``, falling (in log ratio) to 0 at ``lo`` and ``hi``; negative outside."""
    dev = np.log(np.maximum(value, 1e-12) / nominal)
    up = np.log(hi / nominal)
    down = np.log(nominal / np.asarray(lo))
    return np.asarray(np.where(dev >= 0, 1.0 - dev / up, 1.0 + dev / down), dtype=np.float64)


def decode_cyclic_batch(
    widths: NDArray[np.floating] | Sequence[Sequence[float]],
    levels: NDArray[np.bool_] | Sequence[Sequence[bool]],
) -> BatchDecode:
    """Decode ``B`` cyclic 28-element sequences at once.

    ``widths`` (B, 28) positive, any unit; ``levels`` (B, 28) alternating ON/OFF. Each row is a
    whole frame seen at an arbitrary phase (any rotation), forwards or reversed. Self-clocked:
    the quiet is the widest space; tau = sum / 45 over the 27 elements before it, then an
    alternating fit of tau and a bar/space bias (bars widened, spaces narrowed by the same
    amount, as a threshold or exposure bias does) over the classified elements. Rows that break
    any ITF rule get ``uid = -1``.
    """
    w = np.asarray(widths, dtype=np.float64)
    lv = np.asarray(levels, dtype=np.bool_)
    if w.ndim != 2 or w.shape[1] != FRAME_ELEMENTS or lv.shape != w.shape:
        raise ValueError("widths and levels must both be (B, 28)")
    b = w.shape[0]
    ok = np.all(np.isfinite(w), axis=1) & np.all(w > 0, axis=1)
    ok &= np.all(lv != np.roll(lv, -1, axis=1), axis=1)  # cyclic alternation
    # Quiet: the widest OFF element. Rotate every row so that it comes last.
    off_w = np.where(lv, -np.inf, w)
    q = np.argmax(off_w, axis=1)
    idx = (q[:, None] + 1 + np.arange(FRAME_ELEMENTS)[None, :]) % FRAME_ELEMENTS
    wr = np.take_along_axis(w, idx, axis=1)
    lr = np.take_along_axis(lv, idx, axis=1)
    sign = np.where(lr, 1.0, -1.0)  # bars +bias, spaces -bias

    # Fit on the 27 elements before the quiet only: the quiet is long, so any relative jitter
    # on it would dominate the fit; it is checked against the fitted tau afterwards.
    body_w = wr[:, :-1]
    body_s = sign[:, :-1]
    tau = body_w.sum(axis=1) / (FRAME_TAU - QUIET)
    tau = np.where(ok & (tau > 0), tau, 1.0)
    bias = np.zeros(b)
    for _ in range(3):
        units = np.where((body_w - body_s * bias[:, None]) / tau[:, None] > _NW_SPLIT, 3.0, 1.0)
        # Least squares w = units * tau + sign * bias (2x2 normal equations per row).
        a11 = (units * units).sum(axis=1)
        a12 = (units * body_s).sum(axis=1)
        a22 = (body_s * body_s).sum(axis=1)
        r1 = (units * body_w).sum(axis=1)
        r2 = (body_s * body_w).sum(axis=1)
        det = a11 * a22 - a12 * a12
        with np.errstate(divide="ignore", invalid="ignore"):
            new_tau = (r1 * a22 - r2 * a12) / det
            new_bias = (a11 * r2 - a12 * r1) / det
        good = np.isfinite(new_tau) & (new_tau > 0) & np.isfinite(new_bias)
        tau = np.where(good, new_tau, tau)
        bias = np.where(good, np.clip(new_bias, -_BIAS_MAX * tau, _BIAS_MAX * tau), bias)
    ratio = (wr - sign * bias[:, None]) / tau[:, None]
    body = ratio[:, :-1]
    wide = body > _NW_SPLIT
    ok &= np.all(body > _N_MIN, axis=1) & np.all(body < _W_MAX, axis=1)
    ok &= (ratio[:, -1] > _Q_MIN) & (ratio[:, -1] < _Q_MAX)
    ok &= lr[:, 0]  # the element after the quiet is a bar (always true when alternating)
    ok &= wide.sum(axis=1) == 9

    fwd = _start_stop_ok(wide)
    wide_rev = wide[:, ::-1]
    rev = _start_stop_ok(wide_rev)
    uid_f = _digits_from_wide(wide)
    uid_r = _digits_from_wide(wide_rev)
    is_rev = rev & ~fwd
    uid = np.where(fwd, uid_f, np.where(rev, uid_r, -1))
    uid = np.where(ok & (fwd ^ rev), uid, -1)

    # Confidence: smallest normalised log-margin to the decision limits over the 28 elements.
    nominal = np.where(wide, float(WIDE), float(NARROW))
    lo = np.where(wide, _NW_SPLIT, _N_MIN)
    hi = np.where(wide, _W_MAX, _NW_SPLIT)
    margin = _log_margin(body, nominal, lo, hi).min(axis=1)
    q_margin = _log_margin(ratio[:, -1], np.full(b, float(QUIET)), _Q_MIN, _Q_MAX)
    conf = np.clip(np.minimum(margin, q_margin), 0.0, 1.0)
    conf = np.where(uid >= 0, conf, 0.0)
    # Index (in the input) of the first start bar: forward it follows the quiet; reversed it is
    # the element just before the quiet.
    start = np.where(is_rev, (q - 1) % FRAME_ELEMENTS, (q + 1) % FRAME_ELEMENTS)
    return BatchDecode(
        uid=uid.astype(np.int64),
        reversed=np.asarray(is_rev & (uid >= 0)),
        confidence=conf.astype(np.float64),
        tau=tau,
        bias=bias,
        start=start.astype(np.int64),
    )


def merge_runs(
    widths: Sequence[float] | FloatArray, levels: Sequence[bool] | BoolArray, *, cyclic: bool
) -> tuple[FloatArray, BoolArray]:
    """Merge neighbouring runs of equal level (and, if ``cyclic``, the last into the first).

    Returns widths (M,) and levels (M,) that alternate.
    """
    w = np.asarray(widths, dtype=np.float64).ravel()
    lv = np.asarray(levels, dtype=np.bool_).ravel()
    if w.shape != lv.shape:
        raise ValueError("widths and levels must have the same length")
    if w.size == 0:
        return w, lv
    out_w: list[float] = [float(w[0])]
    out_l: list[bool] = [bool(lv[0])]
    for wi, li in zip(w[1:], lv[1:], strict=True):
        if bool(li) == out_l[-1]:
            out_w[-1] += float(wi)
        else:
            out_w.append(float(wi))
            out_l.append(bool(li))
    if cyclic and len(out_w) > 1 and out_l[0] == out_l[-1]:
        out_w[0] += out_w.pop()
        out_l.pop()
    return np.array(out_w), np.array(out_l, dtype=np.bool_)


def decode_elements(
    widths: Sequence[float] | FloatArray,
    levels: Sequence[bool] | BoolArray,
    *,
    min_confidence: float = 0.0,
) -> DecodeResult | None:
    """Decode one *cyclic* run-length sequence (a whole frame at any phase, either direction).

    ``widths`` (n,) in any unit and ``levels`` (n,) ON/OFF. Neighbouring runs of equal level
    are merged (also across the wrap, e.g. an element split by the phase), after which exactly
    28 alternating elements must remain. Returns ``None`` for anything that breaks ITF rules.
    """
    w, lv = merge_runs(widths, levels, cyclic=True)
    if w.size != FRAME_ELEMENTS:
        return None
    res = decode_cyclic_batch(w[None, :], lv[None, :])
    if res.uid[0] < 0 or res.confidence[0] < min_confidence:
        return None
    return DecodeResult(
        uid=f"{int(res.uid[0]):04d}",
        reversed=bool(res.reversed[0]),
        confidence=float(res.confidence[0]),
        tau=float(res.tau[0]),
        bias=float(res.bias[0]),
        start=int(res.start[0]),
    )


def decode_linear(
    widths: Sequence[float] | FloatArray,
    levels: Sequence[bool] | BoolArray,
    *,
    min_confidence: float = 0.05,
    min_agreement: float = 0.75,
    drop_ends: bool = True,
) -> DecodeResult | None:
    """Decode a *linear* run sequence (one lamp image: whole frames plus partial ones).

    ``widths`` (n,) and ``levels`` (n,) in observation order. With ``drop_ends`` the first and
    last runs are treated as truncated and never used. Every window of 28 consecutive complete
    runs is one whole frame at some phase; each is decoded (vectorised) and the valid ones
    vote. The winner needs at least ``min_agreement`` of the valid votes, and every window must
    agree on the direction; its confidence is the median window confidence scaled by the
    agreement. ``votes`` in the result is the number of agreeing windows; ``start`` indexes
    the input sequence. Returns ``None`` if no window decodes or the votes disagree.
    """
    w, lv = merge_runs(widths, levels, cyclic=False)
    offset = 0
    if drop_ends:
        w, lv = w[1:-1], lv[1:-1]
        offset = 1
    n = w.size
    if n < FRAME_ELEMENTS:
        return None
    win = np.lib.stride_tricks.sliding_window_view(w, FRAME_ELEMENTS)
    lwin = np.lib.stride_tricks.sliding_window_view(lv, FRAME_ELEMENTS)
    res = decode_cyclic_batch(win, lwin)
    good = res.ok & (res.confidence >= min_confidence)
    if not np.any(good):
        return None
    votes = Counter(int(u) for u in res.uid[good])
    best, count = votes.most_common(1)[0]
    total = int(good.sum())
    agreement = count / total
    if agreement < min_agreement:
        return None
    sel = good & (res.uid == best)
    dirs = set(bool(r) for r in res.reversed[sel])
    if len(dirs) != 1:
        return None
    first = int(np.flatnonzero(sel)[0])
    return DecodeResult(
        uid=f"{best:04d}",
        reversed=dirs.pop(),
        confidence=float(np.median(res.confidence[sel]) * agreement),
        tau=float(np.median(res.tau[sel])),
        bias=float(np.median(res.bias[sel])),
        start=offset + first + int(res.start[first]),
        votes=count,
    )
