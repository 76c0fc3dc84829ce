"""What runs on the robot: the lamp registry (fetched from the server, cached on disk,
refreshed by ETag), ROI detection, registry-constrained decoding and stripe crops.

Decoding is the costly part, so a lamp decoded in one frame is followed into the next by
position (a region whose centre is within half its size of the lamp's last centre keeps its
UID) and decoded again only every ``reverify_frames`` frames, or when the match is ambiguous.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from dataclasses import dataclass
from email.utils import parsedate_to_datetime
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np

from app.positioning.camera import CameraModel
from app.positioning.decoding.base import DecodeContext, Decoder, LampDecode
from app.positioning.decoding.classical import FDMADecoder, ITFDecoder
from app.positioning.decoding.registry import RegistryDecoder
from app.positioning.decoding.roi import LampRegion, detect_regions
from app.positioning.decoding.tracking import MAX_RETRY_SKIP, LampTracker, TrackedLamp
from app.positioning.itf import FRAME_TAU

log = logging.getLogger("vlp.agent")


class AuthRefused(RuntimeError):
    """The server refused the agent's token (revoked, wrong agent): not worth retrying."""


@dataclass(frozen=True)
class RegistryEntry:
    uid: str | None
    frequency_hz: float | None
    unit_us: float


class Registry:
    """The server's lamp registry as decoding needs it, with ``If-None-Match`` refreshes and a
    disk cache (so a robot that starts offline still decodes)."""

    def __init__(self, base: str, token: str, cache_dir: str | Path) -> None:
        self.url = f"{base}/api/v1/lamps"
        self.headers = {"Authorization": f"Bearer {token}"}
        key = hashlib.sha256(base.encode()).hexdigest()[:12]
        self.cache_path = Path(cache_dir).expanduser() / f"registry-{key}.json"
        self.etag: str | None = None
        self.lamps: list[RegistryEntry] = []
        self.version = 0
        self.fetched_at: float | None = None
        self.clock_offset_s: float | None = None  # server minus robot, from the Date header
        self._digest: str | None = None
        self.refreshes = {"changed": 0, "not_modified": 0, "failed": 0}

    def set_rows(self, rows: list[dict[str, Any]], etag: str | None) -> bool:
        digest = hashlib.sha256(json.dumps(rows, sort_keys=True).encode()).hexdigest()
        self.etag = etag
        if digest == self._digest:
            return False
        self._digest = digest
        self.lamps = [
            RegistryEntry(
                r.get("uid") if r.get("frequency_hz") is None else None,
                None if r.get("frequency_hz") is None else float(r["frequency_hz"]),
                float(r.get("unit_us") or 100.0),
            )
            for r in rows
        ]
        self.version += 1
        return True

    def load_cache(self) -> bool:
        try:
            data = json.loads(self.cache_path.read_text(encoding="utf-8"))
            self.set_rows(data["lamps"], data.get("etag"))
        except (OSError, ValueError, KeyError, TypeError):
            return False
        log.info("registry: %d lamps from the cache %s", len(self.lamps), self.cache_path)
        return True

    async def refresh(self, client: httpx.AsyncClient) -> bool:
        """Fetch the registry if it changed; True when it did. :class:`AuthRefused` on 401/403;
        ``httpx.HTTPError`` when the server is unreachable."""
        headers = dict(self.headers)
        if self.etag:
            headers["If-None-Match"] = self.etag
        t0 = time.time()
        try:
            r = await client.get(self.url, headers=headers)
        except httpx.HTTPError:
            self.refreshes["failed"] += 1
            raise
        t1 = time.time()
        self._clock(r, (t0 + t1) / 2.0)
        if r.status_code in (401, 403):
            raise AuthRefused(f"GET /api/v1/lamps: {r.status_code} {_detail(r)}")
        self.fetched_at = t1
        if r.status_code == 304:
            self.refreshes["not_modified"] += 1
            return False
        if r.status_code != 200:
            self.refreshes["failed"] += 1
        r.raise_for_status()
        rows = r.json()
        changed = self.set_rows(rows, r.headers.get("ETag"))
        self.refreshes["changed" if changed else "not_modified"] += 1
        if changed:
            log.info("registry: %d lamps (version %d)", len(self.lamps), self.version)
            try:
                self.cache_path.parent.mkdir(parents=True, exist_ok=True)
                self.cache_path.write_text(json.dumps({"etag": self.etag, "lamps": rows}))
            except OSError as exc:
                log.warning("registry cache not written: %s", exc)
        return changed

    def _clock(self, r: httpx.Response, mid: float) -> None:
        date = r.headers.get("Date")
        if not date:
            return
        try:
            server = parsedate_to_datetime(date).timestamp() + 0.5  # 1 s resolution: centre
        except (TypeError, ValueError):
            return
        offset = server - mid
        prev = self.clock_offset_s
        self.clock_offset_s = offset if prev is None else prev + 0.3 * (offset - prev)


