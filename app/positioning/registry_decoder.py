"""Registry-constrained ITF decoding: the most likely candidate UID for a blurred stripe profile.

When the lamps that may be in view are known (the registry), decoding is a classification among
their UIDs, which survives blur that destroys the run lengths a self-clocked decoder needs:

1. Profile: :func:`app.positioning.decode.stripe_profile` (mean grey level per sensor line over
   the central chord of the disc), linearised with ``gamma``, divided by a quadratic brightness
   envelope when at least one whole frame is in view, and centred.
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
   ``min_rho``;
   confidence ``= clip(log(r) / log(ratio_full), 0, 1)``. An ambiguous profile gives no result
   rather than a guess.

Conventions: lines as in :mod:`app.positioning.decode` (image rows for row stripes, columns
for column stripes; a code read against increasing line order is ``reversed``); timings in
microseconds; kernel sizes and phases in tau; pure numpy.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from app.positioning.decode import DecodeContext, ImageArray, LampDecode, stripe_profile
from app.positioning.itf import DIGIT_PATTERNS, FRAME_ELEMENTS, FRAME_TAU, validate_uid
from app.positioning.roi import LampRegion

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]
Float32Array = NDArray[np.float32]

#: Box kernel widths (tau): motion blur projected onto the profile axis (0 = no blur).
BOX_WIDTHS_TAU: tuple[float, ...] = (
    0.0, 0.6, 1.2, 1.8, 2.5, 3.2, 4.0, 5.0, 6.0, 7.2, 8.5, 10.0, 11.5, 13.0, 15.0, 17.0, 19.5,
)  # fmt: skip
#: Projected-disc kernel radii (tau): defocus.
DISC_RADII_TAU: tuple[float, ...] = (0.8, 1.3, 1.9, 2.6, 3.4, 4.3, 5.3, 6.4, 7.6)


@functools.lru_cache(maxsize=1)
def _all_tau_levels() -> NDArray[np.float64]:
    """ON (1) / OFF (0) level of every tau of one frame for all 10,000 UIDs, (10000, 55),
    in emission order (row ``i`` is UID ``f"{i:04d}"``)."""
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
    t = np.arange(FRAME_TAU)
    elem = (ends[:, None, :] <= t[None, :, None]).sum(axis=2)  # element index of each tau
    return np.asarray(elem % 2 == 0, dtype=np.float64)  # even elements are bars


@functools.lru_cache(maxsize=4)
def _all_templates(bins_per_tau: int) -> ComplexArray:
    """rfft (10000, F) of every UID's frame sampled at ``bins_per_tau`` bins per tau, mean
    removed."""
    wave = np.repeat(_all_tau_levels(), bins_per_tau, axis=1)
    spec = np.fft.rfft(wave, axis=1)
    spec[:, 0] = 0.0
    return np.asarray(spec, dtype=np.complex128)


@functools.lru_cache(maxsize=32)
def _kernel_spectra(
    n_freqs: int, exposure_tau: float, scales: tuple[float, ...] = (1.0,)
) -> tuple[FloatArray, list[tuple[str, float]]]:
    """Real spectra (J, F) of the kernel family at ``k / 55`` cycles per tau (k < n_freqs),
    each times the exposure box, every size times each of ``scales``; labels
    ``(kind, size_tau)``."""
    freqs = np.arange(n_freqs) / FRAME_TAU
    specs: list[FloatArray] = []
    labels: list[tuple[str, float]] = []
    expo = np.sinc(freqs * exposure_tau)
    for w0 in BOX_WIDTHS_TAU:
        for sc in scales if w0 > 0 else (1.0,):
            specs.append(np.sinc(freqs * w0 * sc) * expo)
            labels.append(("box", w0 * sc))
    y = np.linspace(-1.0, 1.0, 801)
    weight = np.sqrt(np.clip(1.0 - y * y, 0.0, None))
    weight /= weight.sum()
    for r0 in DISC_RADII_TAU:
        for sc in scales:
            r = r0 * sc
            spec = (weight[None, :] * np.cos(2.0 * np.pi * freqs[:, None] * r * y[None, :])).sum(1)
            specs.append(spec * expo)
            labels.append(("disc", r))
    return np.asarray(specs, dtype=np.float64), labels


@functools.lru_cache(maxsize=512)
def _kernel_one(kind: str, size: float, n_freqs: int, exposure_tau: float) -> FloatArray:
    """Spectrum (F,) of one kernel (``"box"`` width or ``"disc"`` radius, tau)."""
    freqs = np.arange(n_freqs) / FRAME_TAU
    expo = np.sinc(freqs * exposure_tau)
    if kind == "box":
        return np.asarray(np.sinc(freqs * size) * expo, dtype=np.float64)
    y = np.linspace(-1.0, 1.0, 401)
    weight = np.sqrt(np.clip(1.0 - y * y, 0.0, None))
    weight /= weight.sum()
    spec = (weight[None, :] * np.cos(2.0 * np.pi * freqs[:, None] * size * y[None, :])).sum(1)
    return np.asarray(spec * expo, dtype=np.float64)


@functools.lru_cache(maxsize=8)
def _spec_weights(n_freqs: int, n_bins: int) -> FloatArray:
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
    g = np.ascontiguousarray(_all_templates(bins_per_tau)[idx])
    w = _spec_weights(g.shape[1], FRAME_TAU * bins_per_tau)
    ga = np.abs(g)
    return g, ga * w, ga * ga * w


@functools.lru_cache(maxsize=2)
def _all_magnitudes(bins_per_tau: int) -> tuple[FloatArray, FloatArray]:
    """``|G| w`` and ``|G|^2 w`` (10000, F) of every UID's template (see
    :func:`_registry_tables`), cached."""
    return _registry_tables(tuple(f"{i:04d}" for i in range(10000)), bins_per_tau)[1:]


_OPEN_LOW = 40  # frequencies of the open-set prefilter


@functools.lru_cache(maxsize=2)
def _all_low(bins_per_tau: int, n_low: int) -> tuple[Float32Array, Float32Array, float]:
    """The first ``n_low`` frequencies of :func:`_all_magnitudes` as float32, and the largest
    template energy ``max sum |G|^2 w`` (all UIDs have 24 ON tau of 55: nearly equal)."""
    aw, a2w = _all_magnitudes(bins_per_tau)
    return (np.ascontiguousarray(aw[:, :n_low], dtype=np.float32),
            np.ascontiguousarray(a2w[:, :n_low], dtype=np.float32),
            float(a2w.sum(axis=1).max()))  # fmt: skip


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


@functools.lru_cache(maxsize=64)
def _valid_uids(uids: tuple[str, ...]) -> tuple[str, ...]:
    return tuple(validate_uid(u) for u in uids)


@functools.lru_cache(maxsize=64)
def _sorted_uids(uids: frozenset[str]) -> tuple[str, ...]:
    return tuple(sorted(uids))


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


@dataclass
class _Fold:
    """The profile folded onto the code period: per-bin means (mean over the seen bins
    removed) and a mask of seen bins, as rfft spectra (2, F) for both reading directions."""

    y_spec: ComplexArray
    w_spec: ComplexArray
    syy: FloatArray  # (2,)
    n: NDArray[np.intp]  # (2,) bins seen
    full: bool  # every bin seen (both directions)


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
    """Decoder (see :class:`app.positioning.decode.Decoder`) constrained to known UIDs.

    Candidates come from ``context.uids`` (the registry); with none there, from ``uids`` given
    here; with neither, and ``blind_all``, from all 10,000 UIDs (a blind matched-filter decoder,
    slower); else no result. ``context.unit_us`` gives each candidate's tau.
    """

    name: str = "itf-registry"
    cost: float = 3.0
    uids: tuple[str, ...] | None = None
    blind_all: bool = False
    gamma: float = 2.2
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
    edge_trim: float = 0.04
    blur_trim: float = 0.8
    min_kept: float = 0.35
    open_set: bool = True
    open_ratio: float = 1.0
    open_max: int = 1500
    default_unit_us: float = 100.0

    # ---- candidate templates ------------------------------------------------------------

    def _templates(self, uids: tuple[str, ...]) -> ComplexArray:
        """rfft (U, F) of every candidate's frame sampled at ``bins_per_tau`` (mean removed)."""
        idx = np.fromiter((int(u) for u in uids), dtype=np.intp, count=len(uids))
        return np.asarray(_all_templates(self.bins_per_tau)[idx])

    # ---- profile -------------------------------------------------------------------------

    def _prepare(self, values: FloatArray, tau_lines: float) -> tuple[FloatArray, bool]:
        p = np.clip(np.asarray(values, dtype=np.float64), 0.0, 255.0) / 255.0
        y = p**self.gamma
        n = y.size
        full = n >= FRAME_TAU * tau_lines
        if full:  # divide by the brightness envelope (a quadratic over the lines)
            # least squares on the orthogonal basis 1, t, t^2 - mean(t^2) of the symmetric grid
            t = np.linspace(-1.0, 1.0, n)
            q = t * t
            q -= q.mean()
            env = y.mean() + t * (np.dot(t, y) / np.dot(t, t)) + q * (np.dot(q, y) / np.dot(q, q))
            if np.all(env > 1e-6):
                y = y / env
        return y - y.mean(), full

    def _fold(self, y: FloatArray, tau_lines: float) -> _Fold:
        """Fold ``y`` (n,) onto the code period; the backward reading is the forward fold with
        its bins reversed (bin ``b`` read backwards is bin ``B - 1 - b``)."""
        nb = FRAME_TAU * self.bins_per_tau
        pos = np.arange(y.size, dtype=np.float64) * (self.bins_per_tau / tau_lines)
        b = np.minimum(np.mod(pos, nb).astype(np.intp), nb - 1)
        tot = np.bincount(b, weights=y, minlength=nb)
        cnt = np.bincount(b, minlength=nb)
        seen = cnt > 0
        mean = np.where(seen, tot / np.maximum(cnt, 1), 0.0)
        n_seen = int(seen.sum())
        mean[seen] -= float(mean[seen].sum()) / max(n_seen, 1)
        rows = np.empty((4, nb))
        rows[0] = mean
        rows[1] = mean[::-1]
        rows[2] = seen
        rows[3] = seen[::-1]
        spec = np.fft.rfft(rows, axis=1)
        syy = float(np.dot(mean, mean))
        return _Fold(
            y_spec=spec[:2],
            w_spec=spec[2:],
            syy=np.array([syy, syy]),
            n=np.array([n_seen, n_seen], dtype=np.intp),
            full=n_seen == nb,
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
        num = np.fft.irfft(np.conj(fold.y_spec[dirs]) * m_spec, nb, axis=1)
        if fold.full:  # the template's variance over a whole period (Parseval), phase-free
            wts = _spec_weights(m_spec.shape[1], nb)
            var = (m_spec.real**2 + m_spec.imag**2) @ wts / nb
            den = var[:, None]
        else:
            m = np.fft.irfft(m_spec, nb, axis=1)
            m2 = np.fft.rfft(m * m, axis=1)
            cc = np.conj(fold.w_spec[dirs])
            s1 = np.fft.irfft(cc * m_spec, nb, axis=1)
            s2 = np.fft.irfft(cc * m2, nb, axis=1)
            den = s2 - s1 * s1 / np.maximum(fold.n[dirs], 1)[:, None]
        rho = num / np.sqrt(np.maximum(fold.syy[dirs][:, None] * den, 1e-18))
        best = np.argmax(rho, axis=1)
        return rho[np.arange(rho.shape[0]), best], best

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
        cands = _valid_uids(tuple(uids))
        if not cands:
            return None
        taus = np.broadcast_to(np.asarray(tau_lines, dtype=np.float64), (len(cands),))
        groups: dict[float, list[int]] = {}
        if float(np.ptp(taus)) == 0.0:  # one unit for the whole registry (the usual case)
            groups[round(float(taus[0]), 6)] = list(range(len(cands)))
        else:
            for i, t in enumerate(taus.tolist()):
                groups.setdefault(round(t, 6), []).append(i)
        results: list[tuple[float, int, bool, tuple[str, float], float, float]] = []
        folds: dict[float, _Fold] = {}
        scored = 0
        for tau, idx in groups.items():
            if not tau > 0:
                continue
            sub = cands if len(idx) == len(cands) else tuple(cands[i] for i in idx)
            out = self._match_group(values, sub, tau, exposure_tau)
            if out is None:
                continue
            rows, n_scored, folds[tau] = out
            scored += n_scored
            for rho, j, rev, kern, phase in rows:
                results.append((rho, idx[j], rev, kern, phase, tau))
        if not results:
            return None
        results.sort(key=lambda r: -r[0])
        best = results[0]
        second = next((r for r in results if cands[r[1]] != cands[best[1]]), None)
        rho1 = best[0]
        rho2 = second[0] if second is not None else 0.0
        ratio = float((1.0 - max(rho2, 0.0) ** 2) / max(1.0 - rho1**2, 1e-9))
        ok = rho1 >= self.min_rho and ratio >= self.min_ratio
        if ok and self.open_set and len(cands) < 10000:
            ok = self._open_check(folds[best[5]], frozenset(cands), exposure_tau, best[3], rho1)
        conf = float(np.clip(np.log(ratio) / np.log(self.ratio_full), 0.0, 1.0)) if ok else 0.0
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
            pairs_scored=scored,
        )

    def _open_check(
        self,
        fold: _Fold,
        cands: frozenset[str],
        exposure_tau: float,
        kernel: tuple[str, float],
        rho1: float,
    ) -> bool:
        """True if no UID *outside* ``cands`` explains the folded profile better than the best
        candidate (``rho1``) at its kernel, within ``open_ratio``: a lamp missing from the
        registry is then not mistaken for its closest registered lookalike. Outsiders are
        scored in order of their phase-free bound (exact for a whole-period fold) and the
        check stops at the first one that wins."""
        allg = _all_templates(self.bins_per_tau)
        n_f = allg.shape[1]
        nb = FRAME_TAU * self.bins_per_tau
        k = _kernel_one(kernel[0], round(float(kernel[1]), 4), n_f, round(float(exposure_tau), 3))
        ya = np.abs(fold.y_spec[0])
        wts = _spec_weights(n_f, nb)
        ynorm = np.sqrt(float(np.dot(ya * ya, wts)))
        lim = 1.0 - self.open_ratio * (1.0 - rho1 * rho1)
        thr = float(np.sqrt(lim)) if lim > 0 else 0.0
        aw, a2w, energy = _all_low(self.bins_per_tau, _OPEN_LOW)
        lo = aw.shape[1]
        # Prefilter on the low frequencies (float32): an upper bound on the full bound, the
        # high-frequency part bounded by Cauchy-Schwarz with every template's energy.
        ka = np.abs(k)
        tail = float(np.sqrt(np.dot(ya[lo:] ** 2, wts[lo:])) * ka[lo:].max(initial=0.0))
        tail *= float(np.sqrt(energy))
        num = aw @ (ya[:lo] * ka[:lo]).astype(np.float32)
        den = np.sqrt(np.maximum(a2w @ (k[:lo] * k[:lo]).astype(np.float32), 1e-30)) * ynorm
        pre = (num + tail) / den
        cand_u = np.flatnonzero(pre > thr * 0.999) if fold.full else np.arange(10000)
        bw, b2w = _all_magnitudes(self.bins_per_tau)
        bound = np.full(10000, -np.inf)
        if cand_u.size:
            bound[cand_u] = (bw[cand_u] @ (ya * ka)) / np.maximum(
                np.sqrt(b2w[cand_u] @ (k * k)) * ynorm, 1e-18
            )
        inside = np.fromiter((int(u) for u in cands), dtype=np.intp, count=len(cands))
        bound[inside] = -np.inf
        if fold.full:
            order = np.flatnonzero(bound > thr)
            order = order[np.argsort(-bound[order])]
        else:  # the bound does not hold for a partial fold: the best bounds only
            order = np.argsort(-bound)[: self.open_max]
        if order.size > self.open_max:
            return False  # too many plausible outsiders: the profile says too little
        both = np.array([0, 1], dtype=np.intp)
        for a in range(0, order.size, 128):
            u = order[a : a + 128].astype(np.intp)
            uu = np.concatenate([u, u])
            rho, _ = self._score(fold, allg[uu] * k, np.repeat(both, u.size))
            if rho.size and float(rho.max()) > thr:
                return False
        return True

    def _match_group(
        self, values: FloatArray, cands: tuple[str, ...], tau: float, exposure_tau: float
    ) -> tuple[list[tuple[float, int, bool, tuple[str, float], float]], int, _Fold] | None:
        y, _ = self._prepare(values, tau)
        if y.size < 8 or not float(np.dot(y, y)) > 1e-12:
            return None
        nb = FRAME_TAU * self.bins_per_tau
        fold = self._fold(y, tau)
        if int(fold.n.min()) < 8 or float(fold.syy.min()) <= 1e-18:
            return None
        g, ga_w, ga2_w = _registry_tables(cands, self.bins_per_tau)  # (U, F)
        n_f = g.shape[1]
        kspec, kabs_t, k2_t, kinds, sizes = _kernel_tables(n_f, round(float(exposure_tau), 3))
        n_u = g.shape[0]
        # Phase-free bound on rho per (candidate, kernel): |Y| |G K| summed over frequencies.
        ya = np.abs(fold.y_spec[0])
        bound_num = ga_w @ (ya[:, None] * kabs_t)  # (U, J)
        norm_m = np.sqrt(ga2_w @ k2_t)  # (U, J)
        ynorm = np.sqrt(float(np.dot(ya * ya, _spec_weights(n_f, nb))))
        bound = bound_num / np.maximum(norm_m * ynorm, 1e-18)
        # Best so far per candidate: rho, direction, kernel (kind 0 box / 1 disc, size), phase.
        b_rho = np.full(n_u, -np.inf)
        b_dir = np.zeros(n_u, dtype=np.intp)
        b_kind = np.zeros(n_u, dtype=np.intp)
        b_size = np.zeros(n_u)
        b_phase = np.zeros(n_u)
        scored = 0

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
            eu: list[int] = []
            specs3: list[FloatArray] = []
            k3: list[int] = []
            s3: list[float] = []
            for u in top:
                size = float(b_size[u])
                if size <= 0 or not np.isfinite(b_rho[u]):
                    continue
                for sc in scales:
                    eu.append(int(u))
                    k3.append(int(b_kind[u]))
                    s3.append(size * sc)
                    specs3.append(
                        _kernel_one(("box", "disc")[int(b_kind[u])], round(size * sc, 4), n_f,
                                    expo_r)
                    )  # fmt: skip
            if eu:
                eu_a = np.asarray(eu, dtype=np.intp)
                run(eu_a, np.asarray(specs3), np.asarray(k3, dtype=np.intp), np.asarray(s3),
                    b_dir[eu_a].copy())  # fmt: skip
        seen = np.flatnonzero(np.isfinite(b_rho))
        seen = seen[np.argsort(-b_rho[seen])][:4]  # the decision needs the best two UIDs
        rows = [
            (float(b_rho[u]), int(u), bool(b_dir[u]),
             (("box", "disc")[int(b_kind[u])], float(b_size[u])), float(b_phase[u]))
            for u in seen
        ]  # fmt: skip
        return rows, scored, fold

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
        modelled); so when pass 1 does not decide and its kernel says the blur spans more
        lines than were dropped, pass 2 drops ``blur_trim`` x that extent at either end and
        matches again. Pass 2's answer stands on its own (its profile is the better model).
        """
        n = values.size
        base = int(round(self.edge_trim * n))
        v1 = values[base : n - base] if n - 2 * base >= 16 else values
        res = self._match_values(v1, cands, context)
        if res is None or res.uid is not None:
            return res
        trim = int(round(self.blur_trim * self.blur_lines(res)))
        if trim < base + 4:
            return res
        trim = min(trim, (n - max(int(self.min_kept * n), 32)) // 2)
        if trim < base + 4:
            return res
        res2 = self._match_values(values[trim : n - trim], cands, context)
        return res2 if res2 is not None else res

    def _match_values(
        self, values: FloatArray, cands: tuple[str, ...], context: DecodeContext
    ) -> RegistryMatch | None:
        taus = self.tau_for(cands, context, values)
        if taus is None:
            return None
        expo = 0.0
        if context.exposure_us is not None and context.row_time_us:
            expo = float(context.exposure_us) / (float(np.median(taus)) * context.row_time_us)
        return self.match_profile(values, cands, taus, exposure_tau=expo)

    def decode(
        self, image: ImageArray, region: LampRegion, context: DecodeContext
    ) -> LampDecode | None:
        cands = self.candidates(context)
        if not cands:
            return None
        prof = stripe_profile(image, region, chord_fraction=self.chord_fraction, margin=1.0)
        res = self.match_trimmed(prof.values, cands, context)
        if res is None or res.uid is None:
            return None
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
        )
