"""What every lamp decoder shares: its inputs and result, the protocol, the stripe profiles.

A decoder (:class:`Decoder`) reads one :class:`~app.positioning.decoding.roi.LampRegion` of an
image, knowing what :class:`DecodeContext` tells it (row time, the registry's UIDs and units,
FDMA candidates), and returns a :class:`LampDecode` or None. The classical decoders
(:mod:`app.positioning.decoding.classical`), the registry-constrained matched filter
(:mod:`~app.positioning.decoding.registry`) and the learned one
(:mod:`~app.positioning.decoding.cnn`) all start from a 1-D profile across the stripes:
:func:`stripe_profile`, for every sensor line crossing the disc, the mean grey level over the
central ``chord_fraction`` of the disc's chord on that line (only pixels inside the fitted disc
outline).

:func:`fdma_profile` is the log profile for frequency estimation (past the bright core);
:func:`runs_from_profile` cuts a profile into sub-line run lengths at a threshold.

Conventions:

- Images ``(H, W)`` indexed ``[row, col]`` = ``[v, u]``; pixel ``(u, v)`` with the origin at
  the centre of the top-left pixel.
- A *line* is a sensor line: an image row when ``region.stripes_along == "rows"``, an image
  column for ``"cols"``. Profiles are indexed by line in increasing image coordinate (v, or u);
  a code read against that order is reported ``reversed``.
- Timing in microseconds (``row_time_us`` = time between successive sensor lines of *this*
  image, so a 2x downscaled image has twice the sensor's row time); frequencies in Hz; widths
  and periods in lines.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from app.positioning.decoding.roi import LampRegion

FloatArray = NDArray[np.float64]
ImageArray = NDArray[Any]


@dataclass(frozen=True)
class DecodeContext:
    """What a decoder may know besides the image.

    ``row_time_us`` of this image (needed for FDMA and to report ``unit_us``);
    ``frequencies_hz`` the FDMA candidates; ``uids`` the registry's UIDs (None = any);
    ``unit_us_range`` allowed ITF unit (spec: 10..1000 us); ``unit_us`` the registry's unit per
    UID (missing: 100 us); ``exposure_us`` the line exposure if known.
    """

    row_time_us: float | None = None
    frequencies_hz: tuple[float, ...] = ()
    uids: frozenset[str] | None = None
    unit_us_range: tuple[float, float] = (10.0, 1000.0)
    unit_us: Mapping[str, float] | None = None
    exposure_us: float | None = None


@dataclass(frozen=True)
class LampDecode:
    """A decoded lamp: ``uid`` (ITF) or ``frequency_hz`` (FDMA, the matched candidate, with the
    measured value in ``measured_frequency_hz``). ``tau_lines`` is the narrow element (ITF) or
    the stripe period (FDMA) in lines."""

    kind: Literal["itf", "fdma"]
    uid: str | None
    frequency_hz: float | None
    confidence: float
    decoder: str
    reversed: bool = False
    tau_lines: float | None = None
    unit_us: float | None = None
    measured_frequency_hz: float | None = None
    votes: int = 1
    ambiguous: bool = False  # read from less than a code frame: unique only within the registry
    # a partial view's evidence for the lamp tracker to combine with its other views
    # (:class:`app.positioning.decoding.partial.PartialView`; RegistryDecoder.partial_evidence)
    evidence: Any = field(default=None, compare=False, repr=False)


def itf_decode(
    decoder: str,
    uid: str,
    confidence: float,
    reversed_: bool,
    tau_lines: float,
    votes: int,
    context: DecodeContext,
) -> LampDecode | None:
    """An ITF read as a :class:`LampDecode`, or None when the context rules it out: a UID
    outside the registry, or a unit (``tau_lines * row_time_us``) outside the lamps' range."""
    if context.uids is not None and uid not in context.uids:
        return None
    unit_us = None
    if context.row_time_us is not None:
        unit_us = tau_lines * context.row_time_us
        lo, hi = context.unit_us_range
        if not lo * 0.8 <= unit_us <= hi * 1.25:
            return None
    return LampDecode(
        kind="itf",
        uid=uid,
        frequency_hz=None,
        confidence=confidence,
        decoder=decoder,
        reversed=reversed_,
        tau_lines=tau_lines,
        unit_us=unit_us,
        votes=votes,
    )


