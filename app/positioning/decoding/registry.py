"""Registry-constrained ITF decoding: the most likely candidate UID for a blurred stripe profile.

When the lamps that may be in view are known (the registry), decoding is a classification among
their UIDs, which survives blur that destroys the run lengths a self-clocked decoder needs:

1. Profile: :func:`app.positioning.decoding.base.stripe_profile` (mean grey level per sensor
   line over the central chord of the disc), linearised with ``gamma``, divided by a brightness
   envelope when at least one whole frame is in view, and centred. The envelope is a quadratic
   fitted to the profile, then corrected without any code hypothesis from the lines seen twice (one
   frame period apart the code is the same, so their ratio is the envelope's error): the
   quadratic alone also fits part of the code's lowest harmonics, all that heavy blur leaves.
2. Scale: a narrow element spans ``tau = unit_us / row_time_us`` lines (per candidate, from the
   registry's ``unit_us``); without a row time, the frame period (55 tau) is measured from the
   profile's autocorrelation (needs more than one whole frame in view).
3. Folding: every line ``l`` falls at code phase ``l / tau`` (mod 55 tau); the profile is
   accumulated into ``B = 55 * bins_per_tau`` phase bins (sums ``Y`` and counts ``C``), once
   read forwards and once backwards. A partial frame simply leaves bins empty.
4. Templates: each candidate's frame (ON/OFF per tau, exact) is sampled into the same bins and
   blurred in the Fourier domain by a family of 1-D kernels in tau units: the exposure box,
   boxes (motion blur projected on the profile axis: length ``K |sin(angle)|`` / tau) and
   projected discs (defocus, ``sqrt(r^2 - y^2)``). The kernel is unknown: it is searched.
5. Score: normalised correlation over every code phase by FFT cross-correlation,
   ``rho = sum(y m) / sqrt(sum(y^2) * (sum(C m^2) - sum(C m)^2 / n))`` with the template's
   mean and variance taken over the bins actually seen (exact for partial frames).
   To stay cheap with 100+ candidates and ~25 kernels, a phase-free upper bound (spectral
   magnitudes, one small matrix product for all candidate x kernel pairs) ranks the pairs; the
   full phase search runs on the best pairs, then on every candidate at the best kernels.
6. Decision: best candidate ``rho1`` against the best *other* UID ``rho2``; the residual ratio
   ``r = (1 - rho2^2) / (1 - rho1^2)`` must reach ``min_ratio`` (2.0: with the true UID
   missing from a registry, blurred profiles of lookalike codes reached 1.8) and ``rho1``
   ``min_rho``; the kernel must lie within the family; and (open set) no UID outside the
   registry may come within ``open_ratio`` of the best candidate's residual, at the
   candidate's kernel, nor (the outsiders that fit best there, refitted) at any kernel of the
   family; a view of less than a frame decides only where every other UID whose code matches
   the tau it sees fits worse (:meth:`RegistryDecoder._partial_unique`).
   Confidence ``= clip(log(r) / log(ratio_full), 0, 1)``. An ambiguous profile gives no result
   rather than a guess.
7. Tone: the profile's grey levels are linearised with each of ``gammas`` in turn (2.2, then
   1.0 for a linear image), the first that decides winning.

A blurred disc's rim (a ramp as wide as the blur, code mixed with background) is not modelled:
a first pass measures the blur, and when it reaches well past the lines dropped at the ends,
a second pass decides on the profile trimmed by about the blur's extent (several trims
tried, see :meth:`RegistryDecoder.match_trimmed`). A profile that gives no answer is also read
along the other image axis (:meth:`RegistryDecoder.decode`).

Conventions: lines as in :mod:`app.positioning.decoding.base` (image rows for row stripes, columns
for column stripes; a code read against increasing line order is ``reversed``); timings in
microseconds; kernel sizes and phases in tau; pure numpy.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from app.positioning.decoding.base import DecodeContext, ImageArray, LampDecode, stripe_profile
from app.positioning.decoding.partial import PartialView
from app.positioning.decoding.roi import LampRegion, StripeAxis
from app.positioning.itf import DIGIT_PATTERNS, FRAME_ELEMENTS, FRAME_TAU, validate_uid

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]
Complex64Array = NDArray[np.complex64]
Float32Array = NDArray[np.float32]

#: Box kernel widths (tau): motion blur projected onto the profile axis (0 = no blur).
BOX_WIDTHS_TAU: tuple[float, ...] = (
    0.0, 0.6, 1.2, 1.8, 2.5, 3.2, 4.0, 5.0, 6.0, 7.2, 8.5, 10.0, 11.5, 13.0, 15.0, 17.0, 19.5,
)  # fmt: skip
#: Projected-disc kernel radii (tau): defocus.
DISC_RADII_TAU: tuple[float, ...] = (0.8, 1.3, 1.9, 2.6, 3.4, 4.3, 5.3, 6.4, 7.6)
#: Largest kernel a decision accepts: the family's largest size, refined by at most half a
#: step beyond it (a best kernel further out says the blur is larger than the family).
_KERNEL_LIMIT: dict[str, float] = {"box": BOX_WIDTHS_TAU[-1] * 1.05,
                                   "disc": DISC_RADII_TAU[-1] * 1.05}  # fmt: skip


@functools.lru_cache(maxsize=1)
def _tau_bits() -> NDArray[np.uint8]:
    """ON (1) / OFF (0) level of every tau of one frame for all 10,000 UIDs, (10000, 55)
    uint8, cached (read-only, 0.55 MB): what the tables below are built from. Each tau's
    element is counted one element end at a time (a (10000, 55, 28) comparison of all of
    them at once would take 15 MB while it is built)."""
    pats = np.array([DIGIT_PATTERNS[d] for d in range(10)], dtype=np.int64)  # (10, 5)
    i = np.arange(10000)
    d = np.stack([i // 1000, i // 100 % 10, i // 10 % 10, i % 10], axis=1)
    widths = np.empty((10000, FRAME_ELEMENTS), dtype=np.int64)
    widths[:, :4] = 1
    for pair, (a, b) in enumerate(((0, 1), (2, 3))):
        base = 4 + 10 * pair
        widths[:, base : base + 10 : 2] = pats[d[:, a]]
        widths[:, base + 1 : base + 10 : 2] = pats[d[:, b]]
    widths[:, 24:] = (3, 1, 1, 10)
    ends = np.cumsum(widths, axis=1)  # (10000, 28), last = 55
    elem = np.zeros((10000, FRAME_TAU), dtype=np.uint8)  # element index of each tau, mod 2
    t = np.arange(FRAME_TAU)
    for e in range(FRAME_ELEMENTS - 1):  # tau t lies past element e's end: one element on
        elem ^= (ends[:, e : e + 1] <= t).view(np.uint8)
    out = np.asarray(elem ^ 1, dtype=np.uint8)  # even elements are bars
    out.setflags(write=False)
    return out


def all_tau_levels() -> NDArray[np.float64]:
    """ON (1) / OFF (0) level of every tau of one frame for all 10,000 UIDs, (10000, 55),
    in emission order (row ``i`` is UID ``f"{i:04d}"``); a new float64 array from the cached
    :func:`_tau_bits`."""
    return _tau_bits().astype(np.float64)


#: Rows per block when a 10,000-UID table is built: the temporaries stay small (a whole
#: table's would double the memory it takes while it is built, and stay with the allocator).
_BUILD_ROWS = 500


def templates(idx: NDArray[np.intp], bins_per_tau: int) -> ComplexArray:
    """rfft (len(idx), F) of the frames of the UIDs ``idx`` (indices) sampled at
    ``bins_per_tau`` bins per tau, mean removed (DC 0), float64: what every candidate of a
    registry is scored with."""
    wave = np.repeat(_tau_bits()[idx].astype(np.float64), bins_per_tau, axis=1)
    spec = np.fft.rfft(wave, axis=1)
    spec[:, 0] = 0.0
    return spec


@functools.lru_cache(maxsize=4)
def all_templates(bins_per_tau: int) -> Complex64Array:
    """:func:`templates` of all 10,000 UIDs (row ``i`` is UID ``f"{i:04d}"``) in complex64,
    cached (read-only): the outsiders of the open-set check are scored from it, and its
    phase-free bounds built from it. complex64 holds it in 8.9 MB rather than 17.8: every
    entry is a sum of at most 220 unit phasors (``|G| <= 96``) rounded to 6e-8 of itself,
    which moves an outsider's rho by 2e-8 at most (measured on blurred, whole and partial
    folds), far inside every margin of the decision rule. The candidates of a registry (all
    10,000 for blind decoding) are scored with exact float64 rows (:func:`_registry_tables`),
    and so are the few rows :meth:`RegistryDecoder._probe_fit` and
    :meth:`RegistryDecoder._refit_rho` take."""
    n_u = _tau_bits().shape[0]
    out = np.empty((n_u, FRAME_TAU * bins_per_tau // 2 + 1), dtype=np.complex64)
    for a in range(0, n_u, _BUILD_ROWS):
        out[a : a + _BUILD_ROWS] = templates(np.arange(a, min(a + _BUILD_ROWS, n_u)), bins_per_tau)
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=8)
def _kernel_shapes(
    n_freqs: int, scales: tuple[float, ...]
) -> tuple[FloatArray, list[tuple[str, float]]]:
    """The kernel family's spectra without the exposure box (J, F), and their labels: they do
    not depend on the exposure, which differs from camera to camera (the disc sums cost 36 ms
    a family, paid again for every new exposure when they were made with it)."""
    freqs = np.arange(n_freqs) / FRAME_TAU
    specs: list[FloatArray] = []
    labels: list[tuple[str, float]] = []
    for w0 in BOX_WIDTHS_TAU:
        for sc in scales if w0 > 0 else (1.0,):
            specs.append(np.sinc(freqs * w0 * sc))
            labels.append(("box", w0 * sc))
    y = np.linspace(-1.0, 1.0, 801)
    weight = np.sqrt(np.clip(1.0 - y * y, 0.0, None))
    weight /= weight.sum()
    for r0 in DISC_RADII_TAU:
        for sc in scales:
            r = r0 * sc
            specs.append(
                (weight[None, :] * np.cos(2.0 * np.pi * freqs[:, None] * r * y[None, :])).sum(1)
            )
            labels.append(("disc", r))
    out = np.asarray(specs, dtype=np.float64)
    out.setflags(write=False)
    return out, labels


@functools.lru_cache(maxsize=32)
def _kernel_spectra(
    n_freqs: int, exposure_tau: float, scales: tuple[float, ...] = (1.0,)
) -> tuple[FloatArray, list[tuple[str, float]]]:
    """Real spectra (J, F) of the kernel family at ``k / 55`` cycles per tau (k < n_freqs),
    each times the exposure box, every size times each of ``scales``; labels
    ``(kind, size_tau)``."""
    shapes, labels = _kernel_shapes(n_freqs, scales)
    expo = np.sinc(np.arange(n_freqs) / FRAME_TAU * exposure_tau)
    return shapes * expo[None, :], list(labels)


#: Step (cycles) of the disc kernel's tabulated spectrum: linear interpolation in it is
#: within 2e-6 of the sum it tabulates (|S''| <= (2 pi)^2, error <= h^2 |S''| / 8).
_DISC_STEP = 5e-4


#: The disc's 401 weight points are ``1 / 200`` apart and the table's ``x`` every
#: ``_DISC_STEP``: ``x y`` steps by ``1 / _DISC_PERIOD_N``, so the sum is one DFT of that length,
#: periodic in ``x`` with period ``_DISC_PERIOD_N * _DISC_STEP`` (200 cycles).
_DISC_PERIOD_N = 400_000


@functools.lru_cache(maxsize=1)
def _disc_period() -> FloatArray:
    """``S(x)`` (see :func:`_disc_table`) over one period of ``x``, ``[0, 200)``, computed as
    one FFT: the weights centred at index 0 (``y = k / 200``, ``k`` from -200 to 200, wrapped)
    make the transform real, ``sum_k w_k cos(2 pi i k / N)``; exact to rounding (1e-13 of the
    direct sum), 15-40 ms once where the direct sum took 0.5 s for every 32 cycles."""
    y = np.linspace(-1.0, 1.0, 401)
    weight = np.sqrt(np.clip(1.0 - y * y, 0.0, None))
    weight /= weight.sum()
    wrapped = np.zeros(_DISC_PERIOD_N)
    wrapped[:201] = weight[200:]
    wrapped[-200:] = weight[:200]
    out = np.ascontiguousarray(np.fft.fft(wrapped).real)
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=8)
def _disc_table(x_cap: float) -> FloatArray:
    """``S(x) = sum_y w(y) cos(2 pi x y)`` on ``[0, x_cap]`` every ``_DISC_STEP``: the
    spectrum of a disc of radius 1 seen across the stripes (a semicircle weight ``w``, 401
    points) at ``x`` = frequency x radius. A refined kernel's size is a continuous value,
    different for every profile, so the spectra of :func:`kernel_one` are looked up here
    rather than summed anew (15 ms a frame of 6-9 lamps)."""
    n = np.arange(0.0, x_cap + _DISC_STEP, _DISC_STEP).size
    period = _disc_period()
    out = period[:n].copy() if n <= period.size else period[np.arange(n) % period.size]
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=512)
def kernel_one(kind: str, size: float, n_freqs: int, exposure_tau: float) -> FloatArray:
    """Spectrum (F,) of one kernel (``"box"`` width or ``"disc"`` radius, tau)."""
    freqs = np.arange(n_freqs) / FRAME_TAU
    expo = np.sinc(freqs * exposure_tau)
    if kind == "box":
        return np.asarray(np.sinc(freqs * size) * expo, dtype=np.float64)
    x = freqs * abs(size)
    cap = 2.0 ** np.ceil(np.log2(max(float(x[-1]), 1.0)))  # a few tables serve all sizes
    table = _disc_table(float(cap))
    spec = np.interp(x, np.arange(table.size) * _DISC_STEP, table)
    return np.asarray(spec * expo, dtype=np.float64)


@functools.lru_cache(maxsize=8)
def spec_weights(n_freqs: int, n_bins: int) -> FloatArray:
    """One-sided rfft weights (F,): 2, except 0 at DC and 1 at Nyquist (even ``n_bins``), so
    that ``sum(w |X|^2) / n_bins`` is the sum of squares of a zero-mean signal."""
    w = np.full(n_freqs, 2.0)
    w[0] = 0.0
    if n_bins % 2 == 0:
        w[-1] = 1.0
    w.setflags(write=False)
    return w


@functools.lru_cache(maxsize=16)
def _registry_tables(
    uids: tuple[str, ...], bins_per_tau: int
) -> tuple[ComplexArray, FloatArray, FloatArray]:
    """Per registry (the candidate tuple), cached: the templates' rfft (U, F), and their
    magnitudes times the one-sided spectrum weights ``|G| w`` and ``|G|^2 w`` (U, F)."""
    idx = np.fromiter((int(u) for u in uids), dtype=np.intp, count=len(uids))
    g = templates(idx, bins_per_tau)  # float64, not the complex64 table's rows
    w = spec_weights(g.shape[1], FRAME_TAU * bins_per_tau)
    ga = np.abs(g)
    return g, ga * w, ga * ga * w


#: float32 scoring's rho is within 1e-5 of float64's (measured 2e-6); rows this close to a
#: threshold are scored again in float64.
_SCORE32_MARGIN = 1e-4
_OPEN_LOW = 40  # frequencies of the open-set check's first bound
_OPEN_SELECT = 1000  # more UIDs left than this: the second bound covers all 10,000


@functools.lru_cache(maxsize=2)
def _all_magnitudes32(bins_per_tau: int) -> tuple[Float32Array, Float32Array, float]:
    """``|G| w`` and ``|G|^2 w`` (10000, F) of every UID's template (see
    :func:`_registry_tables`; of the templates of :func:`all_templates`, which the outsiders
    are scored with) in float32 (the open-set check's phase-free bounds), and the largest
    template energy ``max sum |G|^2 w`` (all UIDs have 24 ON tau of 55: nearly equal),
    cached (read-only). Built a block of rows at a time: the float64 magnitudes of all 10,000
    UIDs are never held (the exact bounds take those of the few UIDs they need,
    :meth:`RegistryDecoder._exact_bounds`)."""
    allg = all_templates(bins_per_tau)
    n_u, n_f = allg.shape
    w = spec_weights(n_f, FRAME_TAU * bins_per_tau)
    aw = np.empty((n_u, n_f), dtype=np.float32)
    a2w = np.empty((n_u, n_f), dtype=np.float32)
    energy = 0.0
    for a in range(0, n_u, _BUILD_ROWS):
        ga = np.abs(allg[a : a + _BUILD_ROWS].astype(np.complex128))
        ga_w = ga * w
        aw[a : a + _BUILD_ROWS] = ga_w
        ga_w *= ga  # |G|^2 w (w is 0, 1 or 2: the product is exact in either order)
        a2w[a : a + _BUILD_ROWS] = ga_w
        energy = max(energy, float(ga_w.sum(axis=1).max()))
    aw.setflags(write=False)
    a2w.setflags(write=False)
    return aw, a2w, energy


@functools.lru_cache(maxsize=2)
def _all_low(bins_per_tau: int, n_low: int) -> tuple[Float32Array, Float32Array, float]:
    """The first ``n_low`` frequencies of :func:`_all_magnitudes32` (contiguous: the
    open-set check's first bound, on every acceptance), and the largest template energy."""
    aw, a2w, energy = _all_magnitudes32(bins_per_tau)
    return (np.ascontiguousarray(aw[:, :n_low]), np.ascontiguousarray(a2w[:, :n_low]),
            energy)  # fmt: skip


@functools.lru_cache(maxsize=64)
def _kernel_tables(
    n_freqs: int, exposure_tau: float
) -> tuple[FloatArray, FloatArray, FloatArray, NDArray[np.intp], FloatArray]:
    """The kernel family of :func:`_kernel_spectra`, cached with what scoring needs: spectra
    (J, F), ``|K|^T`` and ``(K^2)^T`` (F, J), kinds (J,) (0 box, 1 disc) and sizes (J,)."""
    kspec, labels = _kernel_spectra(n_freqs, exposure_tau)
    kinds = np.array([0 if k == "box" else 1 for k, _ in labels], dtype=np.intp)
    sizes = np.array([v for _, v in labels], dtype=np.float64)
    return (kspec, np.ascontiguousarray(np.abs(kspec.T)), np.ascontiguousarray(kspec.T**2),
            kinds, sizes)  # fmt: skip


@functools.lru_cache(maxsize=16)
def _template_norms(uids: tuple[str, ...], bins_per_tau: int, exposure_tau: float) -> FloatArray:
    """``sqrt(sum_f |G|^2 w K^2)`` (U, J): every candidate's template norm under every kernel
    of the family (:func:`_kernel_tables`), cached per registry and exposure (both stay the
    same from frame to frame)."""
    _, _, ga2_w = _registry_tables(uids, bins_per_tau)
    k2_t = _kernel_tables(ga2_w.shape[1], exposure_tau)[2]
    out = np.sqrt(ga2_w @ k2_t)
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=64)
def _inside_mask(uids: frozenset[str]) -> NDArray[np.bool_]:
    """(10000,) True at the UIDs of a registry, cached (read-only)."""
    mask = np.zeros(10000, dtype=np.bool_)
    mask[np.fromiter((int(u) for u in uids), dtype=np.intp, count=len(uids))] = True
    mask.setflags(write=False)
    return mask


@functools.lru_cache(maxsize=64)
def _valid_uids(uids: tuple[str, ...]) -> tuple[str, ...]:
    return tuple(validate_uid(u) for u in uids)


@functools.lru_cache(maxsize=64)
def _sorted_uids(uids: frozenset[str]) -> tuple[str, ...]:
    return tuple(sorted(uids))


def symmetric_grid(n: int) -> FloatArray:
    """``np.linspace(-1.0, 1.0, n)`` (the same values: its arithmetic for these end points)
    without its generic machinery, which costs more than the least squares it serves."""
    if n < 2:
        return np.linspace(-1.0, 1.0, n)
    t = np.arange(n, dtype=np.float64)
    t *= 2.0 / (n - 1)
    t -= 1.0
    t[-1] = 1.0
    return t


_KERNEL_KINDS = ("box", "disc")


def _refined_kernels(
    top: list[int],
    rho: list[float],
    kind: list[int],
    size: list[float],
    scales: tuple[float, ...],
    n_freqs: int,
    exposure_tau: float,
) -> tuple[NDArray[np.intp], FloatArray, NDArray[np.intp], FloatArray] | None:
    """Stage 3 of :meth:`RegistryDecoder._match_group`: for the candidates ``top`` with their
    best ``rho``, kernel ``kind`` (0 box, 1 disc) and ``size`` (plain lists: a dozen scalar
    reads from numpy arrays cost more than the lists), that kernel at every one of ``scales``:
    candidates (P,), spectra (P, F), kinds (P,) and sizes (P,); None if none is refinable."""
    eu: list[int] = []
    specs: list[FloatArray] = []
    kinds: list[int] = []
    sizes: list[float] = []
    for u, r, kd, sz in zip(top, rho, kind, size, strict=True):
        if sz <= 0 or not math.isfinite(r):
            continue
        for sc in scales:
            eu.append(u)
            kinds.append(kd)
            sizes.append(sz * sc)
            specs.append(kernel_one(_KERNEL_KINDS[kd], round(sz * sc, 4), n_freqs, exposure_tau))
    if not eu:
        return None
    return (np.asarray(eu, dtype=np.intp), np.asarray(specs), np.asarray(kinds, dtype=np.intp),
            np.asarray(sizes))  # fmt: skip


def tau_groups(tau_lines: float | Sequence[float], n: int) -> dict[float, list[int]]:
    """Candidate indices (0..n-1) grouped by their tau (rounded to 1e-6 lines), ``tau_lines``
    one value or one per candidate."""
    if isinstance(tau_lines, list) and len(tau_lines) == n and n:
        first = tau_lines[0]
        if all(t == first for t in tau_lines):  # one unit for the whole registry (usual)
            return {round(float(first), 6): list(range(n))}
    taus = np.broadcast_to(np.asarray(tau_lines, dtype=np.float64), (n,))
    if float(np.ptp(taus)) == 0.0:
        return {round(float(taus[0]), 6): list(range(n))}
    groups: dict[float, list[int]] = {}
    for i, t in enumerate(taus.tolist()):
        groups.setdefault(round(t, 6), []).append(i)
    return groups


def tau_median(taus: list[float]) -> float:
    """``float(np.median(taus))``; a registry with one unit gives equal values, whose median is
    that value (without numpy's generic machinery, ~15 microseconds)."""
    if taus and all(t == taus[0] for t in taus):
        return float(taus[0])
    return float(np.median(taus))


@dataclass(frozen=True)
class RegistryMatch:
    """Outcome of :meth:`RegistryDecoder.match_profile` (also when rejected: ``uid`` None).

    ``rho`` / ``rho_second`` the normalised correlations of the best and the best other UID;
    ``ratio`` their residual ratio; ``kernel`` the best blur kernel ``(kind, size_tau)``;
    ``phase_tau`` the code phase at the first profile line; ``tau_lines`` the scale used.
    """

    uid: str | None
    best_uid: str
    second_uid: str | None
    rho: float
    rho_second: float
    ratio: float
    confidence: float
    reversed: bool
    kernel: tuple[str, float]
    phase_tau: float
    tau_lines: float
    pairs_scored: int
    ambiguous: bool = False  # a partial view read in a closed world (``tentative_partial``)


@dataclass
class _Search:
    """What :meth:`RegistryDecoder._search` found: the candidates, the best rows
    ``(rho, candidate index, reversed, kernel, phase_tau, tau_lines)`` sorted by rho, the
    folds per tau, the pairs scored, the exposure (tau), and whether it stopped early."""

    cands: tuple[str, ...]
    results: list[tuple[float, int, bool, tuple[str, float], float, float]]
    folds: dict[float, _Fold]
    scored: int
    exposure_tau: float
    stopped: bool = False  # stopped early (``hopeless``): no acceptance


@dataclass
class _Fold:
    """The profile folded onto the code period: per-bin means (mean over the seen bins
    removed) and a mask of seen bins, as rfft spectra (2, F) for both reading directions."""

    y_spec: ComplexArray
    w_spec: ComplexArray
    syy: FloatArray  # (2,)
    n: NDArray[np.intp]  # (2,) bins seen
    full: bool  # every bin seen (both directions)
    # conjugates of y_spec and w_spec, taken once per fold rather than once per scoring call
    y_conj: ComplexArray
    w_conj: ComplexArray
    n_lines: int = 0  # profile lines folded


_FRAME_MASK = np.uint64((1 << FRAME_TAU) - 1)


@functools.lru_cache(maxsize=1)
def _frame_words() -> NDArray[np.uint64]:
    """(10000, 2) uint64: every UID's frame read in either direction (0 in emission order, 1
    reversed) as 55 bits (bit t = the level of tau t), cached (read-only)."""
    bits = _tau_bits().astype(np.uint64)
    both = np.stack([bits, bits[:, ::-1]], axis=1)  # (10000, 2, 55)
    out = np.bitwise_or.reduce(both << np.arange(FRAME_TAU, dtype=np.uint64), axis=2)
    out.setflags(write=False)
    return np.asarray(out, dtype=np.uint64)


@functools.lru_cache(maxsize=1)
def _window_first_bytes() -> NDArray[np.uint8]:
    """(10000, 2, 55) uint8: for every UID, reading direction and start tau ``s``, the levels
    of tau ``s .. s + 7`` (cyclic) as the bits of a byte (bit j = tau ``s + j``): the first
    filter of :func:`window_matches`, cached (read-only; 1.1 MB)."""
    words = _frame_words()
    s = np.arange(FRAME_TAU, dtype=np.uint64)
    out = np.asarray(_rotated(words[:, :, None], s) & np.uint64(255), dtype=np.uint8)
    out.setflags(write=False)
    return out


def _rotated(words: NDArray[np.uint64], start: NDArray[np.uint64]) -> NDArray[np.uint64]:
    """Frames (55-bit words) rotated to begin at tau ``start`` (0 <= start < 55): bit j of
    the result is tau ``start + j`` (cyclic)."""
    left = np.uint64(FRAME_TAU) - start  # 55 at start 0: those bits fall past the mask
    return ((words >> start) | (words << left)) & _FRAME_MASK


def window_matches(uid: int, start: int, length: int) -> NDArray[np.intp]:
    """UIDs (indices, each once; ``uid`` itself included) whose frame, read in either
    direction, holds the ``length`` tau of ``uid``'s frame from tau ``start`` (cyclic) somewhere
    as they are: the codes that a view of that much of the frame cannot tell apart (a bit per
    tau, the ON / OFF level; 1 <= ``length`` <= 55). The windows whose first 8 tau match
    (:func:`_window_first_bytes`) are then compared whole, as 55-bit words."""
    words = _frame_words()
    frame, begin = int(words[uid, 0]), start % FRAME_TAU
    want = ((frame >> begin) | (frame << (FRAME_TAU - begin))) & ((1 << FRAME_TAU) - 1)
    first = _window_first_bytes()
    if length < 8:
        low = np.uint8((1 << length) - 1)
        hit = np.flatnonzero((first & low) == np.uint8(want & int(low)))
    else:
        hit = np.flatnonzero(first == np.uint8(want & 255))
        if length > 8 and hit.size:
            mask = np.uint64((1 << length) - 1)
            row, at = np.divmod(hit, FRAME_TAU)  # row = uid * 2 + direction
            got = _rotated(words.reshape(-1)[row], at.astype(np.uint64)) & mask
            hit = hit[got == (np.uint64(want) & mask)]
    return np.unique(hit // (2 * FRAME_TAU))


def partial_lookalikes(
    uid: int, phase_tau: float, reversed_: bool, seen_tau: float, cut: float = 0.5
) -> NDArray[np.intp] | None:
    """The other UIDs (indices) that a partial view (``seen_tau`` < 55 tau of a frame, matched
    to ``uid`` at code phase ``phase_tau`` at its first line, read backwards if ``reversed_``)
    cannot tell from ``uid`` by the tau it sees: those whose frame holds the same ON / OFF
    sequence over them (``cut`` tau in from either end); empty for a whole frame, None if it
    sees no whole tau. (The view holds a little more: its ends are blurred, and there a code
    that differs just past them may fit worse: :meth:`RegistryDecoder._partial_unique`.)"""
    if seen_tau >= FRAME_TAU:
        return np.zeros(0, dtype=np.intp)
    lo = phase_tau + FRAME_TAU - seen_tau if reversed_ else phase_tau
    start = math.ceil(lo + cut)
    length = math.floor(lo + seen_tau - cut) - start
    if length < 1:
        return None
    found = window_matches(uid, start, min(length, FRAME_TAU))
    others: NDArray[np.intp] = found[found != uid]
    return others


def partial_ambiguous(
    uid: int, phase_tau: float, reversed_: bool, seen_tau: float, cut: float = 0.5
) -> bool:
    """Whether :func:`partial_lookalikes` leaves another UID (or sees no whole tau)."""
    others = partial_lookalikes(uid, phase_tau, reversed_, seen_tau, cut)
    return others is None or others.size > 0


def estimate_frame_period(
    values: FloatArray, *, min_lines: float = 40.0, max_fraction: float = 0.8
) -> float | None:
    """The ITF frame period (55 tau) in lines from the autocorrelation of a profile (n,), or
    None when no clear repeat is visible (less than about 1.25 frames in view)."""
    y = np.asarray(values, dtype=np.float64)
    n = y.size
    if n < 2 * min_lines:
        return None
    y = y - y.mean()
    nfft = 1 << int(np.ceil(np.log2(2 * n)))
    spec = np.fft.rfft(y, nfft)
    ac = np.fft.irfft(np.abs(spec) ** 2, nfft)[:n]
    if ac[0] <= 0:
        return None
    ac = ac / (ac[0] * (n - np.arange(n)) / n)  # unbiased, normalised
    lo, hi = int(min_lines), int(max_fraction * n)
    if hi <= lo + 2:
        return None
    k = lo + int(np.argmax(ac[lo:hi]))
    if ac[k] < 0.4 or k <= lo or k >= hi - 1:
        return None
    a, b, c = ac[k - 1 : k + 2]
    den = a - 2 * b + c
    shift = 0.5 * (a - c) / den if den < 0 else 0.0
    return float(k + np.clip(shift, -0.5, 0.5))


@dataclass
class RegistryDecoder:
    """Decoder (see :class:`app.positioning.decoding.base.Decoder`) constrained to known UIDs.

    Candidates come from ``context.uids`` (the registry); with none there, from ``uids`` given
    here; with neither, and ``blind_all``, from all 10,000 UIDs (a blind matched-filter decoder,
    slower); else no result. ``context.unit_us`` gives each candidate's tau.

    Envelope (:meth:`_refine_envelope`): ``envelope_degree`` terms, ``envelope_iter``
    iterations, only if ``min_overlap`` of the lines repeat. Rim trimming
    (:meth:`match_trimmed`): ``edge_trim``, ``blur_trim``, ``pass2_excess``,
    ``trim_factors``, ``lit_level`` / ``lit_shift``, ``min_kept``, ``min_periods``,
    ``early_refuse``, ``hopeless_slack``, ``span_full``. Open set
    (:meth:`_open_check`): ``open_ratio`` (``open_ratio_partial`` for less than a frame),
    ``open_max``, ``open_refit`` (outsiders refitted with every kernel); with
    ``partial_open_set``, a view of less than a frame decides only if every other UID whose
    code matches what it sees fits worse (:meth:`_partial_unique`, at most
    ``partial_lookalikes_max`` of them); without, the registry is trusted to hold every lamp
    that may be in view (a closed world: partial views then decide among its UIDs alone).
    ``tentative_partial``: a partial view that only a closed world decides is answered anyway,
    flagged ``ambiguous``, without the outsider search (the registry's UID is right if the lamp
    is registered; the pose solver uses it only where the other lamps' geometry confirms it:
    :mod:`app.positioning.pose.tentative`). On issue 19's independent 1600 x 1200 frames (100
    registered UIDs) it identified 40 lamps where the strict open set identified 16, none
    wrong, at +18 % decode time a frame.
    ``axis_retry``: read along the other axis when the region's gives nothing and the other
    shows ``axis_retry_energy`` x its code energy or more (:meth:`decode`).
    ``gamma``: the power that linearises the profile's grey levels; ``gammas``: those tried in
    turn until one decides (:meth:`decode`; empty: ``gamma`` alone). A blurred profile is a
    convolution of the code in linear light only: read through the wrong curve, the template
    family fits it worse than a lookalike's (on issue 19's crops with the true disc given,
    gamma 2.2 decoded 10-12 of 12 blurred crops encoded with 1.8, 2.2, 2.6 or sRGB, and 0-7 of
    12 linear ones, which 1.0 decoded 11-12 of).
    """

    name: str = "itf-registry"
    cost: float = 3.0
    uids: tuple[str, ...] | None = None
    blind_all: bool = False
    gamma: float = 2.2
    gammas: tuple[float, ...] = (2.2, 1.0)
    bins_per_tau: int = 4
    chord_fraction: float = 0.6
    min_rho: float = 0.5
    min_ratio: float = 2.0
    ratio_full: float = 4.0
    top_pairs: int = 48
    top_kernels: int = 2
    refine: int = 4
    stage2_max: int = 400
    exact: bool = True
    # envelope (_refine_envelope)
    envelope_degree: int = 2
    envelope_iter: int = 2
    min_overlap: float = 0.1
    # rim trimming (match_trimmed)
    edge_trim: float = 0.04
    blur_trim: float = 1.0
    pass2_excess: int = 12
    trim_factors: tuple[float, ...] = (1.2, 0.9, 1.5, 0.6)
    lit_level: float = 0.02
    lit_shift: int = 8
    min_kept: float = 0.35
    min_periods: float = 1.2
    span_full: int = 2
    hopeless_slack: float = 1.5
    early_refuse: float = 3.0
    # open set (_open_check)
    open_set: bool = True
    open_ratio: float = 1.5
    open_ratio_partial: float = 1.0
    open_max: int = 1500
    open_refit: int = 8
    partial_open_set: bool = True
    tentative_partial: bool = False
    partial_lookalikes_max: int = 16
    # partial views' evidence for the tracker to combine (partial_view)
    partial_evidence: bool = False
    evidence_scored: int = 384
    evidence_outsiders: int = 128
    evidence_lookalikes: int = 64
    evidence_refit: int = 4
    # stripe axis (decode)
    axis_retry: bool = True
    axis_retry_energy: float = 0.25
    default_unit_us: float = 100.0

    # ---- candidate templates ------------------------------------------------------------

    def _templates(self, uids: tuple[str, ...]) -> ComplexArray:
        """rfft (U, F) of every candidate's frame sampled at ``bins_per_tau`` (mean removed)."""
        idx = np.fromiter((int(u) for u in uids), dtype=np.intp, count=len(uids))
        return templates(idx, self.bins_per_tau)

    # ---- profile -------------------------------------------------------------------------

    def _prepare(self, values: FloatArray, tau_lines: float) -> tuple[FloatArray, bool]:
        # (clipped by maximum / minimum: np.clip's wrapper costs more than both; a -0.0 it
        # would have made +0.0 is +0.0 once raised to ``gamma``)
        p = np.maximum(np.asarray(values, dtype=np.float64), 0.0)
        np.minimum(p, 255.0, out=p)
        p /= 255.0
        y = p**self.gamma
        n = y.size
        full = n >= FRAME_TAU * tau_lines
        if full:  # divide by the brightness envelope (a quadratic over the lines)
            # least squares on the orthogonal basis 1, t, t^2 - mean(t^2) of the symmetric grid
            t = symmetric_grid(n)
            q = t * t
            q -= q.mean()
            env = t * (np.dot(t, y) / np.dot(t, t))
            env += y.mean()
            env += q * (np.dot(q, y) / np.dot(q, q))
            if env.min() > 1e-6:
                y /= self._refine_envelope(y, env, t, FRAME_TAU * tau_lines)
        y -= y.mean()
        return y, full

    def _refine_envelope(
        self, y: FloatArray, env: FloatArray, t: FloatArray, period: float
    ) -> FloatArray:
        """Correct the envelope ``env`` (n,) of the profile ``y`` (n,) without any code
        hypothesis: the code repeats every ``period`` lines, so two lines one period apart
        differ (in ``y / env``) only by the envelope's error. That error, ``1 + d1 t + d2 t^2``
        (``envelope_degree`` terms), is fitted by least squares on the deviations of
        ``y / env`` from its mean over the lines of the same code phase (1-line phase bins),
        ``envelope_iter`` times.

        A quadratic fitted to the profile itself also fits part of the code: heavy blur
        leaves only the code's lowest harmonics, whose period (55 tau) is comparable to the
        profile; dividing by that envelope distorts exactly what is left of the code (at
        K = 100 diagonal, correct reads lost their margin over lookalikes). Needs the profile
        to repeat over at least ``min_overlap`` of its lines; otherwise ``env`` is returned."""
        deg = self.envelope_degree
        n = y.size
        if deg <= 0 or self.envelope_iter <= 0 or period < 2:
            return env
        nbe = math.ceil(period)
        lines = np.arange(n, dtype=np.float64)
        phase = lines * (1.0 / period)
        np.floor(phase, out=phase)
        phase *= period
        np.subtract(lines, phase, out=phase)
        b = phase.astype(np.intp)
        np.minimum(b, nbe - 1, out=b)
        cnt = np.bincount(b, minlength=nbe)
        rep = np.flatnonzero(cnt[b] > 1)  # lines whose phase is seen again (the others
        if rep.size < self.min_overlap * n:  # deviate from their bin mean by nothing)
            return env
        b = b[rep]
        inv = 1.0 / np.maximum(cnt, 1)
        xf = np.empty((deg, n))  # t^1 .. t^deg on every line
        xf[0] = t
        for k in range(1, deg):
            np.multiply(xf[k - 1], t, out=xf[k])
        x = xf[:, rep]
        r = np.empty_like(x)  # ... minus their mean over the lines of the same phase bin
        for k in range(deg):
            bin_mean = np.asarray(np.bincount(b, weights=x[k], minlength=nbe), np.float64)
            bin_mean *= inv
            np.subtract(x[k], bin_mean[b], out=r[k])
        ev, vec = np.linalg.eigh(r @ r.T)
        if not ev[0] > 1e-9 * ev[-1]:
            return env
        solve = (vec / ev) @ vec.T  # the inverse normal matrix
        yr, er = y[rep], env[rep]
        for _ in range(self.envelope_iter):
            z = yr / er
            bin_mean = np.asarray(np.bincount(b, weights=z, minlength=nbe), np.float64)
            bin_mean *= inv
            dz = z - bin_mean[b]
            d = solve @ (r @ dz) / max(float(z.mean()), 1e-12)
            corr = d @ xf
            corr += 1.0
            if not corr.min() > 0.2:
                break
            env = env * corr
            er = env[rep]
        return env

    def _fold(self, y: FloatArray, tau_lines: float) -> _Fold:
        """Fold ``y`` (n,) onto the code period; the backward reading is the forward fold with
        its bins reversed (bin ``b`` read backwards is bin ``B - 1 - b``)."""
        nb = FRAME_TAU * self.bins_per_tau
        pos = np.arange(y.size, dtype=np.float64) * (self.bins_per_tau / tau_lines)
        b = np.minimum(np.mod(pos, nb).astype(np.intp), nb - 1)
        tot = np.bincount(b, weights=y, minlength=nb)
        cnt = np.bincount(b, minlength=nb)
        seen = cnt > 0
        n_seen = int(np.count_nonzero(seen))
        if n_seen == nb:  # every bin seen (the usual case): no masks needed
            mean = tot / cnt
            mean -= float(mean.sum()) / nb
        else:
            mean = np.where(seen, tot / np.maximum(cnt, 1), 0.0)
            mean[seen] -= float(mean[seen].sum()) / max(n_seen, 1)
        rows = np.empty((4, nb))
        rows[0] = mean
        rows[1] = mean[::-1]
        rows[2] = seen
        rows[3] = seen[::-1]
        spec = np.fft.rfft(rows, axis=1)
        syy = float(np.dot(mean, mean))
        conj = np.conj(spec)
        return _Fold(
            y_spec=spec[:2],
            w_spec=spec[2:],
            syy=np.array([syy, syy]),
            n=np.array([n_seen, n_seen], dtype=np.intp),
            full=n_seen == nb,
            y_conj=conj[:2],
            w_conj=conj[2:],
            n_lines=int(y.size),
        )

    # ---- scoring -------------------------------------------------------------------------

    def _score(
        self, fold: _Fold, m_spec: ComplexArray, dirs: NDArray[np.intp]
    ) -> tuple[FloatArray, NDArray[np.intp]]:
        """Best rho (P,) over phases and its phase bin (P,) for templates ``m_spec`` (P, F)
        against the fold in directions ``dirs`` (P,); exact for partial folds too."""
        nb = FRAME_TAU * self.bins_per_tau
        if m_spec.shape[0] == 0:
            return np.zeros(0), np.zeros(0, dtype=np.intp)
        prod = fold.y_conj[dirs]
        prod *= m_spec
        rho = np.fft.irfft(prod, nb, axis=1)  # the numerator, divided in place below
        if fold.full:  # the template's variance over a whole period (Parseval), phase-free
            wts = spec_weights(m_spec.shape[1], nb)
            power = np.square(m_spec.real)
            power += np.square(m_spec.imag)
            den = (power @ wts / nb)[:, None]
        else:
            m = np.fft.irfft(m_spec, nb, axis=1)
            m2 = np.fft.rfft(m * m, axis=1)
            cc = fold.w_conj[dirs]
            s1 = np.fft.irfft(cc * m_spec, nb, axis=1)
            s2 = np.fft.irfft(cc * m2, nb, axis=1)
            den = s2 - s1 * s1 / np.maximum(fold.n[dirs], 1)[:, None]
        rho /= np.sqrt(np.maximum(fold.syy[dirs][:, None] * den, 1e-18))
        return rho.max(axis=1), np.argmax(rho, axis=1)

    def _score_outsiders(self, fold: _Fold, m_spec: ComplexArray, floor: float) -> FloatArray:
        """Best rho over phases (2U,) of the templates ``m_spec`` (U, F) read both ways
        (forward rows first, as :meth:`_score` with the templates stacked twice). A whole
        fold is scored by :meth:`_score`. A partial fold's phase-dependent variance needs
        the template and its square back in time, shared by both directions here and in
        float32 (about 40 % of the float64 cost, where a partial view's outsider search
        scores its 1,500 candidates); rows within ``_SCORE32_MARGIN`` of ``floor`` or above
        are scored again in float64, so every comparison with ``floor`` is exact."""
        both = np.repeat(np.array([0, 1], dtype=np.intp), m_spec.shape[0])
        if fold.full or m_spec.shape[0] == 0:
            return self._score(fold, np.concatenate([m_spec, m_spec]), both)[0]
        nb = FRAME_TAU * self.bins_per_tau
        ms = m_spec.astype(np.complex64)
        m = np.fft.irfft(ms, nb, axis=1)
        m2 = np.fft.rfft(m * m, axis=1)
        rho = np.empty(2 * ms.shape[0], dtype=np.float64)
        for d in (0, 1):
            yc = fold.y_conj[d].astype(np.complex64)
            wc = fold.w_conj[d].astype(np.complex64)
            num = np.fft.irfft(ms * yc, nb, axis=1)
            s1 = np.fft.irfft(ms * wc, nb, axis=1)
            s2 = np.fft.irfft(m2 * wc, nb, axis=1)
            s1 *= s1
            s1 *= np.float32(1.0 / max(int(fold.n[d]), 1))
            s2 -= s1
            s2 *= np.float32(fold.syy[d])
            np.maximum(s2, np.float32(1e-18), out=s2)
            np.sqrt(s2, out=s2)
            num /= s2
            rho[d * ms.shape[0] : (d + 1) * ms.shape[0]] = num.max(axis=1)
        near = np.flatnonzero(rho > floor - _SCORE32_MARGIN)
        if near.size:
            exact = m_spec[near % ms.shape[0]].astype(np.complex128)
            rho[near] = self._score(fold, exact, near // ms.shape[0])[0]
        return rho

    def match_profile(
        self,
        values: FloatArray,
        uids: Sequence[str],
        tau_lines: float | Sequence[float],
        *,
        exposure_tau: float = 0.0,
    ) -> RegistryMatch | None:
        """Pick the UID among ``uids`` that best explains the profile ``values`` (n,).

        ``tau_lines`` the narrow element in lines, one value or one per candidate (candidates
        with equal tau are searched together). Returns None if there are no candidates or the
        profile is too short or flat; otherwise a :class:`RegistryMatch` whose ``uid`` is set
        only when the decision rule accepts it.
        """
        found = self._search(values, uids, tau_lines, exposure_tau)
        return self._decide(found, open_check=self.open_set) if found is not None else None

    def _search(
        self,
        values: FloatArray,
        uids: Sequence[str],
        tau_lines: float | Sequence[float],
        exposure_tau: float,
        hopeless: float = 0.0,
    ) -> _Search | None:
        """The scoring part of :meth:`match_profile` (no decision); with ``hopeless`` > 0 the
        search may stop early where the margin (``ratio``) cannot reach ``hopeless``: its
        best rho is then a lower bound, and it is ``stopped`` (no decision accepts it)."""
        cands = _valid_uids(tuple(uids))
        if not cands:
            return None
        groups = tau_groups(tau_lines, len(cands))
        results: list[tuple[float, int, bool, tuple[str, float], float, float]] = []
        folds: dict[float, _Fold] = {}
        scored = 0
        stopped = False
        for tau, idx in groups.items():
            if not tau > 0:
                continue
            sub = cands if len(idx) == len(cands) else tuple(cands[i] for i in idx)
            out = self._match_group(values, sub, tau, exposure_tau, hopeless)
            if out is None:
                continue
            rows, n_scored, folds[tau], stop = out
            scored += n_scored
            stopped |= stop
            for rho, j, rev, kern, phase in rows:
                results.append((rho, idx[j], rev, kern, phase, tau))
        if not results:
            return None
        results.sort(key=lambda r: -r[0])
        return _Search(cands, results, folds, scored, exposure_tau, stopped)

    def _decide(self, found: _Search, *, open_check: bool) -> RegistryMatch:
        """The decision rule of :meth:`match_profile` on a search's outcome; ``open_check``
        False skips the open-set check (an acceptance is then only provisional)."""
        cands, results = found.cands, found.results
        best = results[0]
        second = next((r for r in results if cands[r[1]] != cands[best[1]]), None)
        rho1 = best[0]
        rho2 = second[0] if second is not None else 0.0
        ratio = float((1.0 - max(rho2, 0.0) ** 2) / max(1.0 - rho1**2, 1e-9))
        kind, size = best[3]
        # a kernel refined past the family's largest size: the blur is not modelled
        ok = rho1 >= self.min_rho and ratio >= self.min_ratio and size <= _KERNEL_LIMIT[kind]
        ok = ok and not found.stopped
        ambiguous = False
        if ok and open_check and len(cands) < 10000:
            fold = found.folds[best[5]]
            unique = (
                fold.full
                or not self.partial_open_set
                or self._partial_unique(fold, int(cands[best[1]]), best, found.exposure_tau, rho1)
            )
            # A view only the registry decides is left to geometry (the pose confirms it or
            # leaves it out): no outsider search for it, which costs a partial view most.
            ambiguous = not unique and self.tentative_partial
            ok = ambiguous or (
                unique
                and self._open_check(fold, frozenset(cands), found.exposure_tau, best[3], rho1)
            )
        # (a scalar clipped in Python: np.clip's wrapper costs more than the decision)
        conf = min(max(float(np.log(ratio) / np.log(self.ratio_full)), 0.0), 1.0) if ok else 0.0
        return RegistryMatch(
            uid=cands[best[1]] if ok else None,
            best_uid=cands[best[1]],
            second_uid=cands[second[1]] if second is not None else None,
            rho=float(rho1),
            rho_second=float(rho2),
            ratio=ratio,
            confidence=conf,
            reversed=best[2],
            kernel=best[3],
            phase_tau=best[4],
            tau_lines=best[5],
            pairs_scored=found.scored,
            ambiguous=ambiguous,
        )

    def _partial_unique(
        self,
        fold: _Fold,
        uid: int,
        best: tuple[float, int, bool, tuple[str, float], float, float],
        exposure_tau: float,
        rho1: float,
    ) -> bool:
        """Open set on a partial fold: every UID whose code matches the candidate's over the
        tau seen (:func:`partial_lookalikes`; a view of 30 tau leaves dozens, of 45 usually
        none) must fit worse by ``open_ratio``, refitted at every kernel (what tells them
        apart is what the blur carries into the view's ends); more than
        ``partial_lookalikes_max`` of them: no decision."""
        others = partial_lookalikes(uid, best[4], best[2], fold.n_lines / best[5])
        if others is None or others.size > self.partial_lookalikes_max:
            return False
        if others.size == 0:
            return True
        lim = 1.0 - self.open_ratio * (1.0 - rho1 * rho1)
        thr = float(np.sqrt(lim)) if lim > 0 else 0.0
        return self._refit_rho(fold, others.tolist(), exposure_tau) <= thr

    def _open_check(
        self,
        fold: _Fold,
        cands: frozenset[str],
        exposure_tau: float,
        kernel: tuple[str, float],
        rho1: float,
    ) -> bool:
        """True if no UID *outside* ``cands`` explains the folded profile nearly as well as the
        best candidate (``rho1``) at its kernel: an outsider's residual ``1 - rho^2`` must
        exceed ``open_ratio`` x the candidate's (``open_ratio_partial`` for a partial fold).
        A lamp missing from the registry is then not mistaken for its closest registered
        lookalike: under heavy blur the model's own error can make a lookalike fit a little
        better than the true code (residual ratios up to 1.3 seen with the true lamp missing,
        defocus radius 40 and perpendicular K = 100), hence the margin."""
        ratio = self.open_ratio if fold.full else self.open_ratio_partial
        lim = 1.0 - ratio * (1.0 - rho1 * rho1)
        thr = float(np.sqrt(lim)) if lim > 0 else 0.0
        # The outsiders that fit best at the candidate's kernel are then fitted with the whole
        # kernel family: a blur kernel the candidate's fit chose can suit a lookalike better
        # than the true code, which then fits far better at its own kernel (issue 19's
        # crops, the true lamp missing: accepted lookalikes at rho 0.73-0.97 where the true
        # UID reached 0.92-0.996 at another kernel, box for disc). A partial fold's search
        # scores its ``open_max`` outsiders anyway: they are collected on the way.
        top: list[tuple[float, int]] = []
        gather = self.open_refit > 0 and not fold.full
        best, _ = self._outsider_search(fold, cands, exposure_tau, kernel, thr, first=True,
                                        collect=top if gather else None,
                                        n_collect=self.open_refit)  # fmt: skip
        if best > thr:
            return False
        if self.open_refit <= 0:
            return True
        if fold.full:
            self._outsider_search(fold, cands, exposure_tau, kernel, -1.0, collect=top,
                                  n_collect=self.open_refit)  # fmt: skip
        return not top or self._refit_rho(fold, [u for _, u in top], exposure_tau) <= thr

    def _refit_rho(self, fold: _Fold, uids: list[int], exposure_tau: float) -> float:
        """The best rho of the UIDs ``uids`` (indices) over the whole kernel family
        (:func:`_kernel_tables`), both directions, each then refined at its best kernel by
        the scales of pass 1's stage 3."""
        g = templates(np.asarray(uids, dtype=np.intp), self.bins_per_tau)  # (U, F) float64
        n_f = g.shape[1]
        expo = round(float(exposure_tau), 3)
        kspec, _, _, kinds, sizes = _kernel_tables(n_f, expo)
        n_k = kspec.shape[0]
        u = np.repeat(np.arange(len(uids)), 2 * n_k)  # rows of g
        j = np.tile(np.repeat(np.arange(n_k), 2), len(uids))
        d = np.tile(np.array([0, 1], dtype=np.intp), n_k * len(uids))
        rho, _ = self._score(fold, g[u] * kspec[j], d)
        per = rho.reshape(len(uids), 2 * n_k)
        best = per.argmax(axis=1)
        out = float(per.max())
        specs: list[FloatArray] = []
        eu: list[int] = []
        ed: list[int] = []
        for i, b in enumerate(best.tolist()):
            jj, dd = divmod(b, 2)
            if sizes[jj] <= 0:
                continue
            for sc in (0.9, 0.95, 1.05, 1.1):
                size = round(float(sizes[jj]) * sc, 4)
                specs.append(kernel_one(_KERNEL_KINDS[int(kinds[jj])], size, n_f, expo))
                eu.append(i)
                ed.append(dd)
        if specs:
            rho2, _ = self._score(fold, g[np.asarray(eu)] * np.asarray(specs),
                                  np.asarray(ed, dtype=np.intp))  # fmt: skip
            out = max(out, float(rho2.max()))
        return out

    def _outsider_search(
        self,
        fold: _Fold,
        cands: frozenset[str],
        exposure_tau: float,
        kernel: tuple[str, float],
        thr: float,
        *,
        first: bool = False,
        collect: list[tuple[float, int]] | None = None,
        n_collect: int = 0,
    ) -> tuple[float, int]:
        """The best rho of a UID outside ``cands`` at ``kernel`` where it exceeds ``thr``, and
        that UID (else ``thr`` and -1); ``first`` stops at the first one that does. Outsiders
        are scored in order of their phase-free bound (exact for a whole-period fold: scoring
        stops where the bound falls below the best so far); inf when more than ``open_max``
        outsiders might exceed ``thr`` (the profile says too little). ``collect``: filled with
        the ``n_collect`` best ``(rho, uid)`` above ``thr``, best first (scoring then stops
        where the bound falls below the last of them); with ``first`` too, the best of those
        scored on the way, whatever their rho."""
        allg = all_templates(self.bins_per_tau)
        n_f = allg.shape[1]
        nb = FRAME_TAU * self.bins_per_tau
        k = kernel_one(kernel[0], round(float(kernel[1]), 4), n_f, round(float(exposure_tau), 3))
        ya = np.abs(fold.y_spec[0])
        wts = spec_weights(n_f, nb)
        ynorm = np.sqrt(float(np.dot(ya * ya, wts)))
        # Phase-free bounds in three steps, each on fewer UIDs: on the low frequencies only
        # (float32; the rest bounded by Cauchy-Schwarz with every template's energy: tight
        # when blur leaves little else); then, if that keeps many (sharp profiles), on all
        # frequencies in float32 for every UID (one matrix-vector product, cheaper than
        # selecting rows); then exact (float64) for the UIDs left.
        ka = np.abs(k)
        aw, a2w, energy = _all_low(self.bins_per_tau, _OPEN_LOW)
        lo = aw.shape[1]
        tail = float(np.sqrt(np.dot(ya[lo:] ** 2, wts[lo:])) * ka[lo:].max(initial=0.0))
        tail *= float(np.sqrt(energy))
        num = aw @ (ya[:lo] * ka[:lo]).astype(np.float32)
        num += tail
        sq = a2w @ (k[:lo] * k[:lo]).astype(np.float32)
        np.maximum(sq, 1e-30, out=sq)
        den = np.sqrt(sq, out=sq) * ynorm
        den *= np.float32(thr * 0.999)
        cand_u = np.flatnonzero(num > den)
        partial: FloatArray | None = None  # the all-UID ordering of a partial fold
        if not fold.full or cand_u.size > _OPEN_SELECT:
            aw32, a2w32, _ = _all_magnitudes32(self.bins_per_tau)
            num = aw32 @ (ya * ka).astype(np.float32)
            den = np.sqrt(np.maximum(a2w32 @ (k * k).astype(np.float32), 1e-30)) * ynorm
            if not fold.full:  # not a bound for a partial fold: an ordering only
                partial = np.asarray(num / den, dtype=np.float64)
            cand_u = np.flatnonzero(num > den * np.float32(thr * 0.999))
        if fold.full and cand_u.size > self.open_max + len(cands):
            return float("inf"), -1  # (float32's margin aside) more than open_max to score
        inside = _inside_mask(cands)
        if partial is None:
            order, bound = self._exact_bounds(cand_u, inside, ya * ka, k * k, ynorm, thr)
        else:  # the bound does not hold for a partial fold: the best bounds only
            partial[inside] = -np.inf
            order = np.argpartition(-partial, self.open_max)[: self.open_max]
            order = order[np.argsort(-partial[order])]
            bound = partial[order]
        if order.size > self.open_max:
            return float("inf"), -1
        best, best_u = thr, -1
        for a in range(0, order.size, 128):
            u = order[a : a + 128].astype(np.intp)
            if collect is not None and not first:
                if fold.full and len(collect) >= n_collect and not bound[a] > collect[-1][0]:
                    break
            elif fold.full and not bound[a] > best:
                break
            uu = np.concatenate([u, u])
            rho = self._score_outsiders(fold, np.asarray(allg[u] * k, np.complex128), best)
            if collect is not None and rho.size:
                per_u = np.maximum(rho[: u.size], rho[u.size :])
                top = np.argsort(-per_u)[:n_collect]
                floor = -1.0 if first else thr  # (first: the search's own threshold is higher)
                collect.extend((float(per_u[i]), int(u[i])) for i in top if per_u[i] > floor)
                collect.sort(key=lambda r: -r[0])
                del collect[n_collect:]
            if rho.size and float(rho.max()) > best:
                i = int(np.argmax(rho))
                best, best_u = float(rho[i]), int(uu[i])
            if first and best > thr:
                break
        return best, best_u

    def _exact_bounds(
        self,
        cand_u: NDArray[np.intp],
        inside: NDArray[np.bool_],
        yk: FloatArray,
        k2: FloatArray,
        ynorm: float,
        thr: float,
    ) -> tuple[NDArray[np.intp], FloatArray]:
        """The outsiders among ``cand_u`` (increasing UIDs) whose exact phase-free bound
        (whole-period fold: ``yk = |Y| |K|``, ``k2 = K^2``) exceeds ``thr``, best first, and
        their bounds; the UIDs in the registry (``inside`` (10000,)) left out."""
        if cand_u.size == 0:
            return cand_u, np.zeros(0)
        # (the templates the outsiders are scored with: the bound holds for their rho)
        ga = np.abs(all_templates(self.bins_per_tau)[cand_u].astype(np.complex128))
        bw = ga * spec_weights(ga.shape[1], FRAME_TAU * self.bins_per_tau)  # |G| w
        ga *= bw  # |G|^2 w
        bound = (bw @ yk) / np.maximum(np.sqrt(ga @ k2) * ynorm, 1e-18)
        keep = (bound > thr) & ~inside[cand_u]
        order, bound = cand_u[keep], bound[keep]
        rank = np.argsort(-bound)
        return order[rank], bound[rank]

    def _match_group(
        self,
        values: FloatArray,
        cands: tuple[str, ...],
        tau: float,
        exposure_tau: float,
        hopeless: float = 0.0,
    ) -> tuple[list[tuple[float, int, bool, tuple[str, float], float]], int, _Fold, bool] | None:
        y, _ = self._prepare(values, tau)
        if y.size < 8 or not float(np.dot(y, y)) > 1e-12:
            return None
        nb = FRAME_TAU * self.bins_per_tau
        fold = self._fold(y, tau)
        if int(fold.n.min()) < 8 or float(fold.syy.min()) <= 1e-18:
            return None
        g, ga_w, _ = _registry_tables(cands, self.bins_per_tau)  # (U, F)
        n_f = g.shape[1]
        kspec, kabs_t, _, kinds, sizes = _kernel_tables(n_f, round(float(exposure_tau), 3))
        n_u = g.shape[0]
        # Phase-free bound on rho per (candidate, kernel): |Y| |G K| summed over frequencies.
        ya = np.abs(fold.y_spec[0])
        bound_num = ga_w @ (ya[:, None] * kabs_t)  # (U, J)
        norm_m = _template_norms(cands, self.bins_per_tau, round(float(exposure_tau), 3))
        ynorm = np.sqrt(float(np.dot(ya * ya, spec_weights(n_f, nb))))
        bound = bound_num / np.maximum(norm_m * ynorm, 1e-18)
        # Best so far per candidate: rho, direction, kernel (kind 0 box / 1 disc, size), phase.
        b_rho = np.full(n_u, -np.inf)
        b_dir = np.zeros(n_u, dtype=np.intp)
        b_kind = np.zeros(n_u, dtype=np.intp)
        b_size = np.zeros(n_u)
        b_phase = np.zeros(n_u)
        scored = 0
        stopped = False

        def run(
            u: NDArray[np.intp],
            spec: FloatArray,
            kind: NDArray[np.intp],
            size: FloatArray,
            d: NDArray[np.intp],
        ) -> FloatArray:
            nonlocal scored
            rho, ph = self._score(fold, g[u] * spec, d)
            scored += int(u.size)
            order = np.argsort(rho, kind="stable")  # ascending: the last write per u wins
            uo = u[order]
            keep = rho[order] > b_rho[uo]
            sel, uu = order[keep], uo[keep]
            b_rho[uu] = rho[sel]
            b_dir[uu] = d[sel]
            b_kind[uu] = kind[sel]
            b_size[uu] = size[sel]
            b_phase[uu] = ph[sel] / self.bins_per_tau
            return rho

        both = np.array([0, 1], dtype=np.intp)
        if fold.full and self.exact:
            # Branch and bound over (candidate, kernel) pairs, both directions: the bound is
            # an upper bound on rho for a whole-period fold, so pairs are scored in order of
            # their bound until no unscored pair can become the best, or the best other UID
            # beyond the point where the confidence saturates (the decision is then exact).
            flat = bound.ravel()
            order = np.argsort(-flat)
            pos, chunk = 0, self.top_pairs
            while pos < order.size:
                sel = order[pos : pos + chunk]
                if pos > 0:
                    srt = np.sort(b_rho[np.isfinite(b_rho)])[::-1]
                    r1 = float(srt[0]) if srt.size else -1.0
                    r2 = float(srt[1]) if srt.size > 1 else -1.0
                    sat = 1.0 - self.ratio_full * (1.0 - r1 * r1)
                    thr = max(r2, float(np.sqrt(sat)) if sat > 0 else -1.0)
                    sel = sel[flat[sel] > thr]
                    if sel.size == 0:
                        break
                    r1_max = max(r1, float(flat[sel[0]]))  # the best rho still possible
                    if hopeless > 0 and 1.0 - max(r2, 0.0) ** 2 < hopeless * (1.0 - r1_max**2):
                        stopped = True  # the margin cannot reach ``hopeless``: no decision
                        break
                pu, pj = np.divmod(sel, bound.shape[1])
                pu, pj = pu.astype(np.intp), pj.astype(np.intp)
                u1 = np.concatenate([pu, pu])
                j1 = np.concatenate([pj, pj])
                d1 = np.repeat(both, pu.size)
                run(u1, kspec[j1], kinds[j1], sizes[j1], d1)
                pos += chunk
                chunk = min(2 * chunk, 1024)
        else:
            # Stage 1: the pairs with the highest bound, both directions.
            order = np.argsort(-bound, axis=None)[: self.top_pairs]
            pu, pj = (np.asarray(a, dtype=np.intp) for a in np.unravel_index(order, bound.shape))
            u1 = np.concatenate([pu, pu])
            j1 = np.concatenate([pj, pj])
            d1 = np.repeat(np.array([0, 1], dtype=np.intp), pu.size)
            rho1 = run(u1, kspec[j1], kinds[j1], sizes[j1], d1)
            # Stage 2: every candidate at the best (kernel, direction) combinations.
            combos: list[tuple[int, int]] = []
            for t in np.argsort(-rho1):
                key = (int(j1[t]), int(d1[t]))
                if key not in combos:
                    combos.append(key)
                if len(combos) >= self.top_kernels:
                    break
            all_u = np.arange(n_u, dtype=np.intp)
            if n_u > self.stage2_max:  # many candidates (blind): those with the best bounds
                all_u = np.argsort(-bound.max(axis=1))[: self.stage2_max].astype(np.intp)
            n_s = all_u.size
            u2 = np.tile(all_u, len(combos))
            j2 = np.repeat(np.array([j for j, _ in combos], dtype=np.intp), n_s)
            d2 = np.repeat(np.array([d for _, d in combos], dtype=np.intp), n_s)
            run(u2, kspec[j2], kinds[j2], sizes[j2], d2)
        # Stage 3: the best few candidates with finely scaled kernels around their best
        # (a coarse then a fine step: a near-continuous blur-size search).
        expo_r = round(float(exposure_tau), 3)
        for scales in ((0.9, 0.95, 1.05, 1.1), (0.975, 1.025)):
            top = np.argsort(-b_rho)[: self.refine]
            refine = _refined_kernels(top.tolist(), b_rho[top].tolist(), b_kind[top].tolist(),
                                      b_size[top].tolist(), scales, n_f, expo_r)  # fmt: skip
            if refine is not None:
                eu_a, specs3, k3, s3 = refine
                run(eu_a, specs3, k3, s3, b_dir[eu_a])
        seen = np.flatnonzero(np.isfinite(b_rho))
        seen = seen[np.argsort(-b_rho[seen])][:4]  # the decision needs the best two UIDs
        rows = [
            (float(b_rho[u]), int(u), bool(b_dir[u]),
             (("box", "disc")[int(b_kind[u])], float(b_size[u])), float(b_phase[u]))
            for u in seen
        ]  # fmt: skip
        return rows, scored, fold, stopped

    # ---- Decoder protocol ----------------------------------------------------------------

    def candidates(self, context: DecodeContext) -> tuple[str, ...] | None:
        if context.uids is not None:
            return _sorted_uids(context.uids)
        if self.uids is not None:
            return tuple(self.uids)
        if self.blind_all:
            return tuple(f"{i:04d}" for i in range(10000))
        return None

    def tau_for(
        self, cands: Iterable[str], context: DecodeContext, values: FloatArray
    ) -> list[float] | None:
        """Narrow element in lines per candidate (row time and registry units), or from the
        profile's frame period when the row time is unknown."""
        units = context.unit_us or {}
        if context.row_time_us is not None and context.row_time_us > 0:
            if not units:
                return [self.default_unit_us / context.row_time_us] * len(tuple(cands))
            return [float(units.get(u, self.default_unit_us)) / context.row_time_us for u in cands]
        period = estimate_frame_period(values)
        if period is None:
            return None
        return [period / FRAME_TAU for _ in cands]

    def blur_lines(self, match: RegistryMatch) -> float:
        """The blur's extent across the stripes (lines) implied by a match's kernel: a box's
        width, or a projected disc's diameter."""
        kind, size = match.kernel
        return float(size * (1.0 if kind == "box" else 2.0) * match.tau_lines)

    def match_trimmed(
        self,
        values: FloatArray,
        cands: tuple[str, ...],
        context: DecodeContext,
    ) -> RegistryMatch | None:
        """Match a profile that spans the whole fitted disc (``margin`` 1), in two passes.

        Pass 1 drops ``edge_trim`` of the lines at either end (the rim). A blurred disc's rim
        is a ramp as wide as the blur, where the code is mixed with the dark background (not
        modelled). When pass 1's kernel says the blur (``blur_trim`` x its extent) reaches
        ``pass2_excess`` lines or more past the lines dropped, pass 1 only measures the blur
        and pass 2 decides on its own (a decision on pass 1's profile, rim included, once
        accepted a lookalike of a lamp missing from the registry); otherwise pass 1 decides.

        Pass 2 tries trims of ``trim_factors`` x that extent at either end, each also measured
        from the profile's lit extent (:meth:`lit_extent`) where that moves it by ``lit_shift``
        lines or more, keeping ``min_kept`` of the lines and, where the profile allows it,
        ``min_periods`` frame periods. The disc fitted to a heavily blurred lamp (hence the
        rim's place in the profile) is off by tens of lines on some crops, and too long a trim
        leaves too little of the repeat that fixes the envelope, so no single trim suits all.
        It decides on the trim whose best fit over *all* UIDs is best: the best candidate's,
        or an outsider's where one fits better (by the candidates' fit alone, with the true
        lamp missing, the trim that favours its registered lookalike most would win). The
        first ``span_full`` trims are searched in full (stopping early where the margin
        cannot reach ``min_ratio / hopeless_slack``), with the outsiders at the best
        candidate's kernel; the UIDs that fit best there are then fitted to every trim. Where
        an outsider's residual is ``early_refuse`` times smaller than every candidate's, it
        refuses at once.
        """
        found = self._pass1(values, cands, context)
        return self._pass2(values, found, cands, context) if found is not None else None

    def _pass1(
        self, values: FloatArray, cands: tuple[str, ...], context: DecodeContext
    ) -> _Search | None:
        n = values.size
        base = int(round(self.edge_trim * n))
        v1 = values[base : n - base] if n - 2 * base >= 16 else values
        return self._search_values(v1, cands, context)

    def _pass2(
        self, values: FloatArray, found: _Search, cands: tuple[str, ...], context: DecodeContext
    ) -> RegistryMatch:
        n = values.size
        base = int(round(self.edge_trim * n))
        res = self._decide(found, open_check=False)
        extent = self.blur_trim * self.blur_lines(res)
        keep = max(int(self.min_kept * n), 32)
        # keep min_periods frame periods where the profile allows it: fewer lines (a partial
        # fold) fit any smooth profile better, which would bias the choice of trim
        keep_periods = int(np.ceil(self.min_periods * FRAME_TAU * res.tau_lines))
        if n - 2 * (base + 4) >= keep_periods:
            keep = max(keep, keep_periods)
        max_trim = (n - keep) // 2
        if min(int(round(extent)), max_trim) < base + self.pass2_excess:
            return self._decide(found, open_check=self.open_set) if res.uid is not None else res
        i0, i1 = self.lit_extent(values) if self.lit_level > 0 else (0, n)
        spans: list[tuple[int, int]] = []
        # a blind search (thousands of candidates) is slow enough with one trim
        factors = self.trim_factors if len(cands) <= self.stage2_max else (1.0,)
        for f in factors:
            t = max(min(int(round(f * extent)), max_trim), base)
            lo, hi = max(t, i0 + t), min(n - t, i1 - t)
            shifted = hi - lo >= keep and max(lo - t, n - t - hi) >= self.lit_shift
            for span in ((t, n - t), (lo, hi)) if shifted else ((t, n - t),):
                if span not in spans:
                    spans.append(span)
        refused = replace(res, uid=None, confidence=0.0) if res.uid is not None else res
        if len(spans) == 1 or not (self.open_set and len(cands) < 10000):
            # no outsiders to consult (or one trim): the candidates' best fit chooses
            best: _Search | None = None
            for lo, hi in spans:
                f2 = self._search_values(values[lo:hi], cands, context)
                if f2 is not None and (best is None or f2.results[0][0] > best.results[0][0]):
                    best = f2
            return self._decide(best, open_check=self.open_set) if best is not None else refused
        # The trim whose best fit over *all* UIDs is best decides: by the candidates' fit
        # alone, with the true lamp missing, the trim that favours its registered lookalike
        # most would win. Full searches (candidates, then outsiders at the best candidate's
        # kernel) on the first ``span_full`` trims give the UIDs that fit best; every trim is
        # scored by how well those fit it (:meth:`_probe_fit`), and the best one decides
        # (searched in full if it was not).
        hopeless = self.min_ratio / self.hopeless_slack
        frozen = frozenset(cands)
        probe: list[tuple[int, tuple[str, float]]] = []
        full: dict[int, _Search] = {}
        tau, expo = res.tau_lines, found.exposure_tau
        for k in range(min(self.span_full, len(spans))):
            lo, hi = spans[k]
            f2 = self._search_values(values[lo:hi], cands, context, hopeless)
            if f2 is None:
                continue
            full[k] = f2
            rho, _, _, kern, _, tau = f2.results[0]
            expo = f2.exposure_tau
            probe += [(int(f2.cands[r[1]]), r[3]) for r in f2.results if r[5] == tau]
            out, out_uid = self._outsider_search(f2.folds[tau], frozen, expo, kern, rho)
            if np.isfinite(out) and out > rho:
                if 1.0 - rho * rho > self.early_refuse * (1.0 - out * out):
                    # an outsider fits far better than any candidate: no trim will do
                    return replace(self._decide(f2, open_check=False), uid=None,
                                   confidence=0.0)  # fmt: skip
                probe.append((out_uid, kern))
        if not full:
            return refused
        fits = [self._probe_fit(values[lo:hi], probe, tau, expo) for lo, hi in spans]
        k = int(np.argmax(fits))
        lo, hi = spans[k]
        best = full[k] if k in full else self._search_values(values[lo:hi], cands, context)
        return self._decide(best, open_check=self.open_set) if best is not None else refused

    def _probe_fit(
        self,
        values: FloatArray,
        probe: list[tuple[int, tuple[str, float]]],
        tau: float,
        exposure_tau: float,
    ) -> float:
        """The best rho over the UIDs ``probe`` ``(uid, kernel)``, each at its kernel scaled by
        0.95, 1 and 1.05, both directions; -1 for a profile too short or flat."""
        y, _ = self._prepare(values, tau)
        if y.size < 8 or not float(np.dot(y, y)) > 1e-12:
            return -1.0
        fold = self._fold(y, tau)
        if int(fold.n.min()) < 8 or float(fold.syy.min()) <= 1e-18:
            return -1.0
        g = templates(np.array([u for u, _ in probe], dtype=np.intp), self.bins_per_tau)
        expo = round(float(exposure_tau), 3)
        specs: list[ComplexArray] = []
        for row, (_, (kind, size)) in zip(g, probe, strict=True):
            for sc in (0.95, 1.0, 1.05):
                m = row * kernel_one(kind, round(float(size) * sc, 4), g.shape[1], expo)
                specs += [m, m]
        dirs = np.tile(np.array([0, 1], dtype=np.intp), len(specs) // 2)
        rho, _ = self._score(fold, np.asarray(specs), dirs)
        return float(rho.max()) if rho.size else -1.0

    def lit_extent(self, values: FloatArray) -> tuple[int, int]:
        """Lines ``[i0, i1)`` of a profile (n,) from its first to its last line brighter than
        ``lit_level`` x the upper quartile of its central half (linear units): an ellipse fitted
        too large to a heavily blurred disc adds background lines at either end, which the
        blur-based trim (measured from the ends) does not remove."""
        n = values.size
        if n < 16:
            return 0, n
        lin = (np.clip(np.asarray(values, dtype=np.float64), 0.0, 255.0) / 255.0) ** self.gamma
        ref = float(np.percentile(lin[n // 4 : n - n // 4], 75))
        above = lin > self.lit_level * ref
        if not above.any():
            return 0, n
        return int(np.argmax(above)), n - int(np.argmax(above[::-1]))

    def _code_energy(
        self, values: FloatArray, cands: tuple[str, ...], context: DecodeContext
    ) -> float:
        """Mean square of pass 1's profile once linearised and divided by its envelope
        (:meth:`_prepare`): what the code (and noise) adds to a smooth disc."""
        n = values.size
        base = int(round(self.edge_trim * n))
        v = values[base : n - base] if n - 2 * base >= 16 else values
        taus = self.tau_for(cands, context, v)
        if not taus or v.size < 8:
            return 0.0
        y, _ = self._prepare(v, tau_median(taus))
        return float(np.dot(y, y)) / y.size

    def _search_values(
        self,
        values: FloatArray,
        cands: tuple[str, ...],
        context: DecodeContext,
        hopeless: float = 0.0,
    ) -> _Search | None:
        taus = self.tau_for(cands, context, values)
        if taus is None:
            return None
        expo = 0.0
        if context.exposure_us is not None and context.row_time_us:
            expo = float(context.exposure_us) / (tau_median(taus) * context.row_time_us)
        return self._search(values, cands, taus, expo, hopeless)

    def _match_values(
        self, values: FloatArray, cands: tuple[str, ...], context: DecodeContext
    ) -> RegistryMatch | None:
        found = self._search_values(values, cands, context)
        return self._decide(found, open_check=self.open_set) if found is not None else None

    def decode(
        self, image: ImageArray, region: LampRegion, context: DecodeContext
    ) -> LampDecode | None:
        cands = self.candidates(context)
        if not cands:
            return None
        prof = stripe_profile(image, region, chord_fraction=self.chord_fraction, margin=1.0)
        other: list[FloatArray] = []  # the profile along the other axis, read once if needed

        def other_axis() -> FloatArray:
            if not other:
                axis: StripeAxis = "cols" if region.stripes_along == "rows" else "rows"
                alt = stripe_profile(image, replace(region, stripes_along=axis),
                                     chord_fraction=self.chord_fraction, margin=1.0)  # fmt: skip
                other.append(alt.values)
            return other[0]

        res = None
        res_gamma = self.gamma
        searched: dict[float, _Search] = {}  # pass 1 per gamma, for the view's evidence
        for gamma in self.gammas or (self.gamma,):
            dec = self if gamma == self.gamma else replace(self, gamma=gamma)
            kept: list[_Search] = []
            got = dec._decode_values(prof.values, other_axis, cands, context,
                                     kept if self.partial_evidence else None)  # fmt: skip
            if kept:
                searched[gamma] = kept[0]
            if got is None or got.uid is None:
                continue
            if res is None or not got.ambiguous:
                res = got  # an ambiguous first answer is kept unless a later gamma is unique
                res_gamma = gamma
            if not got.ambiguous:
                break
        view = None
        # (a firm answer from less than a period too: the tracker has its views confirm it)
        partial = res is None or prof.values.size < FRAME_TAU * res.tau_lines
        if self.partial_evidence and (res is None or res.uid is None or res.ambiguous or partial):
            view = self.view_evidence(prof.values, cands, context, first_gamma=res_gamma,
                                      searched=searched)  # fmt: skip
        if res is None or res.uid is None:
            if view is None:
                return None
            # no identity, only the view's evidence (flagged ambiguous: not an answer)
            return LampDecode(kind="itf", uid=None, frequency_hz=None, confidence=0.0,
                              decoder=self.name, tau_lines=view.tau_lines,
                              ambiguous=True, evidence=view)  # fmt: skip
        unit_us = res.tau_lines * context.row_time_us if context.row_time_us else None
        return LampDecode(
            kind="itf",
            uid=res.uid,
            frequency_hz=None,
            confidence=res.confidence,
            decoder=self.name,
            reversed=res.reversed,
            tau_lines=res.tau_lines,
            unit_us=unit_us,
            ambiguous=res.ambiguous,
            evidence=view,
        )

    def gather(
        self, image: ImageArray, region: LampRegion, context: DecodeContext
    ) -> LampDecode | None:
        """A partial view's evidence alone (no single-view decision: ``uid`` None, flagged
        ambiguous), for a lamp tracker that gathers the views of a lamp it already follows
        (:class:`app.positioning.decoding.tracking.LampTracker`, ``gather``); where the view
        is not partial, :meth:`decode`; None for a partial view without evidence."""
        cands = self.candidates(context)
        if not cands:
            return None
        prof = stripe_profile(image, region, chord_fraction=self.chord_fraction, margin=1.0)
        view = self.view_evidence(prof.values, cands, context)
        if view is None:
            taus = self.tau_for(cands, context, prof.values)
            if taus and prof.values.size < FRAME_TAU * tau_median(taus):
                return None  # still a partial view, but one that says nothing
            return self.decode(image, region, context)
        return LampDecode(kind="itf", uid=None, frequency_hz=None, confidence=0.0,
                          decoder=self.name, tau_lines=view.tau_lines, ambiguous=True,
                          evidence=view)  # fmt: skip

    def view_evidence(
        self,
        values: FloatArray,
        cands: tuple[str, ...],
        context: DecodeContext,
        *,
        first_gamma: float | None = None,
        searched: dict[float, _Search] | None = None,
    ) -> PartialView | None:
        """:meth:`partial_view` of a profile through ``first_gamma`` (default ``gamma``), then
        the other ``gammas`` in turn until one gives a view whose best fit reaches
        ``min_rho``; None if none does (or the profile shows a whole period). ``searched``:
        pass 1's search of this profile per gamma, where :meth:`decode` ran it already."""
        order = [first_gamma if first_gamma is not None else self.gamma]
        order += [g for g in self.gammas if g not in order]
        for gamma in order:
            dec = self if gamma == self.gamma else replace(self, gamma=gamma)
            found = searched.get(gamma) if searched else None
            view = dec.partial_view(values, cands, context, found=found)
            if view is not None and float(view.rho[view.best]) >= self.min_rho:
                return view
        return None

    def partial_view(
        self,
        values: FloatArray,
        cands: tuple[str, ...],
        context: DecodeContext,
        *,
        found: _Search | None = None,
    ) -> PartialView | None:
        """The evidence of one partial view (a profile spanning less than a code period) for
        :func:`app.positioning.decoding.partial.combine_views`: every candidate's best rho at
        the view's two best (kernel, direction) pairs (the best few candidates at their
        refined kernels), and the ``evidence_outsiders`` UIDs outside ``cands`` that fit best
        at the best candidate's kernel (the ``evidence_refit`` best of them refitted over the
        whole kernel family), with the fit every other outsider stays below. The profile is
        pass 1's (``edge_trim`` dropped at either end). None for a whole period in view, a
        profile too short or flat, or no row time (the tau must be known). ``found``: pass 1's
        search of this profile (:meth:`_pass1`), if already run."""
        if not cands or context.row_time_us is None:
            return None
        if found is None or found.cands != _valid_uids(tuple(cands)):
            found = self._pass1(values, cands, context)
        if found is None or not found.results:
            return None
        best = found.results[0]
        tau = best[5]
        fold = found.folds.get(tau)
        if fold is None or fold.full:
            return None
        idx = [i for i, t in enumerate(self.tau_for(cands, context, values) or []) if
               round(float(t), 6) == tau]  # fmt: skip
        if not idx:
            return None
        g, _, _ = _registry_tables(cands, self.bins_per_tau)
        n_f = g.shape[1]
        expo = round(float(found.exposure_tau), 3)
        combos: list[tuple[tuple[str, float], int]] = []
        for r in found.results:
            key = (r[3], int(r[2]))
            if key not in combos:
                combos.append(key)
            if len(combos) >= 2:
                break
        specs = [kernel_one(k[0], round(float(k[1]), 4), n_f, expo) for k, _ in combos]
        u = np.asarray(idx, dtype=np.intp)
        rows = np.concatenate([g[u] * s for s in specs])
        dirs = np.concatenate([np.full(u.size, d, dtype=np.intp) for _, d in combos])
        rho_all, _ = self._score(fold, rows, dirs)
        rho = np.full(len(cands), -1.0)
        rho[u] = rho_all.reshape(len(combos), u.size).max(axis=0)
        for r in found.results:  # the refined fits of the best few
            rho[r[1]] = max(rho[r[1]], r[0])
        top: list[tuple[float, int]] = []
        # the outsiders with the best phase-free ordering, ``evidence_scored`` of them (a
        # partial fold's search scores ``open_max``: 20 ms a view)
        searcher = self if self.open_max == self.evidence_scored else replace(
            self, open_max=self.evidence_scored)  # fmt: skip
        searcher._outsider_search(fold, frozenset(cands), found.exposure_tau, best[3], -1.0,
                                  collect=top, n_collect=self.evidence_outsiders)  # fmt: skip
        floor = top[-1][0] if len(top) >= self.evidence_outsiders else -1.0
        if not top:
            floor = 1.0  # nothing scored: every outsider may fit
        # the outsiders whose code matches the best candidate's over the tau seen, exactly
        # (what a lamp missing from the registry most likely is), scored too
        like = partial_lookalikes(int(cands[best[1]]), best[4], best[2], fold.n_lines / tau)
        have = {u for _, u in top}
        inside = _inside_mask(frozenset(cands))
        extra = [int(x) for x in (like if like is not None else [])[: self.evidence_lookalikes]
                 if not inside[int(x)] and int(x) not in have]  # fmt: skip
        if extra:
            ke = kernel_one(best[3][0], round(float(best[3][1]), 4), n_f, expo)
            ge = templates(np.asarray(extra + extra, dtype=np.intp), self.bins_per_tau) * ke
            re, _ = self._score(fold, ge, np.repeat(np.array([0, 1], dtype=np.intp), len(extra)))
            re2 = np.maximum(re[: len(extra)], re[len(extra) :])
            top += [(float(r), u) for r, u in zip(re2.tolist(), extra, strict=True)]
            top.sort(key=lambda t: -t[0])
        out_u = np.array([t[1] for t in top], dtype=np.int64)
        out_r = np.array([t[0] for t in top], dtype=np.float64)
        n_refit = min(self.evidence_refit, out_u.size)
        if n_refit:
            out_r[:n_refit] = np.maximum(
                out_r[:n_refit], self.refit_each(fold, out_u[:n_refit].tolist(), found.exposure_tau)
            )
        srt = np.argsort(-out_r)
        return PartialView(
            cands=cands,
            rho=rho.astype(np.float32),
            out_uids=out_u[srt].astype(np.int16),
            out_rho=out_r[srt].astype(np.float32),
            floor=floor,
            seen_tau=fold.n_lines / tau,
            best=int(best[1]),
            reversed_=bool(best[2]),
            tau_lines=float(tau),
            rescore=functools.partial(self.fit_at, fold, best[3], found.exposure_tau),
            lookalikes=functools.partial(
                self.view_lookalikes, fold, best[3], found.exposure_tau, fold.n_lines / tau
            ),  # fmt: skip
        )

    def view_lookalikes(
        self,
        fold: _Fold,
        kernel: tuple[str, float],
        exposure_tau: float,
        seen_tau: float,
        uid: int,
    ) -> NDArray[np.intp] | None:
        """:func:`partial_lookalikes` of ``uid`` (an index) on a partial view, at ``uid``'s
        best phase and direction there (at ``kernel``); None if the view sees no whole tau."""
        g = templates(np.array([uid, uid], dtype=np.intp), self.bins_per_tau)
        k = kernel_one(kernel[0], round(float(kernel[1]), 4), g.shape[1],
                       round(float(exposure_tau), 3))  # fmt: skip
        rho, ph = self._score(fold, g * k, np.array([0, 1], dtype=np.intp))
        d = int(np.argmax(rho))
        return partial_lookalikes(uid, float(ph[d]) / self.bins_per_tau, bool(d), seen_tau)

    def fit_at(
        self, fold: _Fold, kernel: tuple[str, float], exposure_tau: float, uids: NDArray[np.int64]
    ) -> FloatArray:
        """The best rho (len(uids),) of each UID (indices) on a fold at ``kernel``, over
        phases and both directions."""
        if len(uids) == 0:
            return np.zeros(0)
        g = templates(np.asarray(uids, dtype=np.intp), self.bins_per_tau)
        k = kernel_one(kernel[0], round(float(kernel[1]), 4), g.shape[1],
                       round(float(exposure_tau), 3))  # fmt: skip
        n = g.shape[0]
        rho, _ = self._score(fold, np.concatenate([g * k, g * k]),
                             np.repeat(np.array([0, 1], dtype=np.intp), n))  # fmt: skip
        return np.asarray(np.maximum(rho[:n], rho[n:]), dtype=np.float64)

    def refit_each(self, fold: _Fold, uids: list[int], exposure_tau: float) -> FloatArray:
        """Each of the UIDs ``uids``' (indices) best rho (len(uids),) over the whole kernel
        family, both directions (:meth:`_refit_rho` gives only their maximum)."""
        if not uids:
            return np.zeros(0)
        g = templates(np.asarray(uids, dtype=np.intp), self.bins_per_tau)
        kspec = _kernel_tables(g.shape[1], round(float(exposure_tau), 3))[0]
        n_k = kspec.shape[0]
        u = np.repeat(np.arange(len(uids)), 2 * n_k)
        j = np.tile(np.repeat(np.arange(n_k), 2), len(uids))
        d = np.tile(np.array([0, 1], dtype=np.intp), n_k * len(uids))
        rho, _ = self._score(fold, g[u] * kspec[j], d)
        return np.asarray(rho.reshape(len(uids), 2 * n_k).max(axis=1), dtype=np.float64)

    def _decode_values(
        self,
        values: FloatArray,
        other_axis: Callable[[], FloatArray],
        cands: tuple[str, ...],
        context: DecodeContext,
        keep: list[_Search] | None = None,
    ) -> RegistryMatch | None:
        """:meth:`decode` of one profile through this decoder's ``gamma``: passes 1 and 2, and
        the other axis's profile (``other_axis()``) where this one gives no answer; ``keep``:
        given, pass 1's search of ``values`` is appended to it."""
        found = self._pass1(values, cands, context)
        if keep is not None and found is not None:
            keep.append(found)
        res = self._pass2(values, found, cands, context) if found is not None else None
        if self.axis_retry and (res is None or res.uid is None):
            # The region's stripe axis comes from local grey-level steps, which heavy blur
            # across the stripes flattens below the noise (perpendicular K = 100: a third of
            # the crops read along the wrong axis). A profile that gives no answer is read
            # along the other axis too when that one shows comparable code energy (profile
            # variance left by the envelope; along the stripes it is tens of times less),
            # and goes on if its pass 1 fits better.
            alt = other_axis()
            if self._code_energy(alt, cands, context) >= self.axis_retry_energy * (
                self._code_energy(values, cands, context)
            ):
                found_alt = self._pass1(alt, cands, context)
                if found_alt is not None and (
                    found is None or found_alt.results[0][0] > found.results[0][0]
                ):
                    res = self._pass2(alt, found_alt, cands, context)
        return res
