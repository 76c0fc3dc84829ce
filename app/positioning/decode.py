"""Classical (non-learned) lamp decoders: ITF codes and FDMA frequencies from stripes.

Pipeline for one :class:`~app.positioning.roi.LampRegion`:

1. :func:`stripe_profile`: for every sensor line crossing the disc, the mean grey level over the
   central ``chord_fraction`` of the disc's chord on that line (only pixels inside the fitted
   disc outline), giving a 1-D profile across the stripes.
2. ITF (:class:`ITFDecoder`), self-clocked, two passes: (a) a global mid-level threshold gives
   runs whose median is a narrow element; (b) with that scale, the disc's brightness envelope
   (running max / min over 12 narrow elements, longer than the 10-tau quiet) normalises the
   profile and the mid-envelope threshold gives sub-line run lengths. Runs go to
   :func:`app.positioning.itf.decode_linear` (every whole frame in view votes). Both passes
   must agree if both decode.
3. FDMA (:class:`FDMADecoder`): a log profile reaching past the bright core
   (:func:`fdma_profile`), detrended by a one-period moving average, is
   Fourier-analysed (Hann window, zero padding, parabolic peak); with ``row_time_us`` known the
   stripe period gives the frequency, matched to the candidate frequencies. A square-wave check
   (even run lengths) keeps ITF lamps out.

Decoders follow the :class:`Decoder` protocol and are tried in order of cost by
:func:`decode_region`; a learned decoder or a registry-constrained one fits in the same list.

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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from app.positioning.itf import DecodeResult, decode_linear, fast_median
from app.positioning.roi import LampRegion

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


def _chords(
    ell: tuple[float, float, float, float, float], rows: FloatArray
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Vectorised :func:`app.positioning.roi.ellipse_chord` on image rows ``rows`` (n,):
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


_INT32_SUM_LIMIT = 2**31  # sums of uint8 blocks below this fit an int32 integral image


def _row_means(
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
        depth = cv2.CV_32S if block.size * 255 < _INT32_SUM_LIMIT else cv2.CV_64F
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
    vals = _row_means(img, rows, c0i, c1i)
    return StripeProfile(rows.astype(np.float64), vals, (c1i - c0i + 1).astype(np.float64))


def _chord_columns(
    ell: tuple[float, float, float, float, float],
    rows: NDArray[np.intp],
    chord_fraction: float,
    n_cols: int,
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp]]:
    """The lines of ``rows`` (n,) that the central ``chord_fraction`` of the chord of ``ell``
    crosses, and its first and last column on each (clipped to ``n_cols``), (m,) each."""
    lo, hi, ok = _chords(ell, rows.astype(np.float64))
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


def _running(values: FloatArray, window: int, mode: str) -> FloatArray:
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


def _percentile_pair(values: FloatArray, q_lo: float, q_hi: float) -> tuple[float, float]:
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


@dataclass
class ITFDecoder:
    """Self-clocked classical ITF decoder (two binarisation passes, frames voted)."""

    name: str = "itf-classical"
    cost: float = 1.0
    chord_fraction: float = 0.6
    min_confidence: float = 0.1

    def decode_profile(self, values: FloatArray) -> DecodeResult | None:
        """Decode a stripe profile (n,) in line order."""
        p = np.asarray(values, dtype=np.float64)
        if p.size < 30:
            return None
        lo, hi = _percentile_pair(p, 5.0, 95.0)
        if hi - lo < 8.0:
            return None
        results: list[DecodeResult] = []
        w1, l1 = runs_from_profile(p, 0.5 * (lo + hi))
        r1 = decode_linear(w1, l1, min_confidence=self.min_confidence)
        if r1 is not None:
            results.append(r1)
        inner = w1[1:-1]
        if inner.size >= 5:
            tau = fast_median(inner)
            win = int(round(12 * tau))
            up = _running(_running(p, win, "max"), max(int(tau), 1), "mean")
            down = _running(_running(p, max(int(4 * tau), 3), "min"), max(int(tau), 1), "mean")
            w2, l2 = runs_from_profile(p, 0.5 * (up + down))
            r2 = decode_linear(w2, l2, min_confidence=self.min_confidence)
            if r2 is not None:
                results.append(r2)
        if not results:
            return None
        if len({r.uid for r in results}) > 1 or len({r.reversed for r in results}) > 1:
            return None  # the passes disagree: never guess
        return max(results, key=lambda r: r.confidence)

    def decode(
        self, image: ImageArray, region: LampRegion, context: DecodeContext
    ) -> LampDecode | None:
        prof = stripe_profile(image, region, chord_fraction=self.chord_fraction)
        res = self.decode_profile(prof.values)
        if res is None:
            return None
        return itf_decode(
            self.name, res.uid, res.confidence, res.reversed, res.tau, res.votes, context
        )


@dataclass(frozen=True)
class FrequencyEstimate:
    """Stripe period (lines), its frequency (Hz, if the row time is known), the share of the
    profile's AC power in the peak (0..1), and the coefficient of variation of the cycle
    lengths (pairs of neighbouring runs; a square wave has even cycles)."""

    period_lines: float
    frequency_hz: float | None
    peak_share: float
    run_cv: float


def estimate_stripe_period(
    values: FloatArray,
    *,
    min_period: float = 3.0,
    max_period: float | None = None,
    row_time_us: float | None = None,
) -> FrequencyEstimate | None:
    """Dominant stripe period of a profile (n,) within ``[min_period, max_period]`` lines."""
    p = np.asarray(values, dtype=np.float64)
    n = p.size
    if n < 8:
        return None
    max_p = float(max_period) if max_period is not None else n / 2.0
    max_p = min(max_p, float(n))
    trend = _running(p, int(round(max_p)), "mean")
    x = (p - trend) * np.hanning(n)
    nfft = 1 << int(np.ceil(np.log2(max(n * 16, 1024))))
    spec = np.abs(np.fft.rfft(x, nfft)) ** 2
    freqs = np.fft.rfftfreq(nfft)
    band = (freqs >= 1.0 / max_p) & (freqs <= 1.0 / min_period)
    if not np.any(band):
        return None
    idx_band = np.flatnonzero(band)
    k = int(idx_band[np.argmax(spec[band])])
    if 0 < k < spec.size - 1:
        a, b, c = np.log(spec[k - 1 : k + 2] + 1e-12)
        den = a - 2 * b + c
        shift = 0.5 * (a - c) / den if den < 0 else 0.0
    else:
        shift = 0.0
    f = (k + float(np.clip(shift, -0.5, 0.5))) / nfft
    period = 1.0 / f
    # Share of the AC power within +-1.5 natural bins of the peak.
    nat = nfft / n
    near = np.abs(np.arange(spec.size) - k) <= 1.5 * nat
    total = float(spec[1:].sum())
    share = float(spec[near].sum() / total) if total > 0 else 0.0
    widths, _ = runs_from_profile(p, trend)
    inner = widths[1:-1]
    # Cycle lengths (ON + OFF neighbours): even for a square wave even when blooming widens
    # the bright stripes; very uneven for an ITF code (2..13 tau).
    cycles = inner[:-1] + inner[1:]
    cv = float(cycles.std() / cycles.mean()) if cycles.size >= 2 else 1.0
    freq_hz = 1e6 / (period * row_time_us) if row_time_us else None
    return FrequencyEstimate(period, freq_hz, share, cv)


@dataclass
class FDMADecoder:
    """Stripe-frequency decoder for FDMA lamps (square waves, 50 % duty)."""

    name: str = "fdma-fft"
    cost: float = 0.5
    chord_fraction: float = 0.6
    extend: float = 1.5
    rel_tolerance: float = 0.06
    min_peak_share: float = 0.25
    max_run_cv: float = 0.3
    min_periods: float = 1.5

    def decode(
        self, image: ImageArray, region: LampRegion, context: DecodeContext
    ) -> LampDecode | None:
        rt = context.row_time_us
        if rt is None or not context.frequencies_hz:
            return None
        cands = np.asarray(sorted(context.frequencies_hz), dtype=np.float64)
        periods = 1e6 / (cands * rt)
        # Two views: past the core into the halo (real lamps), and inside the fitted disc
        # (sharp-edged lamps, whose rim would dominate the first). The first that passes wins.
        inside = np.log1p(stripe_profile(image, region, chord_fraction=self.chord_fraction).values)
        for values in (
            fdma_profile(image, region, extend=self.extend, chord_fraction=self.chord_fraction),
            np.asarray(inside, dtype=np.float64),
        ):
            res = self._match(values, cands, periods, rt)
            if res is not None:
                return res
        return None

    def _match(
        self, values: FloatArray, cands: FloatArray, periods: FloatArray, rt: float
    ) -> LampDecode | None:
        n = values.size
        max_p = min(float(periods.max()) * 1.3, n / self.min_periods)
        min_p = max(float(periods.min()) / 1.3, 2.0)
        if max_p <= min_p:
            return None
        est = estimate_stripe_period(values, min_period=min_p, max_period=max_p, row_time_us=rt)
        if est is None or est.frequency_hz is None:
            return None
        if est.peak_share < self.min_peak_share or est.run_cv > self.max_run_cv:
            return None
        rel = np.abs(np.log(cands / est.frequency_hz))
        best = int(np.argmin(rel))
        err = float(np.exp(rel[best]) - 1.0)
        if err > self.rel_tolerance:
            return None
        # Separation from the runner-up candidate also counts.
        second = float(np.exp(np.sort(rel)[1]) - 1.0) if cands.size > 1 else 1.0
        conf = float(
            np.clip(1.0 - err / self.rel_tolerance, 0.0, 1.0)
            * min(1.0, est.peak_share / 0.5)
            * min(1.0, (second - err) / max(second, 1e-9) * 2.0)
        )
        return LampDecode(
            kind="fdma",
            uid=None,
            frequency_hz=float(cands[best]),
            confidence=conf,
            decoder=self.name,
            tau_lines=est.period_lines,
            measured_frequency_hz=est.frequency_hz,
        )


def default_decoders() -> list[Decoder]:
    """The classical chain, cheapest first."""
    return sorted([FDMADecoder(), ITFDecoder()], key=lambda d: d.cost)


@dataclass
class DecoderChain:
    """Try ``decoders`` in order of cost; the first result with ``confidence >= min_confidence``
    wins."""

    decoders: list[Decoder] = field(default_factory=default_decoders)
    min_confidence: float = 0.0

    def decode(
        self, image: ImageArray, region: LampRegion, context: DecodeContext
    ) -> LampDecode | None:
        for dec in sorted(self.decoders, key=lambda d: d.cost):
            res = dec.decode(image, region, context)
            if res is not None and res.confidence >= self.min_confidence:
                return res
        return None


def decode_region(
    image: ImageArray,
    region: LampRegion,
    context: DecodeContext | None = None,
    decoders: Sequence[Decoder] | None = None,
) -> LampDecode | None:
    """Decode one region with ``decoders`` (default: the classical chain)."""
    chain = DecoderChain(list(decoders) if decoders is not None else default_decoders())
    return chain.decode(image, region, context or DecodeContext())


def decode_regions(
    image: ImageArray,
    regions: Sequence[LampRegion],
    context: DecodeContext | None = None,
    decoders: Sequence[Decoder] | None = None,
    *,
    skip_flagged: bool = True,
) -> list[LampDecode | None]:
    """Decode each region (``None`` where it fails). With ``skip_flagged`` regions cut by the
    border or too small are not tried (paper A: failed decodes there cost time)."""
    ctx = context or DecodeContext()
    chain = DecoderChain(list(decoders) if decoders is not None else default_decoders())
    out: list[LampDecode | None] = []
    for reg in regions:
        if skip_flagged and (reg.cut_by_border or reg.too_small):
            out.append(None)
            continue
        out.append(chain.decode(image, reg, ctx))
    return out


# --------------------------------------------------------------------------------------------
# Whole image in, lamps out: the entry point of the server and the CLI


@dataclass(frozen=True)
class RegistryLamp:
    """What decoding may know of a registered lamp: its ITF ``uid`` or FDMA ``frequency_hz``
    and its ITF unit ``unit_us`` (tau, microseconds)."""

    uid: str | None
    frequency_hz: float | None = None
    unit_us: float = 100.0


@dataclass(frozen=True)
class DecodedLamp:
    """One lamp found in an image.

    ``uid`` / ``frequency_hz`` the identity (both None when no decoder succeeded);
    ``center`` ``(u, v)`` the sub-pixel disc centre; ``bbox`` ``(x, y, w, h)``; ``confidence``
    in [0, 1]; ``method`` the decoder that won, or why there is no identity
    (``"undecoded"``, ``"too-small"``); ``reversed`` whether the code was read backwards
    (None for FDMA / undecoded); ``cut_by_border`` the lamp is cut by the image border;
    ``center_reliable`` its centre is good enough to position from (inside the image, or cut
    with most of its fitted disc inside: :func:`app.positioning.roi.centre_reliable`).
    """

    uid: str | None
    frequency_hz: float | None
    center: tuple[float, float]
    bbox: tuple[int, int, int, int]
    confidence: float
    method: str
    reversed: bool | None
    cut_by_border: bool
    center_reliable: bool = True


@dataclass(frozen=True)
class FrameDecode:
    """All lamps of one image; ``elapsed_ms`` the whole call, ``roi_ms`` its detection part."""

    lamps: list[DecodedLamp]
    elapsed_ms: float
    roi_ms: float


def _cnn_decoder() -> Decoder | None:
    """The learned decoder, if its module and model file are installed."""
    try:
        from app.positioning.cnn_decoder import CnnDecoder  # type: ignore[import-not-found,unused-ignore]
    except ImportError:
        return None
    try:
        if not CnnDecoder.available():
            return None
        dec: Decoder = CnnDecoder()
    except Exception:  # noqa: BLE001 - a broken optional model must not break decoding
        return None
    return dec


def image_decoders(*, registry: bool, thorough: bool = False) -> list[Decoder]:
    """The default chain of :func:`decode_image`, in the order tried: classical ITF, then with
    a registry the registry-constrained decoder (stronger under blur and ~1 ms), then the CNN
    (if installed; blind, or a UID of the registry) with every proposal confirmed by the
    matched filter (:mod:`app.positioning.verified_decoder`: the shipped network, then the
    heavy-blur one; 2-15 ms a lamp, reached only when the decoders before it fail), then FDMA.
    The CNN never decides alone: at its own threshold it still misreads about 1 heavy-blur
    crop in 50. With ``thorough`` and no registry, the blind matched filter over all 10,000
    UIDs (``RegistryDecoder(blind_all=True)``, ~200 ms a lamp: for offline tools, not for the
    service) comes last."""
    from app.positioning.registry_decoder import RegistryDecoder

    chain: list[Decoder] = [ITFDecoder()]
    if registry:
        chain.append(RegistryDecoder())
    if _cnn_decoder() is not None:
        from app.positioning.verified_decoder import verified_decoders

        chain.extend(verified_decoders())
    chain.append(FDMADecoder())
    if thorough and not registry:
        chain.append(RegistryDecoder(blind_all=True))
    return chain


def decode_image(
    image: ImageArray,
    *,
    row_time_us: float | None,
    registry: Sequence[RegistryLamp] | None = None,
    allow_registry: bool = True,
    decoders: Sequence[Decoder] | None = None,
    max_lamps: int = 64,
    exposure_us: float | None = None,
    thorough: bool = False,
) -> FrameDecode:
    """Detect and decode every lamp of ``image`` (H, W) uint8 grey or (H, W, 3) BGR.
    ``thorough``: see :func:`image_decoders`.

    ``row_time_us``: time between successive sensor lines of *this* image (None if unknown:
    ITF codes still decode, being self-clocked, but FDMA lamps cannot be identified and are
    reported undecoded). ``registry``: the candidate lamps; used (registry-constrained ITF
    decoding, FDMA frequency matching, and a classical result outside the registry rejected)
    only with ``allow_registry``; otherwise decoding is blind. ``decoders``: tried in the
    given order, first success wins (default :func:`image_decoders`). Stripes may run along
    rows or columns. At most ``max_lamps`` regions (the largest) are decoded; lamps too small
    to hold stripes are reported with ``method="too-small"``.
    """
    import time

    t0 = time.perf_counter()
    from app.positioning.roi import centre_reliable, detect_regions

    img = np.asarray(image)
    if img.ndim == 3:
        code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        img = np.asarray(cv2.cvtColor(img, code))
    if img.ndim != 2:
        raise ValueError("image must be (H, W) or (H, W, 3)")
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    regions = detect_regions(img)
    t_roi = time.perf_counter()
    use_reg = registry is not None and allow_registry
    ctx = DecodeContext(row_time_us=row_time_us, exposure_us=exposure_us)
    if use_reg and registry is not None:
        uids = frozenset(r.uid for r in registry if r.uid is not None)
        ctx = DecodeContext(
            row_time_us=row_time_us,
            frequencies_hz=tuple(
                sorted({float(r.frequency_hz) for r in registry if r.frequency_hz is not None})
            ),
            uids=uids,
            unit_us={r.uid: float(r.unit_us) for r in registry if r.uid is not None},
            exposure_us=exposure_us,
        )
    chain = (
        list(decoders)
        if decoders is not None
        else image_decoders(registry=use_reg, thorough=thorough)
    )
    order = sorted(regions, key=lambda r: -(r.bbox[2] * r.bbox[3]))[: max(int(max_lamps), 0)]
    lamps: list[DecodedLamp] = []
    for reg in order:
        res: LampDecode | None = None
        method = "too-small" if reg.too_small else "undecoded"
        if not reg.too_small:
            for dec in chain:
                res = dec.decode(img, reg, ctx)
                if res is not None:
                    break
        if res is None and row_time_us is None and not reg.too_small:
            method = "undecoded (no row time: FDMA cannot be identified)"
        lamps.append(
            DecodedLamp(
                uid=res.uid if res is not None else None,
                frequency_hz=res.frequency_hz if res is not None else None,
                center=reg.center,
                bbox=reg.bbox,
                confidence=float(res.confidence) if res is not None else 0.0,
                method=res.decoder if res is not None else method,
                reversed=(res.reversed if res.kind == "itf" else None) if res else None,
                cut_by_border=reg.cut_by_border,
                center_reliable=centre_reliable(reg, img.shape[1], img.shape[0]),
            )
        )
    lamps.sort(key=lambda d: (d.center[1], d.center[0]))
    t1 = time.perf_counter()
    return FrameDecode(lamps=lamps, elapsed_ms=(t1 - t0) * 1e3, roi_ms=(t_roi - t0) * 1e3)