class Decoder(Protocol):
    """A lamp decoder; ``cost`` orders a chain (cheapest first)."""

    name: str
    cost: float

    def decode(
        self, image: ImageArray, region: LampRegion, context: DecodeContext
    ) -> LampDecode | None: ...


@dataclass(frozen=True)
class StripeProfile:
    """``values`` (n,) mean grey level per line; ``lines`` (n,) the line coordinate (v for row
    stripes, u for column stripes); ``widths`` (n,) chord pixels averaged per line."""

    lines: FloatArray
    values: FloatArray
    widths: FloatArray


def ellipse_chords(
    ell: tuple[float, float, float, float, float], rows: FloatArray
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Vectorised :func:`app.positioning.decoding.roi.ellipse_chord` on image rows ``rows`` (n,):
    chord ends ``lo`` (n,), ``hi`` (n,) in u and a mask (n,) of rows the ellipse crosses.
    (The same operations in the same order as the scalar version, in place where a
    temporary array would be made: a call costs about twice the arithmetic otherwise.)"""
    cu, cv, a, b, th = ell
    d = rows - cv
    c, s = float(np.cos(th)), float(np.sin(th))
    qa = c * c / (a * a) + s * s / (b * b)
    qb = 2.0 * d
    qb *= c
    qb *= s
    qb *= 1.0 / (a * a) - 1.0 / (b * b)
    qc = d * d
    qc *= s * s / (a * a) + c * c / (b * b)
    qc -= 1.0
    qc *= 4.0 * qa
    disc = qb * qb
    disc -= qc
    ok = disc >= 0
    r = np.sqrt(np.where(ok, disc, 0.0))
    lo = np.negative(qb, out=qb)  # -qb, then the two ends from it
    hi = lo + r
    lo -= r
    lo /= 2 * qa
    lo += cu
    hi /= 2 * qa
    hi += cu
    return lo, hi, ok


INT32_SUM_LIMIT = 2**31  # sums of uint8 blocks below this fit an int32 integral image


def row_means(
    img: NDArray[Any], rows: NDArray[np.intp], c0: NDArray[np.intp], c1: NDArray[np.intp]
) -> FloatArray:
    """Mean of ``img[r, c0:c1 + 1]`` for each row ``r`` of ``rows`` (increasing), vectorised
    with the integral image of the block they span."""
    if rows.size == 0:
        return np.zeros(0)
    lo, hi = int(c0.min()), int(c1.max()) + 1
    first, last = int(rows[0]), int(rows[-1]) + 1
    ri = rows - first
    a, b = c0 - lo, c1 + 1 - lo
    if img.dtype == np.uint8:
        # Integer sums (exact; float64 only when int32 could overflow): converting the whole
        # integral to float costs three times the integral itself. A transposed view (column
        # stripes) is integrated in the image's own layout, with the roles of its axes
        # swapped, instead of being copied.
        transposed = img.strides[0] < img.strides[1]
        block = img.T[lo:hi, first:last] if transposed else img[first:last, lo:hi]
        depth = cv2.CV_32S if block.size * 255 < INT32_SUM_LIMIT else cv2.CV_64F
        integ = np.asarray(cv2.integral(block, sdepth=depth))
        # The corners of each line's span through flat indices (a 1-D gather costs a fraction
        # of a 2-D one): ``a0`` / ``b0`` before the line, ``a1`` / ``b1`` after it.
        flat = integ.reshape(-1)
        step = integ.shape[1]
        if transposed:  # integ[column, line]
            a0, b0 = a * step + ri, b * step + ri
            a1, b1 = a0 + 1, b0 + 1
        else:  # integ[line, column]
            line0 = ri * step
            a0, b0 = line0 + a, line0 + b
            a1, b1 = a0 + step, b0 + step
        tot = (flat[b1] - flat[b0]) - (flat[a1] - flat[a0])
        return np.asarray(tot / (c1 - c0 + 1), dtype=np.float64)
    block = np.ascontiguousarray(img[first:last, lo:hi])
    integ = np.zeros((block.shape[0] + 1, block.shape[1] + 1))
    integ[1:, 1:] = np.cumsum(np.cumsum(block.astype(np.float64), axis=0), axis=1)
    tot = (integ[ri + 1, b] - integ[ri, b]) - (integ[ri + 1, a] - integ[ri, a])
    return np.asarray(tot / (c1 - c0 + 1), dtype=np.float64)


def stripe_profile(
    image: ImageArray, region: LampRegion, *, chord_fraction: float = 0.6, margin: float = 0.92
) -> StripeProfile:
    """Profile across the stripes of ``region`` (see module doc).

    Lines are those whose disc chord, shrunk to ``margin`` of the radius, is non-empty; on each
    the central ``chord_fraction`` of the chord is averaged. Without an ellipse the bbox is
    used.
    """
    img = np.asarray(image)
    if img.ndim == 3:
        img = np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
    if region.stripes_along == "cols":
        img = img.T
    n_lines, n_cols = img.shape
    x, y, w, h = region.bbox
    if region.stripes_along == "cols":
        x, y, w, h = y, x, h, w
    if region.ellipse is not None:
        cu, cv, a, b, th = region.ellipse
        ell = (cu, cv, a * margin, b * margin, th)
        if region.stripes_along == "cols":
            # in the transposed frame u and v swap: mirror the ellipse across the diagonal
            ell = (cv, cu, a * margin, b * margin, np.pi / 2.0 - th)
        ext = float(max(a, b))
        lo_line = max(math.floor(ell[1] - ext), 0)
        hi_line = min(math.ceil(ell[1] + ext), n_lines - 1)
        rows = np.arange(lo_line, hi_line + 1, dtype=np.intp)
        rows, c0i, c1i = _chord_columns(ell, rows, chord_fraction, n_cols)
    else:
        mid_b, half_b = x + 0.5 * (w - 1), 0.5 * w * chord_fraction
        c0s = max(int(np.ceil(mid_b - half_b)), 0)
        c1s = min(int(np.floor(mid_b + half_b)), n_cols - 1)
        rows = np.arange(max(y, 0), min(y + h, n_lines), dtype=np.intp)
        if c1s < c0s:
            rows = rows[:0]
        c0i = np.full(rows.size, c0s, dtype=np.intp)
        c1i = np.full(rows.size, c1s, dtype=np.intp)
    vals = row_means(img, rows, c0i, c1i)
    return StripeProfile(rows.astype(np.float64), vals, (c1i - c0i + 1).astype(np.float64))


def _chord_columns(
    ell: tuple[float, float, float, float, float],
    rows: NDArray[np.intp],
    chord_fraction: float,
    n_cols: int,
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp]]:
    """The lines of ``rows`` (n,) that the central ``chord_fraction`` of the chord of ``ell``
    crosses, and its first and last column on each (clipped to ``n_cols``), (m,) each."""
    lo, hi, ok = ellipse_chords(ell, rows.astype(np.float64))
    mid = lo + hi
    mid *= 0.5
    half = np.subtract(hi, lo, out=hi)
    half *= 0.5
    half *= chord_fraction
    c0 = np.subtract(mid, half, out=lo)
    np.ceil(c0, out=c0)
    np.maximum(c0, 0, out=c0)
    c1 = np.add(mid, half, out=mid)
    np.floor(c1, out=c1)
    np.minimum(c1, n_cols - 1, out=c1)
    ok &= c1 >= c0
    return rows[ok], c0[ok].astype(np.intp), c1[ok].astype(np.intp)


def fdma_profile(
    image: ImageArray, region: LampRegion, *, extend: float = 1.5, chord_fraction: float = 0.6
) -> FloatArray:
    """Log profile (n,) across the stripes for frequency estimation.

    Real lamps are much brighter in the core than at the rim, and the thresholded region covers
    the core only, while the stripes continue into the dim halo. So the profile spans
    ``extend`` x the region's half-size on either side of its centre across the stripes,
    averages the central ``chord_fraction`` of the region's width along them, and takes
    ``log1p`` of the mean to flatten the brightness envelope.
    """
    img = np.asarray(image)
    u, v = region.center
    x, y, w, h = region.bbox
    if region.stripes_along == "cols":
        img = img.T
        u, v, x, y, w, h = v, u, y, x, h, w
    half = 0.5 * max(w, h)
    l0 = max(int(np.floor(v - extend * half)), 0)
    l1 = min(int(np.ceil(v + extend * half)) + 1, img.shape[0])
    c0 = max(int(np.floor(u - 0.5 * chord_fraction * w)), 0)
    c1 = min(int(np.ceil(u + 0.5 * chord_fraction * w)) + 1, img.shape[1])
    if l1 <= l0 or c1 <= c0:
        return np.zeros(0)
    return np.asarray(np.log1p(img[l0:l1, c0:c1].astype(np.float64).mean(axis=1)))


def running(values: FloatArray, window: int, mode: str) -> FloatArray:
    """Running max / min / mean over ``window`` samples (odd: rounded up; edges padded with
    the end values for max / min, by reflection for the mean)."""
    window = max(int(window) | 1, 1)
    if window == 1 or values.size == 0:
        return values.copy()
    if mode in ("max", "min"):
        return _running_extreme(values, window, np.maximum if mode == "max" else np.minimum)
    pad = window // 2
    if pad < values.size:  # np.pad's general machinery costs more than the mean itself
        padded = np.concatenate([values[pad:0:-1], values, values[-2 : -pad - 2 : -1]])
    else:
        padded = np.pad(values, pad, mode="reflect")
    n = values.size
    if window < 8:
        # numpy sums fewer than 8 values left to right: the same sums from shifted slices,
        # without a reduction call per output sample.
        total = padded[:n].copy()
        for k in range(1, window):
            total += padded[k : k + n]
        return np.asarray(total / window, dtype=np.float64)
    view = np.lib.stride_tricks.sliding_window_view(padded, window)
    return np.asarray(view.mean(axis=1), dtype=np.float64)


def _running_extreme(values: FloatArray, window: int, op: np.ufunc) -> FloatArray:
    """Running max (``op`` ``np.maximum``) or min (``np.minimum``) over an odd ``window``,
    edges padded with the end values, by van Herk / Gil-Werman: prefix and suffix extremes
    within blocks of ``window`` samples, O(n) whatever the window (a sliding-window reduction
    is O(n window): the 12-tau envelope of a blurred lamp spans hundreds of lines)."""
    n = values.size
    pad = window // 2
    x = np.empty(-(-(n + 2 * pad) // window) * window)
    x[:pad] = values[0]
    x[pad : pad + n] = values
    x[pad + n :] = values[-1]
    blocks = x.reshape(-1, window)
    prefix = op.accumulate(blocks, axis=1).ravel()
    suffix = op.accumulate(blocks[:, ::-1], axis=1)[:, ::-1].ravel()
    return np.asarray(op(suffix[:n], prefix[window - 1 : window - 1 + n]), dtype=np.float64)


def percentile_pair(values: FloatArray, q_lo: float, q_hi: float) -> tuple[float, float]:
    """``np.percentile(values, [q_lo, q_hi])`` (numpy's default "linear" method, same
    rounding) of a (n,) array, n >= 1, from one partition: the generic function costs ~25
    microseconds, several times the partition. (NaN in the values: numpy's answer.)"""
    n = values.size
    picks: list[tuple[int, int, float]] = []
    for q in (q_lo, q_hi):
        virtual = (n - 1) * (q / 100)
        below = math.floor(virtual)
        picks.append((min(below, n - 1), min(below + 1, n - 1), virtual - below))
    kth = sorted({i for a, b, _ in picks for i in (a, b)} | {n - 1})
    part = np.partition(values, kth).tolist()
    if math.isnan(part[-1]):  # the maximum: NaN if any (partition sorts NaN last)
        lo, hi = np.percentile(values, [q_lo, q_hi])
        return float(lo), float(hi)
    out = []
    for a_i, b_i, gamma in picks:
        a, b = part[a_i], part[b_i]
        diff = b - a
        out.append(b - diff * (1 - gamma) if gamma >= 0.5 else a + diff * gamma)
    return out[0], out[1]


def runs_from_profile(
    values: FloatArray, threshold: FloatArray | float
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Run widths (m,) in lines (sub-line, from linear interpolation of the threshold
    crossings) and levels (m,) (True = above threshold) of a profile (n,). The first and last
    runs end at the profile's ends (-0.5 and n - 0.5)."""
    s = np.asarray(values, dtype=np.float64) - np.asarray(threshold, dtype=np.float64)
    if s.size == 0:
        return np.zeros(0), np.zeros(0, dtype=np.bool_)
    s = np.where(s == 0, 1e-9, s)
    pos = s > 0
    idx = np.flatnonzero(pos[1:] != pos[:-1])
    cross = idx + s[idx] / (s[idx] - s[idx + 1])
    bounds = np.concatenate([[-0.5], cross, [s.size - 0.5]])
    widths = np.diff(bounds)
    levels = np.empty(widths.size, dtype=np.bool_)
    levels[0] = bool(pos[0])
    levels[1:] = ~levels[0]
    levels[2::2] = levels[0]
    return widths, levels
