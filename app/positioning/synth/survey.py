"""Pure survey simulator for lamp-map calibration (:mod:`app.positioning.calibration.survey`).

A robot with an upward camera drives a *stop-and-go* route (frames only while standing at stops
along boustrophedon lanes) or a *zig-zag* route (continuous diagonal legs, frames at a fixed rate
while moving) under a known lamp map (ITF UIDs or FDMA frequencies). Its SLAM pose carries a
slowly varying error (Ornstein-Uhlenbeck drift, like a LIDAR SLAM: about 2 cm and 1 deg) plus a
small per-frame jitter; while moving, a pose/image synchronisation error and motion blur add to
it. Detections get pixel noise, FDMA frequency noise (~100 Hz), occasional wrong identities,
missed lamps and spurious blobs. The output is a list of
:class:`~app.positioning.calibration.survey.SurveySample` and the ground truth.

Conventions: see :mod:`app.positioning`. World x east / y north / z up, metres; yaw
counter-clockwise from +x in degrees. The robot's *map frame* (the frame its reported poses and
the calibrated map live in) is the world frame moved by ``map_from_world = (dx, dy, dyaw_deg)``
(default identity): ``p_map = Rz(dyaw) @ p_world + (dx, dy, 0)``. Reported poses are the camera
``(x, y, z, yaw_deg)`` in the map frame; ``pose_sigma_m`` is the horizontal RMS
(``sqrt(sx^2 + sy^2)``) of the drift; all sigmas are 1-sigma. Randomness comes from ``rng``
(a Generator, a seed or None).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from app.positioning.calibration.survey import Detection, SurveyResult, SurveySample
from app.positioning.camera import CameraModel
from app.positioning.geometry import FloatArray, Pose, rot_z
from app.positioning.synth.render import RngLike, as_rng

__all__ = [
    "PAPER_FREQUENCIES_HZ",
    "Route",
    "SimLamp",
    "SimulatedSurvey",
    "SurveyNoise",
    "match_lamps",
    "mixed_site_lamps",
    "paper_fdma_lamps",
    "rpi_bed_lamps",
    "rpi_camera",
    "simulate_survey",
    "stop_and_go_route",
    "stops_route",
    "warehouse_itf_lamps",
    "zigzag_route",
]

#: The four FDMA lamps of *Calibrating a VLP system with a mobile robot* (docs/references.md).
PAPER_FREQUENCIES_HZ = (1570.0, 2030.0, 2870.0, 4920.0)


@dataclass(frozen=True)
class SimLamp:
    """A ground-truth lamp: ``position`` (3,) in world metres, an ITF ``uid`` or FDMA
    ``frequency_hz``."""

    position: FloatArray
    uid: str | None = None
    frequency_hz: float | None = None

    @property
    def key(self) -> str:
        return self.uid if self.uid is not None else f"f{round(self.frequency_hz or 0.0)}"


def paper_fdma_lamps(height_m: float = 1.5) -> list[SimLamp]:
    """That paper's test bed: 4 FDMA lamps (1.57, 2.03, 2.87, 4.92 kHz), ~1.4 m apart at 1.5 m."""
    xy = [(0.0, 0.0), (1.45, 0.10), (0.15, 1.35), (1.55, 1.50)]
    return [
        SimLamp(np.array([x, y, height_m]), frequency_hz=f)
        for (x, y), f in zip(xy, PAPER_FREQUENCIES_HZ, strict=True)
    ]


def warehouse_itf_lamps(
    nx: int = 8, ny: int = 5, spacing_m: float = 2.5, height_m: float = 4.0, first_uid: int = 1001
) -> list[SimLamp]:
    """An ``nx`` x ``ny`` grid of ITF lamps (UIDs from ``first_uid``), origin at the first lamp."""
    return [
        SimLamp(
            np.array([i * spacing_m, j * spacing_m, height_m]), uid=f"{first_uid + j * nx + i:04d}"
        )
        for j in range(ny)
        for i in range(nx)
    ]


def rpi_bed_lamps(
    spacing_m: float = 0.62, height_m: float = 2.04, first_uid: int = 1201
) -> list[SimLamp]:
    """The test bed of *Real-time VLP on a Raspberry Pi* (docs/references.md): 3 x 3 ITF lamps
    ``spacing_m`` apart at ``height_m``, centred on the origin, UIDs from ``first_uid``."""
    return [
        SimLamp(np.array([i * spacing_m, j * spacing_m, height_m]), uid=f"{first_uid + k:04d}")
        for k, (j, i) in enumerate((j, i) for j in (-1, 0, 1) for i in (-1, 0, 1))
    ]


