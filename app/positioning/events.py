"""Event-camera VLP: event batches, LED frequency detection and pairwise positioning.

Conventions: see :mod:`app.positioning` for the world and camera frames. An *event* is the tuple
``(t, x, y, p)``:

- ``t``: timestamp in microseconds, ``int64`` (any epoch; only differences matter here);
- ``x``, ``y``: pixel column and row, ``uint16``; the pixel ``(u, v)`` of the package conventions
  is ``(x, y)``, so an integer ``(x, y)`` is the *centre* of that pixel;
- ``p``: polarity, ``int8``: ``+1`` = ON (brightness increase), ``-1`` = OFF (decrease). Inputs
  in the DV / AEDAT style ``1`` = ON, ``0`` = OFF are accepted everywhere events enter
  (:func:`make_events`, :func:`unpack_events`, :func:`load_npz`) and mapped ``0 -> -1``; stored
  batches are always ``+-1``.

An :data:`EventBatch` is a 1-D structured numpy array of :data:`EVENT_DTYPE` (shape ``(N,)``),
normally sorted by ``t``. The binary wire layout (:func:`pack_events` / :func:`unpack_events`) is
the same record little-endian and packed: ``t_us:int64, x:uint16, y:uint16, p:int8``, 13 bytes
per event, no header, no padding.

Frequency detection (background E): at each pixel the events, in time order, form runs of equal
polarity (one LED edge may fire several events). The first event of a run is a *transition*
(OFF->ON at the start of a +1 run, ON->OFF at the start of a -1 run); transitions of one pixel
alternate in type, so the interval between a transition and the one two before it at the same
pixel is one period of the flicker, whatever the duty cycle. ``1 / interval`` over all pixels is
histogrammed on a log-frequency axis; its peaks are the LED frequencies (refined below the bin
width as ``1 / mean interval`` of the intervals near the peak). Every pixel is given its dominant
frequency; the pixels of one frequency are grouped into 8-connected blobs and each blob's
interval-count-weighted centroid is the LED's image centre. The hot path is a single sort of the
batch (by pixel, then time) plus vectorised diffs, masks and bincounts: no per-event Python loop.

Pairwise positioning (background E): for a pair of LEDs at the same height seen by a level camera,
``k = world distance / image distance`` (in normalised, undistorted image units, ``k`` *is* the
height of the lamps above the camera: the paper's ``Z = k * f`` with ``f = 1``); the camera is at
``lamp_xy - k * Rz(yaw) @ n`` for each lamp's levelled normalised image point ``n`` (the paper's
``LED xy + k * (image centre - LED pixel)`` with the camera's axis signs and heading folded in).
Each of the ``C(N, 2)`` pairs gives a full estimate (the heading from the angle between the world
and the image baselines); the result is the per-axis median.
"""

from __future__ import annotations

import io
import math
import os
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from typing import BinaryIO

import cv2
import numpy as np
from numpy.typing import NDArray

from app.positioning.camera import CameraModel
from app.positioning.geometry import FloatArray, tilt_from_gravity
from app.positioning.solvers import PoseSolution

__all__ = [
    "EVENT_DTYPE",
    "EVENT_SIZE",
    "EventBatch",
    "LedDetection",
    "PairwiseResult",
    "PositionChoice",
    "TransitionIntervals",
    "choose_position",
    "detect_leds",
    "empty_events",
    "frequency_histogram",
    "load_events",
    "load_npz",
    "make_events",
    "match_frequencies",
    "pack_events",
    "pairwise_position",
    "sort_events",
    "transition_intervals",
    "unpack_events",
]

