"""Whole image in, lamps out: the entry point of the server and the CLI.

:func:`decode_image` detects the lamps (:func:`~app.positioning.decoding.roi.detect_regions`)
and runs the decoders of :func:`image_decoders` on each, in order, the first success winning:
classical ITF, the registry-constrained matched filter when a registry is given, the CNN's
proposals confirmed by the matched filter, FDMA. Conventions: see
:mod:`app.positioning.decoding.base`.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np

from app.positioning.decoding.base import DecodeContext, Decoder, ImageArray, LampDecode
from app.positioning.decoding.classical import FDMADecoder, ITFDecoder
from app.positioning.decoding.cnn import CnnDecoder
from app.positioning.decoding.registry import RegistryDecoder
from app.positioning.decoding.roi import LampRegion, centre_reliable, detect_regions
from app.positioning.decoding.tracking import LampTracker, TrackedLamp
from app.positioning.decoding.verified import VerifiedCnnDecoder, verified_decoders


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
    ``center_reliable`` its centre is good enough to position from (its standard error small,
    and inside the image or cut with most of its fitted disc inside:
    :func:`app.positioning.decoding.roi.centre_reliable`); ``center_sigma_px`` that standard
    error (px, from the outline fit; inf without a fitted disc); ``ambiguous`` the identity
    was read from less than a whole code frame and is unique only within the registry (other
    UIDs, unregistered, show the same stripes there): to be confirmed by the other lamps'
    geometry before a pose rests on it (:mod:`app.positioning.pose.tentative`).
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
    center_sigma_px: float | None = None
    ambiguous: bool = False


#: The method of a lamp no decoder read when the row time was unknown.
UNDECODED_NO_ROW_TIME = "undecoded: no ITF code read; FDMA needs the row time (none given)"


@dataclass(frozen=True)
class FrameDecode:
    """All lamps of one image; ``elapsed_ms`` the whole call, ``roi_ms`` its detection part."""

    lamps: list[DecodedLamp]
    elapsed_ms: float
    roi_ms: float


def installed_cnn_decoder() -> Decoder | None:
    """The learned decoder, if its model file is installed."""
    try:
        if not CnnDecoder.available():
            return None
        dec: Decoder = CnnDecoder()
    except Exception:  # noqa: BLE001 - a broken optional model must not break decoding
        return None
    return dec


def image_decoders(
    *, registry: bool, thorough: bool = False, evidence: bool = False
) -> list[Decoder]:
    """The default chain of :func:`decode_image`, in the order tried: classical ITF, then with
    a registry the registry-constrained decoder (stronger under blur and ~1 ms), then the CNN
    (if installed; blind, or a UID of the registry) with every proposal confirmed by the
    matched filter (:mod:`app.positioning.decoding.verified`: the domain-trained network, the
    shipped one, then the heavy-blur one, each with its maximum likelihood's best candidates;
    2-30 ms a lamp, reached only when the decoders before it fail), then FDMA.
    The CNN never decides alone: at its own threshold it still misreads about 1 heavy-blur
    crop in 50. With ``thorough`` and no registry, the blind matched filter over all 10,000
    UIDs (``RegistryDecoder(blind_all=True)``, ~200 ms a lamp: for offline tools, not for the
    service) comes last. ``evidence``: partial views also carry their evidence for a lamp
    tracker that accumulates them (``RegistryDecoder.partial_evidence``)."""
    chain: list[Decoder] = [ITFDecoder()]
    if registry:
        # partial views answered flagged ambiguous (DecodedLamp.ambiguous), for the pose
        # solver to confirm or leave out
        chain.append(RegistryDecoder(tentative_partial=True, partial_evidence=evidence))
    if installed_cnn_decoder() is not None:
        chain.extend(verified_decoders())
    chain.append(FDMADecoder())
    if thorough and not registry:
        chain.append(RegistryDecoder(blind_all=True))
    return chain


def first_firm(
    chain: Sequence[Decoder], img: ImageArray, reg: LampRegion, ctx: DecodeContext
) -> LampDecode | None:
    """The first answer of ``chain`` that is not ambiguous, else its first ambiguous one.

    After an ambiguous answer (a partial view the registry cannot decide alone) the CNN
    decoders are skipped: their matched-filter confirmation never made one firm (0 of 82
    partial views over 40 randomised frames, ``bench/detector_domain.py``'s frames) and cost
    4.7 ms each; FDMA still runs (an FDMA lamp's stripes may look like a partial ITF code)."""
    fallback: LampDecode | None = None
    for dec in chain:
        if fallback is not None and isinstance(dec, VerifiedCnnDecoder):
            continue
        res = dec.decode(img, reg, ctx)
        if res is None:
            continue
        if not res.ambiguous:
            return res
        fallback = fallback or res
    return fallback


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
    tracker: LampTracker | None = None,
) -> FrameDecode:
    """Detect and decode every lamp of ``image`` (H, W) uint8 grey or (H, W, 3) BGR.
    ``thorough``: see :func:`image_decoders`. ``tracker``: the camera's lamps followed from
    its previous frame (:class:`app.positioning.decoding.tracking.LampTracker`): a lamp
    identified there keeps its identity (``method`` ``tracked``) and is decoded again every
    few frames only.

    ``row_time_us``: time between successive sensor lines of *this* image (None if unknown:
    ITF codes still decode, being self-clocked, but FDMA lamps cannot be identified and are
    reported undecoded). ``registry``: the candidate lamps; used (registry-constrained ITF
    decoding, FDMA frequency matching, and a classical result outside the registry rejected)
    only with ``allow_registry``; otherwise decoding is blind. ``decoders``: tried in the
    given order, first success wins (default :func:`image_decoders`). Stripes may run along
    rows or columns. At most ``max_lamps`` regions (the largest) are decoded; lamps too small
    to hold stripes are reported with ``method="too-small"``.
    """
    t0 = time.perf_counter()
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
        else image_decoders(
            registry=use_reg,
            thorough=thorough,
            evidence=tracker is not None and tracker.accumulate,
        )
    )
    order = sorted(regions, key=lambda r: -(r.bbox[2] * r.bbox[3]))[: max(int(max_lamps), 0)]
    if tracker is not None:
        gatherer = next((d for d in chain if isinstance(d, RegistryDecoder)
                         and d.partial_evidence), None)  # fmt: skip
        gather = None
        if gatherer is not None:

            def gather(reg: LampRegion) -> LampDecode | None:
                return gatherer.gather(img, reg, ctx)

        tracked = tracker.step(
            order, img.shape[1], img.shape[0], lambda reg: first_firm(chain, img, reg, ctx),
            ctx.uids, gather=gather,
        )  # fmt: skip
        lamps = [_tracked_lamp(t, row_time_us) for t in tracked]
    else:
        lamps = [_decoded_lamp(reg, img, chain, ctx, row_time_us) for reg in order]
    lamps.sort(key=lambda d: (d.center[1], d.center[0]))
    t1 = time.perf_counter()
    return FrameDecode(lamps=lamps, elapsed_ms=(t1 - t0) * 1e3, roi_ms=(t_roi - t0) * 1e3)