def mixed_site_lamps(
    nx: int = 4, ny: int = 3, spacing_m: float = 1.5, height_m: float = 3.0
) -> list[SimLamp]:
    """A mixed site: an ``nx`` x ``ny`` grid, ITF lamps (UIDs from 2001) except the four corner
    lamps, which are FDMA at the four frequencies of the mobile-robot calibration paper."""
    corners = [(0, 0), (nx - 1, 0), (0, ny - 1), (nx - 1, ny - 1)]
    out: list[SimLamp] = []
    for j in range(ny):
        for i in range(nx):
            pos = np.array([i * spacing_m, j * spacing_m, height_m])
            if (i, j) in corners:
                out.append(SimLamp(pos, frequency_hz=PAPER_FREQUENCIES_HZ[corners.index((i, j))]))
            else:
                out.append(SimLamp(pos, uid=f"{2001 + j * nx + i:04d}"))
    return out


def rpi_camera() -> CameraModel:
    """RPi camera v2-like: 3280 x 2464, 3.04 mm lens on 1.12 um pixels (62 x 49 deg), mild
    barrel distortion."""
    return CameraModel(
        width=3280,
        height=2464,
        fx=2714.0,
        fy=2714.0,
        cx=1639.5,
        cy=1231.5,
        dist=(0.02, -0.01, 0.0, 0.0, 0.0),
    )


@dataclass(frozen=True)
class Route:
    """Frame times ``t`` (N,) s, camera ``xy`` (N, 2) and heading ``yaw_deg`` (N,) in the world,
    velocity ``vel`` (N, 2) m/s (zero at stops), and the route ``kind``."""

    t: FloatArray
    xy: FloatArray
    yaw_deg: FloatArray
    vel: FloatArray
    kind: str

    def __len__(self) -> int:
        return len(self.t)


def _polyline(waypoints: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Segment start points (S, 2) and cumulative arc length at each waypoint (S + 1,)."""
    seg = np.diff(waypoints, axis=0)
    return waypoints, np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])


def _at_arclength(
    waypoints: FloatArray, cum: FloatArray, s: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Points (N, 2) and unit directions (N, 2) at arc lengths ``s`` (N,)."""
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(cum) - 2)
    seg = waypoints[k + 1] - waypoints[k]
    length = np.maximum(np.linalg.norm(seg, axis=1), 1e-12)
    direction = seg / length[:, None]
    frac = (s - cum[k])[:, None]
    return waypoints[k] + frac * direction, direction


def _check_bounds(bounds: tuple[float, float, float, float], spacing: float) -> None:
    xmin, ymin, xmax, ymax = bounds
    if not (xmax > xmin and ymax > ymin):
        raise ValueError("bounds must be (xmin, ymin, xmax, ymax) with xmax > xmin, ymax > ymin")
    if not spacing > 0:
        raise ValueError("lane spacing must be positive")


def stop_and_go_route(
    bounds: tuple[float, float, float, float],
    lane_spacing_m: float = 0.2,
    stop_spacing_m: float = 0.1,
    *,
    frames_per_stop: int = 3,
    frame_interval_s: float = 0.1,
    speed_mps: float = 0.3,
    settle_s: float = 0.5,
) -> Route:
    """Boustrophedon lanes along x, ``lane_spacing_m`` apart; the robot stops every
    ``stop_spacing_m``, settles, and takes ``frames_per_stop`` frames standing still."""
    _check_bounds(bounds, lane_spacing_m)
    xmin, ymin, xmax, ymax = bounds
    ys = np.arange(ymin, ymax + 1e-9, lane_spacing_m)
    xs = np.arange(xmin, xmax + 1e-9, stop_spacing_m)
    t, pts, yaws = [], [], []
    now = 0.0
    last: FloatArray | None = None
    for lane, y in enumerate(ys):
        order = xs if lane % 2 == 0 else xs[::-1]
        yaw = 0.0 if lane % 2 == 0 else 180.0
        for x in order:
            p = np.array([x, y])
            if last is not None:
                now += float(np.linalg.norm(p - last)) / speed_mps + settle_s
            for _ in range(frames_per_stop):
                t.append(now)
                pts.append(p)
                yaws.append(yaw)
                now += frame_interval_s
            last = p
    n = len(t)
    return Route(np.asarray(t), np.vstack(pts), np.asarray(yaws), np.zeros((n, 2)), "stop_and_go")