#: Packed little-endian event record: 8 + 2 + 2 + 1 = 13 bytes, no padding.
EVENT_DTYPE: np.dtype[np.void] = np.dtype([("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "i1")])
EVENT_SIZE = EVENT_DTYPE.itemsize
assert EVENT_SIZE == 13

#: A 1-D structured array of :data:`EVENT_DTYPE`, shape (N,).
EventBatch = NDArray[np.void]

IntArray = NDArray[np.int64]
_ZIP_MAGIC = b"PK\x03\x04"
#: Consistency factor of the median absolute deviation for a normal distribution.
_MAD_TO_SIGMA = 1.4826
#: Standard error of a median relative to that of a mean, for normal samples (sqrt(pi / 2)).
_MEDIAN_EFFICIENCY = 1.2533


# --------------------------------------------------------------------------------------------
# Event batches


def empty_events(n: int = 0) -> EventBatch:
    """A zeroed batch of ``n`` events (shape (n,))."""
    return np.zeros(n, dtype=EVENT_DTYPE)


def _polarity(p: NDArray[np.generic]) -> NDArray[np.int8]:
    """Polarities (N,) in +-1 or 0/1 -> int8 +-1; ValueError on anything else."""
    arr = np.asarray(p)
    if arr.size and not np.issubdtype(arr.dtype, np.integer) and arr.dtype != np.bool_:
        if not np.all(np.isin(arr, (-1.0, 0.0, 1.0))):
            raise ValueError("event polarity must be +1/-1 (or 1/0)")
    ai = arr.astype(np.int64, copy=False)
    if ai.size and not np.all((ai == 1) | (ai == 0) | (ai == -1)):
        bad = ai[~((ai == 1) | (ai == 0) | (ai == -1))][0]
        raise ValueError(f"event polarity must be +1/-1 (or 1/0), got {int(bad)}")
    return np.where(ai > 0, 1, -1).astype(np.int8)


def make_events(
    t: NDArray[np.generic] | Sequence[int],
    x: NDArray[np.generic] | Sequence[int],
    y: NDArray[np.generic] | Sequence[int],
    p: NDArray[np.generic] | Sequence[int],
) -> EventBatch:
    """Build a batch from equal-length 1-D arrays ``t`` (N,) us, ``x``, ``y`` (N,), ``p`` (N,).

    ``x`` and ``y`` must be integers in ``[0, 65535]``; ``p`` is +-1 or 1/0 (0 -> -1).
    The order is kept (see :func:`sort_events`). Raises ValueError with a message on bad input.
    """
    arrays = [np.asarray(a) for a in (t, x, y, p)]
    names = ("t", "x", "y", "p")
    for name, a in zip(names, arrays, strict=True):
        if a.ndim != 1:
            raise ValueError(f"event array {name!r} must be 1-D, got shape {a.shape}")
    n = len(arrays[0])
    if any(len(a) != n for a in arrays):
        raise ValueError(f"event arrays differ in length: {[len(a) for a in arrays]}")
    for name, a in zip(names[:3], arrays[:3], strict=True):
        if a.size and not np.issubdtype(a.dtype, np.integer):
            if not np.all(np.isfinite(a)) or not np.all(a == np.round(a)):
                raise ValueError(f"event array {name!r} must hold integers")
    for name, a in zip(names[1:3], arrays[1:3], strict=True):
        if a.size and (a.min() < 0 or a.max() > 65535):
            raise ValueError(f"event {name!r} must be in [0, 65535]")
    out = empty_events(n)
    out["t"] = arrays[0].astype(np.int64)
    out["x"] = arrays[1].astype(np.uint16)
    out["y"] = arrays[2].astype(np.uint16)
    out["p"] = _polarity(arrays[3])
    return out


def sort_events(batch: EventBatch) -> EventBatch:
    """``batch`` (N,) in time order (stable; returned as is when already sorted)."""
    t = batch["t"]
    if t.size < 2 or bool(np.all(t[1:] >= t[:-1])):
        return batch
    return batch[np.argsort(t, kind="stable")]


def pack_events(batch: EventBatch) -> bytes:
    """The packed little-endian wire layout of ``batch`` (N,): ``13 * N`` bytes."""
    arr = np.asarray(batch)
    if arr.dtype.names is None or not {"t", "x", "y", "p"} <= set(arr.dtype.names):
        raise ValueError("pack_events needs a structured array with fields t, x, y, p")
    if arr.dtype != EVENT_DTYPE:
        arr = make_events(arr["t"], arr["x"], arr["y"], arr["p"])
    return np.ascontiguousarray(arr.reshape(-1)).tobytes()


def unpack_events(
    data: bytes | bytearray | memoryview, *, max_events: int | None = None
) -> EventBatch:
    """Parse the packed layout (13 bytes per event) -> batch (N,); ValueError on bad input.

    Bad input: a length that is not a multiple of 13, more than ``max_events`` events, or a
    polarity other than +-1 / 0 / 1 (0 is mapped to -1).
    """
    buf = memoryview(data).cast("B")
    size = buf.nbytes
    if size % EVENT_SIZE:
        raise ValueError(
            f"packed events must be a multiple of {EVENT_SIZE} bytes "
            f"(t_us:int64, x:uint16, y:uint16, p:int8); got {size} bytes"
        )
    n = size // EVENT_SIZE
    if max_events is not None and n > max_events:
        raise ValueError(f"too many events: {n} > {max_events}")
    out = np.frombuffer(buf, dtype=EVENT_DTYPE).copy()
    p = out["p"]
    ok = (p == 1) | (p == -1)
    if not bool(np.all(ok)):
        zero = p == 0
        if not bool(np.all(ok | zero)):
            bad = int(p[~(ok | zero)][0])
            raise ValueError(f"event polarity must be +1/-1 (or 1/0), got {bad}")
        out["p"] = np.where(zero, -1, p).astype(np.int8)
    return out


def load_npz(
    source: bytes | bytearray | os.PathLike[str] | str | BinaryIO,
    *,
    max_events: int | None = None,
) -> EventBatch:
    """Load a ``.npz`` holding 1-D arrays ``t`` (us), ``x``, ``y``, ``p`` -> batch (N,).

    ``source`` is the file's bytes, a path or a binary file object. Pickles are refused.
    ValueError (with a message) on a missing array, bad shapes or values, or too many events.
    """
    src: os.PathLike[str] | str | BinaryIO
    src = io.BytesIO(bytes(source)) if isinstance(source, bytes | bytearray) else source
    try:
        with np.load(src, allow_pickle=False) as npz:
            missing = [k for k in ("t", "x", "y", "p") if k not in npz.files]
            if missing:
                raise ValueError(f".npz events miss arrays {missing} (need t, x, y, p)")
            n = int(np.prod(npz["t"].shape)) if npz["t"].ndim else 1
            if max_events is not None and n > max_events:
                raise ValueError(f"too many events: {n} > {max_events}")
            arrays = [np.asarray(npz[k]) for k in ("t", "x", "y", "p")]
    except (OSError, zipfile.BadZipFile, EOFError) as exc:
        raise ValueError(f"not a readable .npz: {exc}") from exc
    return make_events(*arrays)


def load_events(data: bytes | bytearray, *, max_events: int | None = None) -> EventBatch:
    """Bytes in either format (``.npz`` if it starts with the zip magic, else packed) -> batch."""
    if bytes(data[:4]) == _ZIP_MAGIC:
        return load_npz(data, max_events=max_events)
    return unpack_events(data, max_events=max_events)


# --------------------------------------------------------------------------------------------
# Transition intervals


@dataclass(frozen=True)
class TransitionIntervals:
    """Same-type transition intervals of a batch.

    ``dt_us`` (K,) int64 intervals and ``pixel`` (K,) int64 linear pixel index
    ``y * width + x``, sorted by pixel (then time); ``end_t_us`` (K,) the time of the later
    transition of each interval.
    """

    dt_us: IntArray
    pixel: IntArray
    end_t_us: IntArray
    width: int
    height: int


def _pixel_sorted(batch: EventBatch, width: int) -> tuple[IntArray, IntArray, NDArray[np.bool_]]:
    """(pixel (N,), t (N,), is_on (N,)) of ``batch`` sorted by pixel, then time."""
    t = batch["t"].astype(np.int64)
    pix = batch["y"].astype(np.int64) * width + batch["x"].astype(np.int64)
    on = batch["p"] > 0
    if t.size == 0:
        return pix, t, on
    t0 = int(t.min())
    span_bits = max(1, int(int(t.max()) - t0).bit_length())
    pix_bits = max(1, int(pix.max()).bit_length())
    if pix_bits + span_bits + 1 <= 62:
        # One int64 key (pixel | time | polarity) and a plain sort: much faster than lexsort.
        key = (pix << (span_bits + 1)) | ((t - t0) << 1) | on.astype(np.int64)
        key.sort()
        return key >> (span_bits + 1), ((key >> 1) & ((1 << span_bits) - 1)) + t0, (key & 1) == 1
    order = np.lexsort((t, pix))
    return pix[order], t[order], on[order]


def transition_intervals(
    batch: EventBatch, *, width: int | None = None, height: int | None = None
) -> TransitionIntervals:
    """Per-pixel intervals between successive same-type polarity transitions of ``batch`` (N,).

    ``width`` / ``height`` default to one more than the largest ``x`` / ``y`` in the batch;
    ValueError if an event lies outside them.
    """
    w = int(width) if width is not None else (int(batch["x"].max()) + 1 if batch.size else 1)
    h = int(height) if height is not None else (int(batch["y"].max()) + 1 if batch.size else 1)
    if batch.size and (int(batch["x"].max()) >= w or int(batch["y"].max()) >= h):
        raise ValueError(f"events outside the {w} x {h} sensor")
    empty = np.zeros(0, dtype=np.int64)
    if batch.size < 3:
        return TransitionIntervals(empty, empty, empty, w, h)
    pix, t, on = _pixel_sorted(batch, w)
    change = (pix[1:] == pix[:-1]) & (on[1:] != on[:-1])
    idx = np.flatnonzero(change) + 1
    tp, tt = pix[idx], t[idx]
    # Transitions of one pixel alternate in type: the same type is two transitions back.
    same = tp[2:] == tp[:-2]
    return TransitionIntervals(
        dt_us=(tt[2:] - tt[:-2])[same],
        pixel=tp[2:][same],
        end_t_us=tt[2:][same],
        width=w,
        height=h,
    )


def frequency_histogram(
    intervals: TransitionIntervals,
    *,
    f_min: float = 200.0,
    f_max: float = 5000.0,
    bin_rel: float = 0.002,
) -> tuple[FloatArray, FloatArray]:
    """Histogram of ``1 / interval`` on a log axis: (bin centres (B,) Hz, counts (B,))."""
    lo, hi = math.log(f_min), math.log(f_max)
    nb = max(1, int(math.ceil((hi - lo) / bin_rel)))
    dt = intervals.dt_us[intervals.dt_us > 0]
    logf = np.log(1e6 / dt.astype(np.float64))
    logf = logf[(logf >= lo) & (logf < hi)]
    b = np.minimum(((logf - lo) / bin_rel).astype(np.int64), nb - 1)
    counts = np.bincount(b, minlength=nb).astype(np.float64)
    centres = np.exp(lo + (np.arange(nb) + 0.5) * bin_rel)
    return centres, counts


# --------------------------------------------------------------------------------------------
# LED detection


@dataclass(frozen=True)
class LedDetection:
    """One flickering LED seen in a batch.

    ``frequency_hz``: refined flicker frequency; ``center`` (2,): image centre ``(u, v)`` in
    pixels (distorted, as the sensor sees it); ``pixel_count``: pixels of the blob;
    ``interval_count``: matching intervals in it; ``radius_px``: weighted RMS distance of the blob
    pixels from ``center``; ``confidence`` in [0, 1]: purity (matching / all in-band intervals of
    the blob pixels) times support ``1 - exp(-interval_count / 20)``.
    """

    frequency_hz: float
    center: FloatArray
    pixel_count: int
    confidence: float
    interval_count: int = 0
    radius_px: float = 0.0


def _find_peaks(
    logf: FloatArray,
    lo: float,
    hi: float,
    bin_rel: float,
    min_separation: float,
    min_peak_fraction: float,
    min_peak_count: int,
) -> list[float]:
    """Peak log-frequencies of the smoothed log-frequency histogram of ``logf`` (K,)."""
    nb = max(3, int(math.ceil((hi - lo) / bin_rel)))
    logf = logf[(logf >= lo) & (logf < hi)]
    b = np.minimum(((logf - lo) / bin_rel).astype(np.int64), nb - 1)
    counts = np.bincount(b, minlength=nb).astype(np.float64)
    kernel_x = np.arange(-6, 7, dtype=np.float64)
    kernel = np.exp(-0.5 * (kernel_x / 2.0) ** 2)
    smooth = np.convolve(counts, kernel / kernel.sum(), mode="same")
    half = max(1, int(round(math.log1p(min_separation) / bin_rel)))
    padded = np.pad(smooth, half, mode="constant", constant_values=-1.0)
    window_max = np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1).max(axis=1)
    if smooth.max() <= 0:
        return []
    thresh = max(min_peak_fraction * float(smooth.max()), 1e-12)
    cand = np.flatnonzero((smooth >= window_max) & (smooth >= thresh) & (smooth > 0))
    # Plateaus give neighbouring equal maxima: keep the first of each run.
    peaks: list[float] = []
    last = -(10**9)
    raw_window = max(1, int(round(0.01 / bin_rel)))
    for i in cand.tolist():
        if i - last <= half:
            continue
        lo_i, hi_i = max(0, i - raw_window), min(nb, i + raw_window + 1)
        if counts[lo_i:hi_i].sum() < min_peak_count:
            continue
        peaks.append(lo + (i + 0.5) * bin_rel)
        last = i
    return peaks


def _refine(logf: FloatArray, dt: FloatArray, centre: float, tol: float) -> tuple[float, int]:
    """Refined frequency (Hz) near ``exp(centre)`` and the count of intervals used."""
    c = centre
    n = 0
    for width in (2.0 * tol, tol):
        sel = np.abs(logf - c) <= width
        n = int(sel.sum())
        if n == 0:
            return math.exp(c), 0
        mid = float(np.median(dt[sel])) if width > tol else float(np.mean(dt[sel]))
        c = math.log(1e6 / mid)
    return math.exp(c), n


def detect_leds(
    batch: EventBatch,
    *,
    f_min: float = 200.0,
    f_max: float = 5000.0,
    width: int | None = None,
    height: int | None = None,
    frequencies: Sequence[float] | None = None,
    bin_rel: float = 0.002,
    match_tol: float = 0.02,
    min_separation: float = 0.03,
    min_peak_fraction: float = 0.02,
    min_peak_count: int = 20,
    min_intervals: int = 2,
    min_purity: float = 0.5,
    min_pixels: int = 3,
) -> list[LedDetection]:
    """Flickering LEDs in ``batch`` (N,): frequencies and image centres, strongest first.

    Frequencies come from the peaks of the ``1 / interval`` histogram in ``[f_min, f_max]``
    (``bin_rel`` relative bin width; peaks at least ``min_separation`` apart, at least
    ``min_peak_fraction`` of the highest and ``min_peak_count`` intervals within 1 %), or are
    given as ``frequencies`` (e.g. the registry's, for short tracking windows: no peak search).
    Each pixel takes the frequency that most of its intervals match (within ``match_tol``,
    relative) if it has ``min_intervals`` such intervals and they are ``min_purity`` of its
    in-band intervals. Pixels of one frequency are grouped into 8-connected blobs (one pixel gap
    bridged); each blob of ``min_pixels`` pixels or more is one detection, centred at its
    interval-count-weighted centroid. ``width`` / ``height`` (sensor size) default to the extent
    of the batch. The batch need not be time-sorted.
    """
    iv = transition_intervals(batch, width=width, height=height)
    lo, hi = math.log(f_min * (1.0 - match_tol)), math.log(f_max * (1.0 + match_tol))
    keep = iv.dt_us > 0
    dt = iv.dt_us[keep].astype(np.float64)
    logf = np.log(1e6 / np.maximum(dt, 1.0))
    band = (logf >= lo) & (logf < hi)
    dt, logf, pix = dt[band], logf[band], iv.pixel[keep][band]
    if dt.size == 0:
        return []
    if frequencies is None:
        centres = _find_peaks(
            logf,
            math.log(f_min),
            math.log(f_max),
            bin_rel,
            min_separation,
            min_peak_fraction,
            min_peak_count,
        )
    else:
        centres = [math.log(float(f)) for f in frequencies if f > 0]
    if not centres:
        return []
    refined = [_refine(logf, dt, c, match_tol) for c in centres]
    freqs = np.array([f for f, _ in refined])
    logk = np.log(freqs)
    k = len(freqs)
    # Nearest frequency of every in-band interval (logk sorted for searchsorted).
    order = np.argsort(logk)
    ls = logk[order]
    right = np.clip(np.searchsorted(ls, logf), 0, k - 1)
    left = np.maximum(right - 1, 0)
    nearest = np.where(np.abs(logf - ls[left]) <= np.abs(logf - ls[right]), left, right)
    dist = np.abs(logf - ls[nearest])
    which = np.where(dist <= match_tol, order[nearest], k)  # k = in band, no match
    # Compress pixel ids (intervals are sorted by pixel).
    first = np.empty(pix.size, dtype=bool)
    first[0] = True
    np.not_equal(pix[1:], pix[:-1], out=first[1:])
    inv = np.cumsum(first) - 1
    upix = pix[first]
    npx = upix.size
    table = np.bincount(inv * (k + 1) + which, minlength=npx * (k + 1)).reshape(npx, k + 1)
    total = table.sum(axis=1)
    dom = np.argmax(table[:, :k], axis=1)
    dom_count = table[np.arange(npx), dom]
    valid = (dom_count >= min_intervals) & (dom_count >= min_purity * total)
    xs = (upix % iv.width).astype(np.float64)
    ys = (upix // iv.width).astype(np.float64)
    w_img, h_img = iv.width, max(iv.height, int(ys.max()) + 1 if ys.size else 1)
    kernel = np.ones((3, 3), np.uint8)
    detections: list[LedDetection] = []
    for j in range(k):
        sel = np.flatnonzero(valid & (dom == j))
        if sel.size < min_pixels:
            continue
        px_x = xs[sel].astype(np.int64)
        px_y = ys[sel].astype(np.int64)
        mask = np.zeros((h_img, w_img), np.uint8)
        mask[px_y, px_x] = 1
        n_lab, labels = cv2.connectedComponents(cv2.dilate(mask, kernel), connectivity=8)
        lab = labels[px_y, px_x]
        weights = dom_count[sel].astype(np.float64)
        tot = total[sel].astype(np.float64)
        for comp in range(1, int(n_lab)):
            m = lab == comp
            count = int(m.sum())
            if count < min_pixels:
                continue
            wts = weights[m]
            wsum = float(wts.sum())
            cu = float(np.dot(wts, xs[sel][m]) / wsum)
            cv = float(np.dot(wts, ys[sel][m]) / wsum)
            r2 = ((xs[sel][m] - cu) ** 2 + (ys[sel][m] - cv) ** 2) @ wts / wsum
            purity = wsum / float(tot[m].sum())
            support = 1.0 - math.exp(-wsum / 20.0)
            detections.append(
                LedDetection(
                    frequency_hz=float(freqs[j]),
                    center=np.array([cu, cv]),
                    pixel_count=count,
                    confidence=float(purity * support),
                    interval_count=int(wsum),
                    radius_px=float(math.sqrt(max(float(r2), 0.0))),
                )
            )
    detections.sort(key=lambda d: -d.interval_count)
    return detections


def match_frequencies(
    detections: Sequence[LedDetection], registry_freqs: Sequence[float], tol: float = 0.03
) -> list[int | None]:
    """Registry index matched to each detection (or None), one-to-one.

    A detection matches the registry frequency nearest to it (relative difference ``<= tol``);
    when several detections claim one registry entry, the most confident (then the closest)
    keeps it and the others get None. Returns a list as long as ``detections``.
    """
    reg = np.asarray(registry_freqs, dtype=np.float64).reshape(-1)
    out: list[int | None] = [None] * len(detections)
    if reg.size == 0:
        return out
    claims: dict[int, tuple[float, float, int]] = {}
    for i, det in enumerate(detections):
        rel = np.abs(reg - det.frequency_hz) / reg
        j = int(np.argmin(rel))
        if rel[j] > tol:
            continue
        score = (det.confidence, -float(rel[j]), i)
        best = claims.get(j)
        if best is None or score[:2] > best[:2]:
            claims[j] = score
    for j, (_, _, i) in claims.items():
        out[i] = j
    return out


# --------------------------------------------------------------------------------------------
# Pairwise positioning


@dataclass(frozen=True)
class PairwiseResult:
    """Result of :func:`pairwise_position`.

    ``position`` (3,): per-axis median of ``pair_estimates`` (M, 3), world metres; ``pairs``
    (M, 2) lamp indices ``i < j``; ``pair_headings_deg`` (M,) and ``heading_deg`` (their circular
    median): yaw of the camera x axis; ``spread`` (3,): per-axis robust standard deviation of the
    pair estimates (1.4826 MAD), metres; ``pair_sigma_m`` (M,): predicted 1-sigma horizontal error
    of each pair from ``pixel_sigma``; ``accuracy_m``: predicted 1-sigma *horizontal* error of
    ``position`` (comparable to ``PoseSolution.accuracy_m``), see :func:`pairwise_position`.
    """

    position: FloatArray
    pair_estimates: FloatArray
    pairs: NDArray[np.int64]
    spread: FloatArray
    heading_deg: float
    pair_headings_deg: FloatArray
    pair_sigma_m: FloatArray
    accuracy_m: float

    @property
    def spread_m(self) -> float:
        """Horizontal robust spread of the pair estimates, metres."""
        return float(math.hypot(float(self.spread[0]), float(self.spread[1])))


def _levelled(camera: CameraModel, pixels: FloatArray, r_lc: FloatArray) -> FloatArray:
    """Pixels (N, 2) -> levelled normalised image points (N, 2) (ray / its up component)."""
    rays = camera.bearings(pixels) @ r_lc.T
    up = rays[:, 2]
    if np.any(up <= 1e-9):
        raise ValueError("a lamp is not above the levelled camera (ray pointing down)")
    return np.asarray(rays[:, :2] / up[:, None], dtype=np.float64)


def _pair_solutions(
    world: FloatArray,
    n: FloatArray,
    ii: NDArray[np.int64],
    jj: NDArray[np.int64],
    heading_rad: float | None,
) -> tuple[FloatArray, FloatArray]:
    """Pair estimates (M, 3) and headings (M,) rad from levelled normalised points ``n`` (N, 2)."""
    dw = world[jj, :2] - world[ii, :2]
    dn = n[jj] - n[ii]
    d_img = np.linalg.norm(dn, axis=1)
    k = np.linalg.norm(dw, axis=1) / np.maximum(d_img, 1e-300)  # lamp height above camera
    if heading_rad is None:
        yaw = np.arctan2(dw[:, 1], dw[:, 0]) - np.arctan2(dn[:, 1], dn[:, 0])
    else:
        yaw = np.full(len(ii), heading_rad)
    c, s = np.cos(yaw), np.sin(yaw)
    nm = 0.5 * (n[ii] + n[jj])
    rot_n = np.column_stack([c * nm[:, 0] - s * nm[:, 1], s * nm[:, 0] + c * nm[:, 1]])
    xy = 0.5 * (world[ii, :2] + world[jj, :2]) - k[:, None] * rot_n
    z = 0.5 * (world[ii, 2] + world[jj, 2]) - k
    return np.column_stack([xy, z]), np.arctan2(np.sin(yaw), np.cos(yaw))


def _circular_median(a: FloatArray) -> float:
    """Median (rad) of angles ``a`` (M,), taken around their circular mean."""
    mean = math.atan2(float(np.sin(a).mean()), float(np.cos(a).mean()))
    d = np.arctan2(np.sin(a - mean), np.cos(a - mean))
    m = mean + float(np.median(d))
    return math.atan2(math.sin(m), math.cos(m))


def pairwise_position(
    world: FloatArray,
    pixels: FloatArray,
    camera: CameraModel,
    gravity_cam: FloatArray | None = None,
    *,
    heading_deg: float | None = None,
    pixel_sigma: float = 1.0,
    min_image_separation_px: float = 2.0,
) -> PairwiseResult:
    """Camera position from lamps at ``world`` (N, 3) seen at ``pixels`` (N, 2), N >= 2.

    The background-E pairwise method (see the module docstring). ``pixels`` are distorted sensor
    pixels; they are undistorted with ``camera`` and, when ``gravity_cam`` (3,) is given, the rays
    are levelled first (without it the camera is assumed level and upward-looking). The lamps of a
    pair are assumed at the same height (their mean is used). ``heading_deg`` fixes the camera
    heading instead of estimating it per pair. Pairs closer than ``min_image_separation_px`` in
    the image are skipped.

    ``accuracy_m`` = ``1.2533 * max(median(pair_sigma_m), hypot(spread_x, spread_y)) /
    sqrt(N - 1)``: the standard error of a median over ``N - 1`` effectively independent pairs
    (the ``C(N, 2)`` pairs share lamps), taking the larger of the predicted (first-order pixel
    noise propagation, numeric Jacobian) and the observed scatter. Raises ValueError on bad input
    (shapes, non-finite values, fewer than 2 usable lamps or pairs, lamps below the camera).
    """
    w = np.asarray(world, dtype=np.float64)
    px = np.asarray(pixels, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != 3 or px.ndim != 2 or px.shape[1] != 2 or len(w) != len(px):
        raise ValueError(f"world must be (N, 3) and pixels (N, 2); got {w.shape} and {px.shape}")
    if len(w) < 2:
        raise ValueError("pairwise positioning needs at least 2 lamps")
    if not (np.all(np.isfinite(w)) and np.all(np.isfinite(px))):
        raise ValueError("world and pixels must be finite")
    r_lc = np.eye(3) if gravity_cam is None else tilt_from_gravity(np.asarray(gravity_cam))
    heading = None if heading_deg is None else math.radians(float(heading_deg))
    nl = len(w)
    ii_all, jj_all = np.triu_indices(nl, 1)
    sep = np.linalg.norm(px[jj_all] - px[ii_all], axis=1)
    wsep = np.linalg.norm(w[jj_all, :2] - w[ii_all, :2], axis=1)
    use = (sep >= min_image_separation_px) & (wsep > 1e-9)
    ii, jj = ii_all[use].astype(np.int64), jj_all[use].astype(np.int64)
    if ii.size == 0:
        raise ValueError("no lamp pair is separated enough in the world and in the image")
    n = _levelled(camera, px, r_lc)
    est, yaw = _pair_solutions(w, n, ii, jj, heading)
    # First-order propagation of pixel noise to every pair (numeric Jacobian, all pairs at once).
    step = 1e-3
    jac = np.zeros((len(ii), 2, 2 * nl))
    for c in range(2 * nl):
        pp = px.copy()
        pp[c // 2, c % 2] += step
        e2, _ = _pair_solutions(w, _levelled(camera, pp, r_lc), ii, jj, heading)
        jac[:, :, c] = (e2[:, :2] - est[:, :2]) / step
    pair_sigma = pixel_sigma * np.sqrt(np.einsum("mac,mac->m", jac, jac))
    position = np.median(est, axis=0)
    spread = _MAD_TO_SIGMA * np.median(np.abs(est - position), axis=0)
    n_eff = max(1, len(np.unique(np.concatenate([ii, jj]))) - 1)
    scatter = max(float(np.median(pair_sigma)), math.hypot(float(spread[0]), float(spread[1])))
    return PairwiseResult(
        position=position,
        pair_estimates=est,
        pairs=np.column_stack([ii, jj]),
        spread=spread,
        heading_deg=math.degrees(_circular_median(yaw)),
        pair_headings_deg=np.degrees(yaw),
        pair_sigma_m=pair_sigma,
        accuracy_m=_MEDIAN_EFFICIENCY * scatter / math.sqrt(n_eff),
    )


@dataclass(frozen=True)
class PositionChoice:
    """The position used: ``method`` is ``"pairwise"`` or the PnP solution's method name."""

    method: str
    position: FloatArray
    accuracy_m: float
    reason: str


def choose_position(
    pairwise: PairwiseResult | None, pnp_solution: PoseSolution | None
) -> PositionChoice | None:
    """Pick the better-conditioned of a pairwise result and a ``solvers.PoseSolution``.

    Criterion: both carry a predicted 1-sigma horizontal error in metres (``accuracy_m``: the
    pairwise one from :func:`pairwise_position`, the solver's from its linearised covariance,
    already inflated by its residuals); the smaller wins, with PnP preferred on a tie within 10 %
    (it does not assume a level camera and also gives the orientation). A solution that failed
    (``ok`` False), has no finite position or a non-finite ``accuracy_m`` is not eligible.
    Returns None when neither is.
    """
    cands: list[PositionChoice] = []
    if pnp_solution is not None and pnp_solution.ok and pnp_solution.position is not None:
        pos = np.asarray(pnp_solution.position, dtype=np.float64)
        acc = float(pnp_solution.accuracy_m)
        if np.all(np.isfinite(pos)) and math.isfinite(acc):
            cands.append(PositionChoice(pnp_solution.method, pos.copy(), acc, ""))
    if (
        pairwise is not None
        and np.all(np.isfinite(pairwise.position))
        and math.isfinite(pairwise.accuracy_m)
    ):
        cands.append(PositionChoice("pairwise", pairwise.position.copy(), pairwise.accuracy_m, ""))
    if not cands:
        return None
    if len(cands) == 1:
        only = cands[0]
        return PositionChoice(only.method, only.position, only.accuracy_m, "only candidate")
    pnp, pw = cands
    if pw.accuracy_m < pnp.accuracy_m / 1.1:
        why = f"pairwise {pw.accuracy_m * 100:.2f} cm < {pnp.method} {pnp.accuracy_m * 100:.2f} cm"
        return PositionChoice(pw.method, pw.position, pw.accuracy_m, why)
    why = f"{pnp.method} {pnp.accuracy_m * 100:.2f} cm <= pairwise {pw.accuracy_m * 100:.2f} cm"
    return PositionChoice(pnp.method, pnp.position, pnp.accuracy_m, why)