def _detail(r: httpx.Response) -> str:
    try:
        return str(r.json().get("detail"))
    except ValueError:
        return r.text[:200]


@dataclass(frozen=True)
class Seen:
    """One lamp of a frame as the agent saw it."""

    uid: str | None
    center: tuple[float, float]
    bbox: tuple[int, int, int, int]
    method: str
    reliable: bool
    frequency_hz: float | None = None  # an FDMA lamp's measured frequency (no uid)
    ambiguous: bool = False  # read from a partial view: the server confirms it or leaves it out


class LocalDecoder:
    """ROI + registry-constrained decoding with frame-to-frame lamp tracking
    (:class:`app.positioning.decoding.tracking.LampTracker`: a lamp decoded once keeps its
    UID while it is followed, decoded again every ``reverify_frames`` frames). With
    ``decode_unreliable`` False (local and survey modes, which send only lamps whose centre
    can be positioned from), a lamp cut by the image border is not decoded at all, only
    followed. ``predict`` False and ``max_retry_skip`` 0 give the plain tracker, as
    ``bench.agent`` compares. ``accumulate``: a lamp seen only in partial views gets a firm
    UID once its views' combined evidence decides (``LampTracker(accumulate=True)``); off by
    default (``vlp agent --partial-views``): it took the bench's tracked frame from 5 to
    21 ms median, the cold one from 41 to 83 (the views' evidence of every partial lamp).
    ``cold_budget``: once 4 lamps of a frame are firm, at most this many lamps without an
    identity are decoded in it (the largest first; the others in the next frames), so that
    the first frame, and one where many lamps come into view, is answered sooner. Off (None:
    all at once): on the bench's drive 1 took the first frame from 67-78 to 59-61 ms, but each
    registry change (which decodes every lamp again) then gives fewer lamps for a few frames."""

    def __init__(
        self,
        camera: CameraModel,
        *,
        reverify_frames: int = 10,
        decode_unreliable: bool = True,
        predict: bool = True,
        max_retry_skip: int = MAX_RETRY_SKIP,
        accumulate: bool = False,
        cold_budget: int | None = None,
    ) -> None:
        self.camera = camera
        self.tracker = LampTracker(
            reverify_frames=reverify_frames,
            decode_unreliable=decode_unreliable,
            predict=predict,
            max_retry_skip=max_retry_skip,
            accumulate=accumulate,
            cold_budget=cold_budget,
        )
        self._ctx = DecodeContext(row_time_us=camera.row_time_us, exposure_us=camera.exposure_us)
        self._chain: list[Decoder] = [ITFDecoder()]
        self._registry_version = -1
        self.last_ms = 0.0

    def use_registry(self, registry: Registry) -> None:
        if registry.version == self._registry_version:
            return
        self._registry_version = registry.version
        uids = frozenset(e.uid for e in registry.lamps if e.uid)
        freqs = tuple(sorted({e.frequency_hz for e in registry.lamps if e.frequency_hz}))
        self._ctx = DecodeContext(
            row_time_us=self.camera.row_time_us,
            exposure_us=self.camera.exposure_us,
            frequencies_hz=freqs,
            uids=uids or None,
            unit_us={e.uid: e.unit_us for e in registry.lamps if e.uid},
        )
        chain: list[Decoder] = [ITFDecoder()]
        if uids:
            # partial views answered flagged (Seen.ambiguous), for the server to confirm
            chain.append(RegistryDecoder(tentative_partial=True,
                                         partial_evidence=self.tracker.accumulate))  # fmt: skip
        if freqs:
            chain.append(FDMADecoder())
        self._chain = chain
        self.tracker.reset()  # a lamp may have been renamed: decode everything again

    def warm_up(self, registry: Registry) -> float:
        """Decode rendered lamps of the registry (straight above the camera) so the first real
        frame does not pay for the decoders' one-time caches and lazy imports; the tracks are
        left empty. Returns the ms it took.

        Two lamps, one at a time: a disc a tenth of the frame's larger side across, as a lamp
        would be in a frame, and one showing 60 % of a code period (where the camera's row
        time is known), since a partial view takes its own paths (its lookalike tables, the
        open set over all UIDs: 45 ms more on the bench's first frame when only the whole
        lamp warmed them). Each is rendered on a crop of the camera three discs wide, with
        the camera's focal length, row time and exposure: what the caches depend on. A whole
        frame would cost the renderer's full-frame float64 planes (15 MB each on 1600 x
        1200), which stay with the allocator as resident memory once freed."""
        entry = next((e for e in registry.lamps if e.uid), None)
        if entry is None:
            return 0.0
        t0 = time.perf_counter()
        cam = self.camera
        sizes = [max(cam.width, cam.height) / 10.0]
        if cam.row_time_us and entry.unit_us:
            sizes.append(0.6 * FRAME_TAU * entry.unit_us / cam.row_time_us)
        for disc_px in sizes:
            self._warm_lamp(entry.uid, entry.unit_us, disc_px)
        self.tracker.reset()
        return (time.perf_counter() - t0) * 1e3

    def _warm_lamp(self, uid: str, unit_us: float, disc_px: float) -> None:
        from dataclasses import replace

        from app.positioning.geometry import Pose
        from app.positioning.synth.render import RenderLamp, render_frame

        cam = self.camera
        dist = 0.175 * cam.fx / max(disc_px, 8.0)
        side = max(min(int(3 * disc_px), cam.width, cam.height), 32)
        crop = replace(cam, width=side, height=side, cx=(side - 1) / 2.0, cy=(side - 1) / 2.0,
                       dist=(0.0, 0.0, 0.0, 0.0, 0.0))  # fmt: skip
        lamp = RenderLamp(uid, (0.0, 0.0, dist), 0.175, unit_us)
        try:
            image = render_frame(crop, Pose.from_ypr(0.0, 0.0, 0.0), [lamp], rng=0).image
            for reg in detect_regions(image):
                for dec in self._chain:  # every decoder, not only until one decodes
                    res = dec.decode(image, reg, self._ctx)
                    log.debug("decoder warm-up: %s %s", dec.name, res and res.uid)
        except Exception as exc:  # noqa: BLE001 - a warm-up must never stop the agent
            log.debug("decoder warm-up failed: %s", exc)

    def detect(self, image: np.ndarray) -> list[LampRegion]:
        return detect_regions(image)

    @property
    def decodes(self) -> int:
        """Decoder chain runs so far (for the benchmark)."""
        return self.tracker.decodes

    def decode(self, image: np.ndarray, regions: list[LampRegion] | None = None) -> list[Seen]:
        t0 = time.perf_counter()
        if regions is None:
            regions = detect_regions(image)
        h, w = image.shape[:2]
        gatherer = next((d for d in self._chain if isinstance(d, RegistryDecoder)
                         and d.partial_evidence), None)  # fmt: skip
        gather = None
        if gatherer is not None:

            def gather(reg: LampRegion) -> LampDecode | None:
                return gatherer.gather(image, reg, self._ctx)

        lamps = self.tracker.step(
            regions, w, h, lambda reg: self._first(image, reg), self._ctx.uids, gather=gather
        )
        out = [self._seen(lamp) for lamp in lamps]
        self.last_ms = (time.perf_counter() - t0) * 1e3
        return out

    def _first(self, image: np.ndarray, reg: LampRegion) -> LampDecode | None:
        evidence_only: LampDecode | None = None
        for dec in self._chain:
            res = dec.decode(image, reg, self._ctx)
            if res is None:
                continue
            if res.uid is None and res.frequency_hz is None and res.evidence is not None:
                evidence_only = evidence_only or res  # a partial view's evidence: go on
                continue
            return res
        return evidence_only

    @staticmethod
    def _seen(lamp: TrackedLamp) -> Seen:
        res = lamp.decode
        # FDMA: identified by the server by its frequency (a crop; a survey's detection)
        freq = None
        if res is not None and lamp.uid is None:
            freq = res.measured_frequency_hz or res.frequency_hz
        reg = lamp.region
        return Seen(
            lamp.uid, reg.center, reg.bbox, lamp.method, lamp.reliable, freq, lamp.ambiguous
        )


def crops_of(
    image: np.ndarray, seen: list[Seen], *, margin: float = 0.25, jpeg_quality: int = 0
) -> tuple[list[bytes], list[list[int]]]:
    """Encoded crops (PNG, or JPEG at ``jpeg_quality``) around each lamp, with their [x, y]
    offsets in the frame."""
    h, w = image.shape[:2]
    blobs: list[bytes] = []
    offsets: list[list[int]] = []
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if jpeg_quality else []
    ext = ".jpg" if jpeg_quality else ".png"
    for s in seen:
        x, y, bw, bh = s.bbox
        mx, my = int(bw * margin) + 4, int(bh * margin) + 4
        x0, y0 = max(0, x - mx), max(0, y - my)
        x1, y1 = min(w, x + bw + mx), min(h, y + bh + my)
        if x1 - x0 < 8 or y1 - y0 < 8:
            continue
        ok, buf = cv2.imencode(ext, image[y0:y1, x0:x1], params)
        if ok:
            blobs.append(buf.tobytes())
            offsets.append([x0, y0])
    return blobs, offsets