def stops_route(
    stops: FloatArray,
    *,
    frames_per_stop: int = 8,
    frame_interval_s: float = 0.1,
    speed_mps: float = 0.3,
    settle_s: float = 0.5,
    yaw_deg: float = 0.0,
) -> Route:
    """The robot drives to each of ``stops`` (S, 2) in turn, settles, and takes
    ``frames_per_stop`` frames standing still, heading ``yaw_deg``."""
    pts_in = np.asarray(stops, dtype=np.float64).reshape(-1, 2)
    if len(pts_in) == 0:
        raise ValueError("stops must not be empty")
    t, pts = [], []
    now = 0.0
    for k, p in enumerate(pts_in):
        if k:
            now += float(np.linalg.norm(p - pts_in[k - 1])) / speed_mps + settle_s
        for _ in range(frames_per_stop):
            t.append(now)
            pts.append(p)
            now += frame_interval_s
    n = len(t)
    return Route(
        np.asarray(t), np.vstack(pts), np.full(n, float(yaw_deg)), np.zeros((n, 2)), "stops"
    )


def zigzag_route(
    bounds: tuple[float, float, float, float],
    lane_spacing_m: float = 0.2,
    *,
    speed_mps: float = 0.3,
    frame_rate_hz: float = 10.0,
) -> Route:
    """Continuous zig-zag: diagonal legs between ``ymin`` and ``ymax``, advancing
    ``lane_spacing_m / 2`` in x per leg (so neighbouring legs are at most ``lane_spacing_m``
    apart), at ``speed_mps``, frames at ``frame_rate_hz`` while moving."""
    _check_bounds(bounds, lane_spacing_m)
    xmin, ymin, xmax, ymax = bounds
    half = 0.5 * lane_spacing_m
    xs = np.arange(xmin, xmax + half, half)
    wps = np.column_stack([xs, np.where(np.arange(len(xs)) % 2 == 0, ymin, ymax)])
    wps, cum = _polyline(wps)
    s = np.arange(0.0, cum[-1], speed_mps / frame_rate_hz)
    xy, direction = _at_arclength(wps, cum, s)
    yaw = np.degrees(np.arctan2(direction[:, 1], direction[:, 0]))
    return Route(s / speed_mps, xy, yaw, direction * speed_mps, "zigzag")


@dataclass(frozen=True)
class SurveyNoise:
    """Noise model. Drift: OU with stationary horizontal RMS ``pose_sigma_m`` and yaw std
    ``yaw_sigma_deg``, correlation time ``drift_tau_s``; white ``jitter_m`` / ``jitter_yaw_deg``
    per frame; reported camera height noise ``height_sigma_m``; unreported true tilt
    ``tilt_sigma_deg`` per frame. While moving: pose/image sync error ``latency_sigma_s`` and
    blur ``blur_px_per_mps``. Detections: ``pixel_sigma``, ``frequency_sigma_hz``, detection
    probability ``detect_prob``, wrong identity ``misdetect_prob``, ``spurious_per_frame``
    (Poisson mean), border margin ``edge_margin_px``, ``max_range_m`` (None: unlimited).
    ``report_cov``: samples carry the drift covariance (else None).

    Dead reckoning (``odometry_m_per_sqrt_m`` set): the reported poses integrate noisy odometry
    from the true start instead of the drift above: between consecutive samples the body-frame
    displacement gets white noise of variance ``odometry_m_per_sqrt_m^2 * distance`` per axis,
    the heading ``odometry_yaw_deg_per_sqrt_m^2 * distance + turn_yaw_deg_per_sqrt_deg^2 *
    |turn| + gyro_yaw_deg_per_sqrt_s^2 * dt``, so the error is a random walk growing with the
    distance and the time; ``report_cov`` then gives each sample the covariance of (x, y, yaw)
    propagated as an odometry node does (growing), plus the jitter's and the height's."""

    pose_sigma_m: float = 0.02
    yaw_sigma_deg: float = 1.0
    drift_tau_s: float = 10.0
    jitter_m: float = 0.003
    jitter_yaw_deg: float = 0.1
    height_sigma_m: float = 0.003
    tilt_sigma_deg: float = 0.1
    latency_sigma_s: float = 0.02
    blur_px_per_mps: float = 10.0
    pixel_sigma: float = 0.7
    frequency_sigma_hz: float = 100.0
    detect_prob: float = 0.97
    misdetect_prob: float = 0.02
    spurious_per_frame: float = 0.01
    edge_margin_px: float = 40.0
    max_range_m: float | None = None
    report_cov: bool = True
    odometry_m_per_sqrt_m: float | None = None
    odometry_yaw_deg_per_sqrt_m: float = 0.5
    turn_yaw_deg_per_sqrt_deg: float = 0.05
    gyro_yaw_deg_per_sqrt_s: float = 0.02


