"""Synthetic observations: what an agent's camera and sensors report at a given time.

Given an :class:`~app.sim.scenarios.AgentSpec` and the lamps of its floor, project the lamp
centres with the agent's camera, keep those in front and fully inside the image, add Gaussian
pixel noise and the occasional failed UID decode, and add the sensor fields of the contract's
observation body (``gravity_cam``, ``heading_deg`` for phones, ``odometry`` for robots).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.positioning.geometry import gravity_in_camera
from app.sim.motion import MotionState
from app.sim.scenarios import AgentSpec, LampDict


@dataclass(frozen=True)
class NoiseModel:
    pixel_noise_px: float = 0.5
    gravity_noise: float = 0.005  # per-axis std of the unit vector (about 0.3 deg)
    compass_noise_deg: float = 3.0
    odometry_noise: float = 0.02  # relative
    drop_prob: float = 0.0  # probability that a visible lamp's UID fails to decode
    margin_px: float = 4.0  # the whole lamp disc must be at least this far inside the image


@dataclass(frozen=True)
class Observation:
    body: dict[str, Any]
    truth: MotionState
    visible: int


class FloorLamps:
    """Lamp UIDs, centres (N, 3) and diameters (N,) of one floor."""

    def __init__(self, lamps: list[LampDict]) -> None:
        self.uids = [str(lamp["uid"]) for lamp in lamps]
        self.xyz = np.array([[lamp["x"], lamp["y"], lamp["z"]] for lamp in lamps], dtype=float)
        self.xyz = self.xyz.reshape(-1, 3)
        self.diameter = np.array([float(lamp.get("diameter_m") or 0.175) for lamp in lamps])
        self.records = [dict(lamp) for lamp in lamps]


def visible_lamps(
    spec: AgentSpec, lamps: FloorLamps, state: MotionState, margin_px: float = 4.0
) -> tuple[list[int], np.ndarray]:
    """Indices of the lamps fully in view and their exact pixel centres (M, 2)."""
    if not lamps.uids:
        return [], np.empty((0, 2))
    pose = state.pose
    uv, in_front = spec.camera.project(lamps.xyz, pose)
    depth = pose.world_to_camera(lamps.xyz)[:, 2]
    radius_px = spec.camera.fx * lamps.diameter / 2.0 / np.maximum(depth, 1e-6)
    m = margin_px + radius_px
    cam = spec.camera
    ok = (
        in_front
        & (uv[:, 0] >= -0.5 + m)
        & (uv[:, 0] <= cam.width - 0.5 - m)
        & (uv[:, 1] >= -0.5 + m)
        & (uv[:, 1] <= cam.height - 0.5 - m)
    )
    idx = [int(i) for i in np.flatnonzero(ok)]
    return idx, uv[idx]


def make_observation(
    spec: AgentSpec,
    lamps: FloorLamps,
    t: float,
    ts: float,
    rng: np.random.Generator,
    noise: NoiseModel | None = None,
    *,
    include_pose: bool = False,
) -> Observation:
    """Observation body for ``POST /agents/{id}/observations`` at simulation time ``t``.

    ``ts`` is the wall-clock stamp sent (``time.time()``); ``include_pose`` adds the true pose as
    the agent's own estimate (the server then validates it).
    """
    noise = noise or NoiseModel()
    state = spec.motion.state(t)
    idx, uv = visible_lamps(spec, lamps, state, noise.margin_px)
    if noise.pixel_noise_px > 0 and len(idx):
        uv = uv + rng.normal(0.0, noise.pixel_noise_px, uv.shape)
    obs_lamps = []
    for k, i in enumerate(idx):
        if noise.drop_prob > 0 and rng.random() < noise.drop_prob:
            continue
        obs_lamps.append(
            {"uid": lamps.uids[i], "u": round(float(uv[k, 0]), 3), "v": round(float(uv[k, 1]), 3)}
        )
    g = gravity_in_camera(state.pose.r_wc)
    if noise.gravity_noise > 0:
        g = g + rng.normal(0.0, noise.gravity_noise, 3)
    g = g / np.linalg.norm(g)
    body: dict[str, Any] = {
        "ts": ts,
        "lamps": obs_lamps,
        "gravity_cam": [round(float(c), 6) for c in g],
    }
    if spec.kind == "phone":
        heading = state.yaw_deg + float(rng.normal(0.0, noise.compass_noise_deg))
        body["heading_deg"] = round((heading + 180.0) % 360.0 - 180.0, 3)
    else:
        scale = 1.0 + float(rng.normal(0.0, noise.odometry_noise))
        body["odometry"] = {
            "v": round(state.v * scale, 4),
            "omega": round(state.omega * scale, 5),
        }
    if include_pose:
        body["pose"] = {
            "x": round(state.x, 4),
            "y": round(state.y, 4),
            "z": round(state.z, 4),
            "yaw_deg": round(state.yaw_deg, 3),
        }
    return Observation(body, state, len(idx))


def position_error(pose: dict[str, Any], truth: MotionState) -> tuple[float, float]:
    """(horizontal, 3-D) distance in metres between a returned pose and the truth."""
    dx = float(pose["x"]) - truth.x
    dy = float(pose["y"]) - truth.y
    dz = float(pose.get("z", truth.z)) - truth.z
    return math.hypot(dx, dy), math.sqrt(dx * dx + dy * dy + dz * dz)
