"""Frames (stripe images, full frames or crops): decoded into lamp sightings, which then go
through the pipeline as an observation (the micro-batcher, with every other observation)."""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import anyio
from anyio import to_thread

from app.core.metrics import DECODE_SECONDS
from app.pipeline.intake import reject, resolve_agent
from app.positioning.decoding.image import decode_image
from app.schemas.observation import LampSighting, ObservationIn
from app.services.errors import Invalid, ServiceError
from app.services.images import decode_checked
from app.state import AgentInfo, AppState


@dataclass(frozen=True)
class FrameMeta:
    ts: datetime
    crop_offsets: list[tuple[float, float]]
    gravity_cam: list[float] | None
    heading_deg: float | None


def _decode_frames(
    state: AppState, agent: AgentInfo, images: list[bytes], meta: FrameMeta
) -> dict[str, Any]:
    t0 = time.perf_counter()
    s = state.settings
    registry = state.registry.registry_lamps()
    found: list[dict[str, Any]] = []
    for index, data in enumerate(images):
        # No image may hold more pixels than the agent's own sensor (nor the global limit).
        sensor = agent.camera.width * agent.camera.height
        image = decode_checked(
            data, max_bytes=s.frames_max_bytes, max_pixels=min(s.frame_max_pixels, sensor)
        )
        dx, dy = meta.crop_offsets[index]
        whole = (
            s.frame_tracking
            and len(images) == 1
            and (dx, dy) == (0.0, 0.0)
            and image.shape[:2] == (agent.camera.height, agent.camera.width)
        )
        with (
            state.frame_trackers.use(agent.id, meta.ts.timestamp(), registry, agent.camera)
            if whole
            else contextlib.nullcontext()
        ) as tracker:
            result = decode_image(
                image,
                row_time_us=agent.camera.row_time_us,
                registry=registry,
                exposure_us=agent.camera.exposure_us,
                tracker=tracker,
            )
        for lamp in result.lamps:
            uid = lamp.uid
            if uid is None and lamp.frequency_hz is not None:
                match = state.registry.lamp_by_frequency(lamp.frequency_hz)
                uid = match.uid if match else None
            x, y, w, h = lamp.bbox
            found.append(
                {
                    "image": index,
                    "uid": uid,
                    "frequency_hz": lamp.frequency_hz,
                    "center": [lamp.center[0] + dx, lamp.center[1] + dy],
                    "bbox": [x + int(dx), y + int(dy), w, h],
                    "confidence": lamp.confidence,
                    "method": lamp.method,
                    "reversed": lamp.reversed,
                    "cut_by_border": lamp.cut_by_border,
                    "center_reliable": lamp.center_reliable,
                    "ambiguous": lamp.ambiguous,
                }
            )
    return {"lamps": found, "decode_ms": (time.perf_counter() - t0) * 1e3}


def _better_sighting(new: dict[str, Any], old: dict[str, Any]) -> bool:
    """A firm identity before an ambiguous one, then an uncut lamp before a cut one."""
    return (not new["ambiguous"], not new["cut_by_border"]) > (
        not old["ambiguous"],
        not old["cut_by_border"],
    )


def _observation(decoded: dict[str, Any], meta: FrameMeta) -> ObservationIn:
    """The observation of the decoded lamps: the best-centred sighting of each lamp (a lamp
    may appear in two crops); a lamp cut by the border only where most of its fitted disc is in
    the image (else its centre can be tens of pixels off)."""
    best: dict[str, dict[str, Any]] = {}
    for lamp in decoded["lamps"]:
        uid = lamp["uid"]
        if uid is None or not lamp["center_reliable"]:
            continue
        if uid not in best or _better_sighting(lamp, best[uid]):
            best[uid] = lamp
    return ObservationIn(
        ts=meta.ts,
        gravity_cam=meta.gravity_cam,
        heading_deg=meta.heading_deg,
        lamps=[
            LampSighting(uid=uid, u=lp["center"][0], v=lp["center"][1], ambiguous=lp["ambiguous"])
            for uid, lp in best.items()
        ],
    )


async def process_frames(
    state: AppState, agent_id: int, images: list[bytes], meta: FrameMeta
) -> dict[str, Any]:
    """Decode the images (worker threads, bounded by ``state.cpu_limiter`` and the decode
    timeout), then solve, fuse, publish and store their lamps as one observation; the
    observation's answer with the lamps decoded (``lamps``, ``decode_ms``). A 422 without a
    pose carries the lamps decoded too."""
    agent = await resolve_agent(state, agent_id)
    try:
        with anyio.fail_after(state.settings.frame_decode_timeout_s * len(images)):
            decoded = await to_thread.run_sync(
                _decode_frames,
                state,
                agent,
                images,
                meta,
                limiter=state.cpu_limiter,
                abandon_on_cancel=True,
            )
    except TimeoutError as exc:
        raise reject(
            state,
            "decode_timeout",
            f"decoding took longer than {state.settings.frame_decode_timeout_s:g} s per image",
        ) from exc
    DECODE_SECONDS.observe(decoded["decode_ms"] / 1e3)
    outcome = await state.observations.submit((agent_id, _observation(decoded, meta)))
    if isinstance(outcome, ServiceError):
        if isinstance(outcome, Invalid):
            outcome.extra["lamps"] = decoded["lamps"]
        raise outcome
    return outcome.model_dump() | decoded