@dataclass(frozen=True)
class SimulatedSurvey:
    """Samples and truth: ``lamps`` in the world, ``lamps_map`` the same lamps in the robot's map
    frame, ``true_poses`` (N, 6) world (x, y, z, yaw, pitch, roll), ``reported_poses`` (N, 4)
    map frame (x, y, z, yaw)."""

    samples: list[SurveySample]
    lamps: list[SimLamp]
    lamps_map: list[SimLamp]
    true_poses: FloatArray
    reported_poses: FloatArray
    camera: CameraModel
    route: Route
    map_from_world: tuple[float, float, float] = (0.0, 0.0, 0.0)
    meta: dict[str, float] = field(default_factory=dict)


def _ou(t: FloatArray, sigma: float, tau: float, rng: np.random.Generator) -> FloatArray:
    """Stationary Ornstein-Uhlenbeck samples (N,) at times ``t`` (N,) sorted."""
    out = np.empty(len(t))
    if len(t) == 0:
        return out
    out[0] = rng.normal(0.0, sigma)
    dt = np.diff(t)
    a = np.exp(-np.maximum(dt, 0.0) / tau)
    noise = rng.normal(0.0, 1.0, len(dt)) * sigma * np.sqrt(1.0 - a**2)
    for k in range(1, len(t)):
        out[k] = a[k - 1] * out[k - 1] + noise[k - 1]
    return out


def _dead_reckoning(
    route: Route, nz: SurveyNoise, gen: np.random.Generator
) -> tuple[FloatArray, FloatArray]:
    """Error (N, 3) of dead-reckoned poses (x, y in m, yaw in deg; reported minus true) and the
    propagated covariance (N, 3, 3) of (x, y, yaw_deg)."""
    n = len(route)
    k_d = float(nz.odometry_m_per_sqrt_m or 0.0)
    k_y, k_t, k_g = (
        math.radians(nz.odometry_yaw_deg_per_sqrt_m),
        math.radians(nz.turn_yaw_deg_per_sqrt_deg) / math.sqrt(math.radians(1.0)),
        math.radians(nz.gyro_yaw_deg_per_sqrt_s),
    )
    err = np.zeros((n, 3))
    cov = np.zeros((n, 3, 3))
    xy = route.xy[0].astype(np.float64).copy()
    yaw = math.radians(float(route.yaw_deg[0]))
    p = np.zeros((3, 3))  # x, y, yaw (rad)
    for k in range(1, n):
        d_world = route.xy[k] - route.xy[k - 1]
        th0 = math.radians(float(route.yaw_deg[k - 1]))
        turn = math.radians(
            (float(route.yaw_deg[k] - route.yaw_deg[k - 1]) + 180.0) % 360.0 - 180.0
        )
        dt = max(0.0, float(route.t[k] - route.t[k - 1]))
        c0, s0 = math.cos(th0), math.sin(th0)
        d_body = np.array([c0 * d_world[0] + s0 * d_world[1], -s0 * d_world[0] + c0 * d_world[1]])
        dist = float(np.hypot(*d_world))
        var_d = k_d**2 * dist
        var_y = k_y**2 * dist + k_t**2 * abs(turn) + k_g**2 * dt
        d_meas = d_body + gen.normal(0.0, math.sqrt(var_d), 2)
        c, sn = math.cos(yaw), math.sin(yaw)
        step = np.array([c * d_meas[0] - sn * d_meas[1], sn * d_meas[0] + c * d_meas[1]])
        f = np.eye(3)
        f[0, 2], f[1, 2] = -step[1], step[0]
        g = np.zeros((3, 2))
        g[:2, :2] = [[c, -sn], [sn, c]]
        p = f @ p @ f.T + var_d * (g @ g.T)
        xy = xy + step
        yaw += turn + float(gen.normal(0.0, math.sqrt(var_y)))
        p[2, 2] += var_y
        true_yaw = math.radians(float(route.yaw_deg[k]))
        err[k, :2] = xy - route.xy[k]
        err[k, 2] = math.degrees((yaw - true_yaw + math.pi) % (2 * math.pi) - math.pi)
        cov[k] = p
    to_deg = np.diag([1.0, 1.0, math.degrees(1.0)])
    return err, np.asarray(to_deg @ cov @ to_deg, dtype=np.float64)


