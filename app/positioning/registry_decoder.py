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
            t = np.linspace(-1.0, 1.0, n)
            coef = np.polyfit(t, y, 2)
            env = np.polyval(coef, t)
            if np.all(env > 1e-6):
                y = y / env
        return y - y.mean(), full

    def _fold(self, y: FloatArray, tau_lines: float) -> _Fold:
        nb = FRAME_TAU * self.bins_per_tau
        pos = np.arange(y.size, dtype=np.float64) / tau_lines * self.bins_per_tau
        ys = np.zeros((2, nb))
        ws = np.zeros((2, nb))
        syy = np.zeros(2)
        n = np.zeros(2, dtype=np.intp)
        for d, ph in enumerate((pos, -pos)):
            b = np.floor(np.mod(ph, nb)).astype(np.intp) % nb
            tot = np.bincount(b, weights=y, minlength=nb)
            cnt = np.bincount(b, minlength=nb)
            seen = cnt > 0
            mean = np.where(seen, tot / np.maximum(cnt, 1), 0.0)
            mean[seen] -= mean[seen].mean()
            ys[d] = mean
            ws[d] = seen
            syy[d] = float(np.dot(mean, mean))
            n[d] = int(seen.sum())
        return _Fold(
            y_spec=np.fft.rfft(ys, axis=1),
            w_spec=np.fft.rfft(ws, axis=1),
            syy=syy,
            n=n,
            full=bool(np.all(n == nb)),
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
            wts = np.full(m_spec.shape[1], 2.0)
            wts[0] = 0.0
            if nb % 2 == 0:
                wts[-1] = 1.0
            var = (np.abs(m_spec) ** 2 * wts).sum(axis=1) / (nb * nb) * nb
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
        cands = tuple(validate_uid(u) for u in uids)
        if not cands:
            return None
        taus = np.broadcast_to(np.asarray(tau_lines, dtype=np.float64), (len(cands),))
        groups: dict[float, list[int]] = {}
        for i, t in enumerate(taus):
            groups.setdefault(round(float(t), 6), []).append(i)
        results: list[tuple[float, int, bool, tuple[str, float], float, float]] = []
        scored = 0
        for tau, idx in groups.items():
            if not tau > 0:
                continue
            out = self._match_group(values, tuple(cands[i] for i in idx), tau, exposure_tau)
            if out is None:
                continue
            rows, n_scored = out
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

    def _match_group(
        self, values: FloatArray, cands: tuple[str, ...], tau: float, exposure_tau: float
    ) -> tuple[list[tuple[float, int, bool, tuple[str, float], float]], int] | None:
        y, _ = self._prepare(values, tau)
        if y.size < 8 or not float(np.dot(y, y)) > 1e-12:
            return None
        nb = FRAME_TAU * self.bins_per_tau
        fold = self._fold(y, tau)
        if int(fold.n.min()) < 8 or float(fold.syy.min()) <= 1e-18:
            return None
        g = self._templates(cands)  # (U, F)
        n_f = g.shape[1]
        kspec, labels = _kernel_spectra(n_f, round(float(exposure_tau), 3))  # (J, F)
        n_u = g.shape[0]
        # Phase-free bound on rho per (candidate, kernel): |Y| |G K| summed over frequencies.
        w = np.full(n_f, 2.0)
        w[0] = 0.0
        if nb % 2 == 0:
            w[-1] = 1.0
        ya = np.abs(fold.y_spec[0])
        ga = np.abs(g)
        bound_num = (ga * w) @ (ya[:, None] * np.abs(kspec.T))  # (U, J)
        norm_m = np.sqrt((ga**2 * w) @ (kspec.T**2))  # (U, J)
        ynorm = np.sqrt(float((ya**2 * w).sum()))
        bound = bound_num / np.maximum(norm_m * ynorm, 1e-18)
        # Best so far per candidate: rho, direction, kernel (kind 0 box / 1 disc, size), phase.
        b_rho = np.full(n_u, -np.inf)
        b_dir = np.zeros(n_u, dtype=np.intp)
        b_kind = np.zeros(n_u, dtype=np.intp)
        b_size = np.zeros(n_u)
        b_phase = np.zeros(n_u)
        kinds = np.array([0 if k == "box" else 1 for k, _ in labels], dtype=np.intp)
        sizes = np.array([v for _, v in labels])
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
            order = np.lexsort((-rho, u))  # per candidate, best first
            first = order[np.r_[True, u[order][1:] != u[order][:-1]]]
            uu = u[first]
            better = rho[first] > b_rho[uu]
            sel, uu = first[better], uu[better]
            b_rho[uu] = rho[sel]
            b_dir[uu] = d[sel]
            b_kind[uu] = kind[sel]
            b_size[uu] = size[sel]
            b_phase[uu] = ph[sel] / self.bins_per_tau
            return rho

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
        # Stage 3: the best few candidates with finely scaled kernels around their best.
        top = np.argsort(-b_rho)[: self.refine]
        eu: list[int] = []
        specs3: list[FloatArray] = []
        k3: list[int] = []
        s3: list[float] = []
        for u in top:
            size = float(b_size[u])
            if size <= 0:
                continue
            for sc in (0.9, 0.95, 1.05, 1.1):
                eu.append(int(u))
                k3.append(int(b_kind[u]))
                s3.append(size * sc)
                specs3.append(
                    _kernel_one(("box", "disc")[int(b_kind[u])], size * sc, n_f,
                                round(float(exposure_tau), 3))
                )  # fmt: skip
        if eu:
            eu_a = np.asarray(eu, dtype=np.intp)
            run(eu_a, np.asarray(specs3), np.asarray(k3, dtype=np.intp), np.asarray(s3),
                b_dir[eu_a].copy())  # fmt: skip
        seen = np.flatnonzero(np.isfinite(b_rho))
        rows = [
            (float(b_rho[u]), int(u), bool(b_dir[u]),
             (("box", "disc")[int(b_kind[u])], float(b_size[u])), float(b_phase[u]))
            for u in seen
        ]  # fmt: skip
        return rows, scored

    # ---- Decoder protocol ----------------------------------------------------------------

    def candidates(self, context: DecodeContext) -> tuple[str, ...] | None:
        if context.uids is not None:
            return tuple(sorted(context.uids))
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
            return [float(units.get(u, self.default_unit_us)) / context.row_time_us for u in cands]
        period = estimate_frame_period(values)
        if period is None:
            return None
        return [period / FRAME_TAU for _ in cands]

    def decode(
        self, image: ImageArray, region: LampRegion, context: DecodeContext
    ) -> LampDecode | None:
        cands = self.candidates(context)
        if not cands:
            return None
        prof = stripe_profile(image, region, chord_fraction=self.chord_fraction)
        values = prof.values
        taus = self.tau_for(cands, context, values)
        if taus is None:
            return None
        expo = 0.0
        if context.exposure_us is not None and context.row_time_us:
            expo = float(context.exposure_us) / (float(np.median(taus)) * context.row_time_us)
        res = self.match_profile(values, cands, taus, exposure_tau=expo)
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