def _decoded_lamp(
    reg: LampRegion,
    img: ImageArray,
    chain: Sequence[Decoder],
    ctx: DecodeContext,
    row_time_us: float | None,
) -> DecodedLamp:
    res: LampDecode | None = None
    method = "too-small" if reg.too_small else "undecoded"
    if not reg.too_small:
        res = first_firm(chain, img, reg, ctx)
    if res is None and row_time_us is None and not reg.too_small:
        # Every decoder failed: no ITF code was read (ITF needs no row time), and FDMA
        # frequencies could not be measured (they need one). Say both, ITF first: a sharp
        # ITF lamp that shows no whole code frame lands here too.
        method = UNDECODED_NO_ROW_TIME
    reliable = centre_reliable(reg, img.shape[1], img.shape[0])
    return _lamp(reg, res, res.decoder if res is not None else method, reliable)


def _tracked_lamp(t: TrackedLamp, row_time_us: float | None) -> DecodedLamp:
    method = t.method
    if method == "undecoded" and t.decode is None and row_time_us is None:
        method = UNDECODED_NO_ROW_TIME
    lamp = _lamp(t.region, t.decode, method, t.reliable)
    return replace(lamp, uid=t.uid, ambiguous=t.ambiguous)


def _lamp(reg: LampRegion, res: LampDecode | None, method: str, reliable: bool) -> DecodedLamp:
    return DecodedLamp(
        uid=res.uid if res is not None else None,
        frequency_hz=res.frequency_hz if res is not None else None,
        center=reg.center,
        bbox=reg.bbox,
        confidence=float(res.confidence) if res is not None else 0.0,
        method=method,
        reversed=(res.reversed if res.kind == "itf" else None) if res else None,
        cut_by_border=reg.cut_by_border,
        center_reliable=reliable,
        center_sigma_px=reg.center_sigma_px,
        ambiguous=res.ambiguous if res is not None else False,
    )