def simulate_survey(
    lamps: Sequence[SimLamp],
    camera: CameraModel,
    route: Route,
    *,
    camera_height_m: float = 0.2,
    noise: SurveyNoise | None = None,
    map_from_world: tuple[float, float, float] = (0.0, 0.0, 0.0),
    rng: RngLike = None,
) -> SimulatedSurvey:
    """Drive ``route`` under ``lamps`` with ``camera`` at ``camera_height_m``; see the module."""
    nz = noise or SurveyNoise()
    gen = as_rng(rng)
    if not lamps:
        raise ValueError("no lamps to survey")
    world = np.vstack([lamp.position for lamp in lamps])
    if not float(world[:, 2].min()) > camera_height_m:
        raise ValueError("lamps must be above the camera")
    n = len(route)
    t = route.t
    ax_sigma = nz.pose_sigma_m / math.sqrt(2.0)
    dr_cov: FloatArray | None = None
    if nz.odometry_m_per_sqrt_m is not None:
        err, dr_cov = _dead_reckoning(route, nz, gen)
    else:
        err = np.column_stack(
            [
                _ou(t, ax_sigma, nz.drift_tau_s, gen),
                _ou(t, ax_sigma, nz.drift_tau_s, gen),
                _ou(t, nz.yaw_sigma_deg, nz.drift_tau_s, gen),
            ]
        )
    err[:, :2] += gen.normal(0.0, nz.jitter_m, (n, 2))
    err[:, 2] += gen.normal(0.0, nz.jitter_yaw_deg, n)
    speed = np.linalg.norm(route.vel, axis=1)
    moving = speed > 1e-9
    lat = gen.normal(0.0, nz.latency_sigma_s, n) * moving
    err[:, :2] += route.vel * lat[:, None]
    tilt = gen.normal(0.0, nz.tilt_sigma_deg, (n, 2))
    z_rep = camera_height_m + gen.normal(0.0, nz.height_sigma_m, n)

    dx, dy, dyaw = map_from_world
    r_mw = rot_z(math.radians(dyaw))[:2, :2]
    rep_xy_world = route.xy + err[:, :2]
    rep_xy = rep_xy_world @ r_mw.T + np.array([dx, dy])
    rep_yaw = (route.yaw_deg + err[:, 2] + dyaw + 180.0) % 360.0 - 180.0
    cov: FloatArray | None = None
    covs: list[FloatArray | None] = [None] * n
    if nz.report_cov and dr_cov is not None:
        for k in range(n):
            c4 = np.diag(
                [nz.jitter_m**2, nz.jitter_m**2, nz.height_sigma_m**2, nz.jitter_yaw_deg**2]
            )
            rw = dr_cov[k]
            c4[np.ix_([0, 1, 3], [0, 1, 3])] += 0.5 * (rw + rw.T)
            if any(map_from_world):
                r4 = np.eye(4)
                r4[:2, :2] = r_mw
                c4 = r4 @ c4 @ r4.T
            covs[k] = c4
    elif nz.report_cov:
        var_xy = ax_sigma**2 + nz.jitter_m**2
        cov = np.diag(
            [var_xy, var_xy, nz.height_sigma_m**2, nz.yaw_sigma_deg**2 + nz.jitter_yaw_deg**2]
        )
        covs = [cov] * n

    n_itf = sum(lamp.uid is not None for lamp in lamps)
    samples: list[SurveySample] = []
    true_poses = np.column_stack([route.xy, np.full(n, camera_height_m), route.yaw_deg, tilt])
    # Lens distortion polynomials fold far off-axis points back into the image: only points
    # inside the (undistorted) field of view are projected.
    border = np.array(
        [
            [-0.5, -0.5],
            [camera.width - 0.5, -0.5],
            [-0.5, camera.height - 0.5],
            [camera.width - 0.5, camera.height - 0.5],
            [camera.cx, -0.5],
            [-0.5, camera.cy],
            [camera.cx, camera.height - 0.5],
            [camera.width - 0.5, camera.cy],
        ]
    )
    fov = np.abs(camera.normalized(border)).max(axis=0) * 1.05
    for k in range(n):
        pose = Pose.from_ypr(
            float(route.xy[k, 0]),
            float(route.xy[k, 1]),
            camera_height_m,
            float(route.yaw_deg[k]),
            float(tilt[k, 0]),
            float(tilt[k, 1]),
        )
        p_c = pose.world_to_camera(world)
        front = p_c[:, 2] > 1e-6
        in_fov = np.all(
            np.abs(p_c[:, :2]) <= fov * np.where(front, p_c[:, 2], 0.0)[:, None], axis=1
        )
        uv, _ = camera.project(world, pose)
        vis = front & in_fov & camera.in_image(uv, margin_px=nz.edge_margin_px)
        if nz.max_range_m is not None:
            vis &= np.linalg.norm(world - pose.position, axis=1) <= nz.max_range_m
        vis &= gen.random(len(world)) < nz.detect_prob
        sig_px = math.hypot(nz.pixel_sigma, nz.blur_px_per_mps * float(speed[k]))
        dets: list[Detection] = []
        for i in np.flatnonzero(vis):
            u, v = uv[i] + gen.normal(0.0, sig_px, 2)
            lamp = lamps[int(i)]
            wrong = gen.random() < nz.misdetect_prob
            dets.append(_detection(lamp.uid, lamp.frequency_hz, float(u), float(v), wrong, nz, gen))
        for _ in range(int(gen.poisson(nz.spurious_per_frame))):
            u = float(gen.uniform(0, camera.width - 1))
            v = float(gen.uniform(0, camera.height - 1))
            mixed = 0 < n_itf < len(lamps)
            is_itf = bool(gen.random() < n_itf / len(lamps)) if mixed else n_itf > 0
            dets.append(
                _detection("0000" if is_itf else None, None if is_itf else 1.0, u, v, True, nz, gen)
            )
        samples.append(
            SurveySample(
                ts=float(t[k]),
                pose=(float(rep_xy[k, 0]), float(rep_xy[k, 1]), float(z_rep[k]), float(rep_yaw[k])),
                pose_cov=covs[k],
                detections=dets,
            )
        )
    lamps_map = [
        SimLamp(
            np.concatenate([lamp.position[:2] @ r_mw.T + np.array([dx, dy]), lamp.position[2:]]),
            lamp.uid,
            lamp.frequency_hz,
        )
        for lamp in lamps
    ]
    reported = np.column_stack([rep_xy, z_rep, rep_yaw])
    return SimulatedSurvey(
        samples, list(lamps), lamps_map, true_poses, reported, camera, route, map_from_world
    )


