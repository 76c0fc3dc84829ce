"""Image in, camera pose out: decode the lamps of one frame and solve the pose.

Conventions: see :mod:`app.positioning` (world metres, OpenCV camera axes, pixels (u, v));
``row_time_us`` of the image (default: the camera's).

Each lamp's centre is given to the solver with the sigma the detector earns
(:func:`centre_sigma_px`: a lamp cut by the image border is less sure than a whole one) and,
where the map knows it, the lamp's diameter (the solver then models the centre of the lamp's
image, not the projection of its centre). With the diameters known, the first pose predicts
each lamp's image: a detection whose box does not match it (:func:`size_sigma_px`: part of
the disc missed, or two lamps merged; a centre then off by up to half the difference) or a
lamp mostly outside the image gets a larger sigma and the pose is solved again from the
first. A lamp the solver drops as an outlier is named in ``LocateResult.dropped``. A lamp read
from a partial view (``DecodedLamp.ambiguous``) counts only where the others confirm it
(:mod:`app.positioning.pose.tentative`); ``LocateResult.unconfirmed`` names those left out.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from app.positioning.camera import CameraModel
from app.positioning.decoding.base import ImageArray
from app.positioning.decoding.image import DecodedLamp, FrameDecode, RegistryLamp, decode_image
from app.positioning.decoding.tracking import LampTracker
from app.positioning.geometry import FloatArray, Pose
from app.positioning.pose.steps import PoseSolution
from app.positioning.pose.tentative import solve_pose_tentative, unconfirmed

#: 1-sigma error of a whole lamp's centre (px, per coordinate), and its growth with the lamp's
#: size; a lamp cut by the image border (its centre still reliable) has the larger pair.
#: Measured over randomised frames (bench.locate_random, centres against the true ellipse
#: centres): see centre_sigma_px.
WHOLE_SIGMA_PX = 0.3
WHOLE_SIGMA_PER_PX = 0.002
CUT_SIGMA_PX = 1.0
CUT_SIGMA_PER_PX = 0.01


#: A detection's box may differ from the predicted image of its lamp by this much (px, plus
#: the share of the lamp's size) before its centre is doubted: over randomised frames the
#: box of a lamp with a good centre matches within ~2 px along the stripes, and is up to ~30
#: px short across them (dark stripes at the disc's edge), never longer.
SIZE_TOL_PX = 3.0
SIZE_TOL_SHARE = 0.03
#: A cut lamp's centre sigma grows by this share of its diameter times the hidden share.
CUT_HIDDEN_SHARE = 0.1


def centre_sigma_px(lamp: DecodedLamp) -> float:
    """The 1-sigma error (px, per coordinate) to give the solver for a detected lamp's centre:
    a floor plus a share of its size (the larger side of its box), more for a cut lamp."""
    size = float(max(lamp.bbox[2], lamp.bbox[3]))
    if lamp.cut_by_border:
        return math.hypot(CUT_SIGMA_PX, CUT_SIGMA_PER_PX * size)
    return math.hypot(WHOLE_SIGMA_PX, WHOLE_SIGMA_PER_PX * size)


def predicted_boxes(
    camera: CameraModel, pose: Pose, world: FloatArray, diameter: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """(full, clipped) extents (N, 2), width and height in px, of the images of horizontal
    discs of ``diameter`` (N,) centred at ``world`` (N, 3), whole and within the image."""
    t = np.linspace(0.0, 2.0 * math.pi, 48, endpoint=False)
    ring = np.column_stack([np.cos(t), np.sin(t), np.zeros_like(t)])
    pts = world[:, None, :] + 0.5 * diameter[:, None, None] * ring[None]
    uv, _ = camera.project(pts.reshape(-1, 3), pose)
    uv = uv.reshape(len(world), -1, 2)
    lo, hi = uv.min(axis=1), uv.max(axis=1)
    top = np.array([camera.width - 0.5, camera.height - 0.5])
    clipped = np.clip(hi, -0.5, top) - np.clip(lo, -0.5, top)
    return hi - lo, clipped


def size_sigma_px(
    lamp: DecodedLamp, full: tuple[float, float], clipped: tuple[float, float]
) -> float:
    """The extra centre sigma (px) a detection earns by not looking like its lamp's predicted
    image (``full`` and ``clipped`` extents: :func:`predicted_boxes`): half of what its box
    is longer than the prediction on either side (merged with something bright), or shorter
    on both (part of the disc missed), beyond the tolerance; for a cut lamp also a share of
    its diameter times the hidden share."""
    size = max(full)
    tol = SIZE_TOL_PX + SIZE_TOL_SHARE * size
    dw, dh = lamp.bbox[2] - clipped[0], lamp.bbox[3] - clipped[1]
    excess = max(0.0, max(dw, dh) - tol)
    deficit = max(0.0, min(-dw, -dh) - tol)
    extra = 0.5 * (excess + deficit)
    if lamp.cut_by_border and full[0] > 0 and full[1] > 0:
        hidden = 1.0 - (clipped[0] / full[0]) * (clipped[1] / full[1])
        extra = math.hypot(extra, CUT_HIDDEN_SHARE * max(hidden, 0.0) * size)
    return extra


@dataclass(frozen=True)
class MapLamp:
    """A registered lamp with its world position (3,) in metres."""

    uid: str | None
    position: tuple[float, float, float]
    frequency_hz: float | None = None
    unit_us: float = 100.0
    diameter_m: float | None = None  # the lit disc; None: unknown (a point lamp)


@dataclass(frozen=True)
class LocateResult:
    """``solution`` the pose (``ok`` False with a reason when not solvable); ``decoded`` every
    lamp found; ``used`` the identities (UID or frequency) of the lamps given to the solver,
    in order (``solution.inlier_mask`` says which the pose rests on); ``dropped`` those of
    them the solver left out as outliers; ``unconfirmed`` those read from a partial view that
    the other lamps did not confirm (left out); ``elapsed_ms`` the whole call."""

    solution: PoseSolution
    decoded: FrameDecode
    used: list[str]
    elapsed_ms: float
    dropped: list[str] = field(default_factory=list)
    unconfirmed: list[str] = field(default_factory=list)


def locate_image(
    image: ImageArray,
    camera: CameraModel,
    lamps: Sequence[MapLamp],
    *,
    gravity_cam: FloatArray | None = None,
    heading_deg: float | None = None,
    row_time_us: float | None = None,
    min_confidence: float = 0.0,
    tracker: LampTracker | None = None,
) -> LocateResult:
    """Decode ``image`` against the registry ``lamps`` and solve the camera pose from the
    decoded lamps whose centre is reliable (inside the image, or cut by the border with most of
    the fitted disc inside); each identity used once: an uncut detection first, then the most
    confident. ``tracker``: the camera's lamps followed from its previous frame (see
    :func:`app.positioning.decoding.image.decode_image`)."""
    t0 = time.perf_counter()
    rt = row_time_us if row_time_us is not None else camera.row_time_us
    registry = [RegistryLamp(m.uid, m.frequency_hz, m.unit_us) for m in lamps]
    dec = decode_image(
        image, row_time_us=rt, registry=registry, exposure_us=camera.exposure_us, tracker=tracker
    )
    by_uid = {m.uid: m for m in lamps if m.uid is not None}
    by_freq = {float(m.frequency_hz): m for m in lamps if m.frequency_hz is not None}
    best: dict[str, tuple[tuple[bool, bool, float], MapLamp, DecodedLamp]] = {}
    for d in dec.lamps:
        if not d.center_reliable or d.confidence < min_confidence:
            continue
        lamp = by_uid.get(d.uid) if d.uid is not None else None
        key = d.uid
        if lamp is None and d.frequency_hz is not None:
            lamp = by_freq.get(float(d.frequency_hz))
            key = f"{d.frequency_hz:g}Hz"
        if lamp is None or key is None:
            continue
        rank = (not d.ambiguous, not d.cut_by_border, d.confidence)
        if key not in best or rank > best[key][0]:
            best[key] = (rank, lamp, d)
    used = sorted(best)
    found = [best[k][2] for k in used]
    world = np.array([best[k][1].position for k in used], dtype=np.float64).reshape(-1, 3)
    pixels = np.array([d.center for d in found], dtype=np.float64).reshape(-1, 2)
    sigma = np.array([centre_sigma_px(d) for d in found], dtype=np.float64)
    sizes = [best[k][1].diameter_m for k in used]
    diameter = None
    if used and all(d is not None for d in sizes):
        diameter = np.array(sizes, dtype=np.float64)
    tentative = np.array([d.ambiguous for d in found], dtype=bool)

    def solve(
        sig: FloatArray | float, initial: tuple[FloatArray, FloatArray] | None
    ) -> PoseSolution:
        return solve_pose_tentative(
            world,
            pixels,
            camera,
            tentative,
            gravity_cam=gravity_cam,
            heading_deg=heading_deg,
            pixel_sigma=sig,
            lamp_diameter_m=diameter,
            initial_pose=initial,
        )

    sol = solve(sigma if used else 1.0, None)
    if sol.ok and sol.r_wc is not None and sol.position is not None and diameter is not None:
        full, clipped = predicted_boxes(camera, Pose(sol.position, sol.r_wc), world, diameter)
        extra = np.array(
            [
                size_sigma_px(d, (float(f[0]), float(f[1])), (float(c[0]), float(c[1])))
                for d, f, c in zip(found, full, clipped, strict=True)
            ]
        )
        kept = sol.inlier_mask if sol.inlier_mask is not None else np.ones(len(used), bool)
        doubted = np.where(kept, np.hypot(sigma, extra), sigma)  # the dropped stay outliers
        if bool(np.any(doubted > 1.5 * sigma)):
            again = solve(doubted, (sol.r_wc, sol.position))
            sol = again if again.ok else sol
    dropped = [used[d.index] for d in sol.dropped]
    left_out = [used[i] for i in unconfirmed(sol, tentative)]
    elapsed = (time.perf_counter() - t0) * 1e3
    return LocateResult(sol, dec, used, elapsed, dropped, left_out)