def _detection(
    uid: str | None,
    freq: float | None,
    u: float,
    v: float,
    wrong: bool,
    nz: SurveyNoise,
    gen: np.random.Generator,
) -> Detection:
    if uid is not None:
        return Detection(f"{int(gen.integers(0, 10000)):04d}" if wrong else uid, None, u, v)
    assert freq is not None
    f = (
        float(gen.uniform(1000.0, 6000.0))
        if wrong
        else freq + float(gen.normal(0.0, nz.frequency_sigma_hz))
    )
    return Detection(None, max(f, 1.0), u, v)


def match_lamps(
    result: SurveyResult, truth: Sequence[SimLamp], *, max_frequency_error_hz: float = 300.0
) -> list[tuple[int, int]]:
    """Pairs (truth index, result index): same UID, or for FDMA the closest frequencies
    (greedy, each used once, within ``max_frequency_error_hz``)."""
    pairs: list[tuple[int, int]] = []
    by_uid = {lamp.uid: j for j, lamp in enumerate(result.lamps) if lamp.uid is not None}
    cand: list[tuple[float, int, int]] = []
    for i, t in enumerate(truth):
        if t.uid is not None:
            if t.uid in by_uid:
                pairs.append((i, by_uid[t.uid]))
        elif t.frequency_hz is not None:
            for j, lamp in enumerate(result.lamps):
                if lamp.frequency_hz is not None:
                    err = abs(lamp.frequency_hz - t.frequency_hz)
                    if err <= max_frequency_error_hz:
                        cand.append((err, i, j))
    used_t: set[int] = set()
    used_e: set[int] = set()
    for _, i, j in sorted(cand):
        if i not in used_t and j not in used_e:
            pairs.append((i, j))
            used_t.add(i)
            used_e.add(j)
    return sorted(pairs)
