"""Lamp-map calibration from a robot survey: pure pipeline.

A robot that knows its own pose (LIDAR SLAM, odometry) drives under the lamps with an upward
camera; every frame gives detections ``(identity, u, v)`` where the identity is an ITF UID or an
FDMA frequency. :func:`calibrate_survey` turns the samples into a lamp map without being told how
many lamps there are:

1. *Back-projection*: every detection is a ray from the camera centre; it meets the lamp plane
   ``z = lamp_height_m``. The height is given, or estimated (:func:`triangulate_rays`, the least
   squares closest point of the rays of one identity seen from several poses, then the weighted
   median over identities, then refined jointly in step 4).
2. *Identities*: a UID is its own identity; FDMA frequencies (measured with ~100 Hz noise) are
   clustered in 1-D without knowing the number of lamps (:func:`cluster_frequencies`).
3. *The filters of the survey paper, in order* (*Calibrating a VLP system with a mobile
   robot*, docs/references.md), on the back-projected positions of the detections
   within ``center_radius_px`` of the principal point: per-identity 2-sigma outlier removal
   (:func:`sigma_filter`), averaging (:func:`average_positions`), minimum occurrences
   (:func:`min_occurrence_filter`), spatial filter (:func:`spatial_filter`, minimum lamp spacing)
   and, for FDMA, spectral filter (:func:`spectral_filter`, minimum frequency spacing).
4. *Beyond that paper*: a joint refinement of the lamps and the robot's poses
   (:func:`~app.positioning.calibration.bundle.adjust_bundle`) from the reprojection error of all
   detections, the reported poses a prior whose error is a slowly varying drift (a Gauss-Markov
   process over time, ``pose_correlation_s``) plus per-frame jitter (``pose_jitter_share``), or,
   for dead-reckoned poses, a random walk (``pose_model``); a per-lamp covariance and
   ``spread_m``.

The map in the site frame (anchor lamps) and the frame-free metric:
:mod:`app.positioning.calibration.align`.

Conventions: see :mod:`app.positioning`. World (the robot's map frame) x east / y north / z up,
metres; yaw counter-clockwise from +x, degrees. A sample's ``pose`` is ``(x, y, z, yaw_deg)`` of
the *camera* (z = camera height), with optional ``pitch_deg`` / ``roll_deg`` (default 0: a level
upward camera), so ``R_wc = Rz(yaw) @ Ry(pitch) @ Rx(roll)``. ``pose_cov`` (4, 4) is the
covariance of ``(x, y, z, yaw_deg)`` in the units of the pose (m^2, m*deg, deg^2). Pixels
``(u, v)`` are as the sensor sees them (distorted; ``CameraModel.dist`` is removed here); the
"image centre" is the principal point ``(cx, cy)``. Sigmas are 1-sigma; ``spread_m`` is the
horizontal 1-sigma radius ``sqrt(cov_xx + cov_yy)`` of a lamp position. Identities are strings:
``"uid:<uid>"`` for ITF lamps and ``"fdma:<k>"`` for FDMA frequency clusters. Bad input raises
``ValueError`` with a message naming the field (the API maps it to 422); a valid survey that
yields nothing gives an empty map with ``warnings``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray

from app.positioning.calibration.bundle import adjust_bundle, pose_covariance_grows, rotations_wc
from app.positioning.camera import CameraModel
from app.positioning.geometry import FloatArray

__all__ = [
    "CalibratedLamp",
    "CalibrationConfig",
    "Detection",
    "DroppedLamp",
    "FrequencyClusters",
    "LampCandidate",
    "RayFit",
    "SurveyResult",
    "SurveySample",
    "SurveyStats",
    "average_positions",
    "backproject_to_plane",
    "calibrate_survey",
    "cluster_frequencies",
    "min_occurrence_filter",
    "sigma_filter",
    "spatial_filter",
    "spectral_filter",
    "triangulate_rays",
]

IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


# ------------------------------------------------------------------------------ input types


def _finite(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(float(x))


@dataclass(frozen=True)
class Detection:
    """One lamp seen in one frame: an ITF ``uid`` or an FDMA ``frequency_hz``, at pixel (u, v).

    At least one identity is required; when both are given the UID is the identity.
    """

    uid: str | None
    frequency_hz: float | None
    u: float
    v: float

    def __post_init__(self) -> None:
        if self.uid is None and self.frequency_hz is None:
            raise ValueError("detection needs a uid or a frequency_hz")
        if self.uid is not None and (not isinstance(self.uid, str) or not self.uid.strip()):
            raise ValueError(f"detection uid must be a non-empty string, got {self.uid!r}")
        if self.frequency_hz is not None and not (
            _finite(self.frequency_hz) and float(self.frequency_hz) > 0.0
        ):
            raise ValueError(
                f"detection frequency_hz must be finite and positive, got {self.frequency_hz!r}"
            )
        if not (_finite(self.u) and _finite(self.v)):
            raise ValueError(f"detection pixel (u, v) must be finite, got ({self.u!r}, {self.v!r})")


@dataclass(frozen=True, eq=False)
class SurveySample:
    """One frame of the survey: time ``ts`` (s), camera ``pose`` (x, y, z, yaw_deg) in the map
    frame, its covariance ``pose_cov`` (4, 4) or None (the config default is used), and the
    frame's detections. ``pitch_deg`` / ``roll_deg``: camera tilt, default level."""

    ts: float
    pose: tuple[float, float, float, float]
    pose_cov: FloatArray | None
    detections: Sequence[Detection]
    pitch_deg: float = 0.0
    roll_deg: float = 0.0

    def __post_init__(self) -> None:
        if not _finite(self.ts):
            raise ValueError(f"sample ts must be a finite number, got {self.ts!r}")
        pose = tuple(self.pose)
        if len(pose) != 4 or not all(_finite(p) for p in pose):
            raise ValueError(
                f"sample pose must be 4 finite numbers (x, y, z, yaw_deg), got {pose!r}"
            )
        object.__setattr__(self, "pose", tuple(float(p) for p in pose))
        if not (_finite(self.pitch_deg) and _finite(self.roll_deg)):
            raise ValueError("sample pitch_deg and roll_deg must be finite")
        if abs(float(self.pitch_deg)) >= 80.0 or abs(float(self.roll_deg)) >= 80.0:
            raise ValueError("sample pitch_deg / roll_deg must be within +-80 deg (upward camera)")
        if self.pose_cov is not None:
            try:
                cov = np.asarray(self.pose_cov, dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError("sample pose_cov must be a numeric 4x4 matrix") from None
            if cov.shape != (4, 4) or not np.all(np.isfinite(cov)):
                raise ValueError(
                    f"sample pose_cov must be a finite 4x4 matrix, got shape {cov.shape}"
                )
            if not np.allclose(cov, cov.T, atol=1e-12 + 1e-9 * float(np.abs(cov).max())):
                raise ValueError("sample pose_cov must be symmetric")
            if float(np.linalg.eigvalsh(cov).min()) < -1e-12 * max(1.0, float(np.abs(cov).max())):
                raise ValueError("sample pose_cov must be positive semi-definite")
            object.__setattr__(self, "pose_cov", cov)
        dets = tuple(self.detections)
        for d in dets:
            if not isinstance(d, Detection):
                raise ValueError(f"sample detections must be Detection objects, got {type(d)!r}")
        object.__setattr__(self, "detections", dets)


@dataclass(frozen=True)
class CalibrationConfig:
    """Pipeline settings. The defaults need nothing from the site: every one that depends on it
    is taken from the data.

    ``lamp_height_m``: a known height of every lamp (fixed), or None: each lamp's own height is
    triangulated. ``center_radius_px``: None uses every detection; a radius restricts the first
    guess (the survey paper's filters) to detections that close to the principal point.
    ``refine_radius_px``: None refines with the same detections as the first guess.
    ``min_spacing_m``: the FDMA spatial filter's spacing; None takes half the median
    nearest-neighbour distance of the lamp clusters. ``pixel_sigma``: the pixel noise to start
    from, re-estimated from the residuals when ``estimate_pixel_sigma`` and the data can tell
    (``stats.pixel_sigma_estimated``; docs/calibration.md).
    ``default_pose_sigma``: 1-sigma of (x, y, z in m, yaw in deg) for samples without
    ``pose_cov``; ``tilt_sigma_deg``: unreported pitch/roll noise. ``pose_correlation_s``: the
    correlation time of the pose drift (SLAM error is slowly varying): frames closer in time
    share their pose error, and the refinement takes the drift as a Gauss-Markov process over
    time, so that what it trusts is the motion between frames, not each pose on its own.
    ``pose_jitter_share``: the robot's per-frame pose jitter (white), as a share of the reported
    x, y, yaw covariance, on top of it (the reported covariance is taken as the drift's: on the
    safe side for any true split with up to this much jitter). ``pose_sync_s``: the 1-sigma
    mismatch between a frame's time and its pose's while the robot moves (it shifts the pose
    along the velocity; the velocity is taken from the reported poses); 0 for a camera
    triggered from the pose clock.
    ``pose_model``: how the reported poses err. ``"gauss_markov"``: the drift above (a SLAM
    or any pose source with an external reference: its error stays bounded);
    ``"random_walk"``: dead reckoning (odometry only), whose error accumulates: the reported
    ``pose_cov`` is taken as the accumulated covariance and its growth between samples as the
    walk's step (where it does not grow, ``2 dt / pose_correlation_s`` of it);
    ``"auto"`` (default): the random walk where the reported covariance grows over the survey
    as dead reckoning's does, else the Gauss-Markov drift (``stats.pose_model`` says which).
    ``min_detect_ratio``: a lamp must be detected in at least this fraction of the frames that
    had it in view (a cluster of stray blobs is not).
    """

    lamp_height_m: float | None = None
    center_radius_px: float | None = None
    refine_radius_px: float | None = None
    outlier_k: float = 2.0
    outlier_robust: bool = True
    outlier_floor_m: float = 0.03
    min_observations: int = 2
    min_spacing_m: float | None = None
    min_frequency_spacing_hz: float = 100.0
    frequency_bandwidth_hz: float = 60.0
    frequency_valley_ratio: float = 0.6
    frequency_gate_hz: float = 400.0
    pixel_sigma: float = 1.0
    estimate_pixel_sigma: bool = True
    default_pose_sigma: tuple[float, float, float, float] = (0.02, 0.02, 0.01, 1.0)
    tilt_sigma_deg: float = 0.2
    pose_correlation_s: float = 10.0
    pose_jitter_share: float = 0.1
    pose_sync_s: float = 0.03
    pose_model: Literal["auto", "gauss_markov", "random_walk"] = "auto"
    refine: bool = True
    refine_gate: float = 4.0
    max_iterations: int = 30
    min_ray_spread_deg: float = 3.0
    min_detect_ratio: float = 0.25

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first bad setting."""
        positive = {
            "outlier_k": self.outlier_k,
            "frequency_bandwidth_hz": self.frequency_bandwidth_hz,
            "frequency_gate_hz": self.frequency_gate_hz,
            "pixel_sigma": self.pixel_sigma,
            "pose_correlation_s": self.pose_correlation_s,
            "refine_gate": self.refine_gate,
            "min_ray_spread_deg": self.min_ray_spread_deg,
        }
        for name, opt in {
            "center_radius_px": self.center_radius_px,
            "refine_radius_px": self.refine_radius_px,
            "min_spacing_m": self.min_spacing_m,
        }.items():
            if opt is not None:
                positive[name] = opt
        for name, value in positive.items():
            if not (_finite(value) and float(value) > 0.0):
                raise ValueError(f"config {name} must be finite and positive, got {value!r}")
        for name, value in {
            "outlier_floor_m": self.outlier_floor_m,
            "min_frequency_spacing_hz": self.min_frequency_spacing_hz,
            "tilt_sigma_deg": self.tilt_sigma_deg,
            "pose_sync_s": self.pose_sync_s,
            "min_detect_ratio": self.min_detect_ratio,
        }.items():
            if not (_finite(value) and float(value) >= 0.0):
                raise ValueError(f"config {name} must be finite and >= 0, got {value!r}")
        if self.lamp_height_m is not None and not _finite(self.lamp_height_m):
            raise ValueError("config lamp_height_m must be finite or None")
        if not (isinstance(self.min_observations, int) and self.min_observations >= 1):
            raise ValueError("config min_observations must be an integer >= 1")
        if not (_finite(self.pose_jitter_share) and 0.0 < self.pose_jitter_share <= 1.0):
            raise ValueError(
                f"config pose_jitter_share must be in (0, 1], got {self.pose_jitter_share!r}"
            )
        if self.pose_model not in ("auto", "gauss_markov", "random_walk"):
            raise ValueError(
                "config pose_model must be 'auto', 'gauss_markov' or 'random_walk', "
                f"got {self.pose_model!r}"
            )
        if not 0.0 < self.frequency_valley_ratio < 1.0:
            raise ValueError("config frequency_valley_ratio must be in (0, 1)")
        sig = self.default_pose_sigma
        if len(sig) != 4 or not all(_finite(s) and s >= 0 for s in sig):
            raise ValueError("config default_pose_sigma must be 4 finite sigmas >= 0")
        if not (isinstance(self.max_iterations, int) and self.max_iterations >= 1):
            raise ValueError("config max_iterations must be an integer >= 1")


# ------------------------------------------------------------------------------ output types


class DroppedLamp(NamedTuple):
    """An identity that did not make it into the map, and why."""

    identity: str
    reason: str


@dataclass(frozen=True)
class CalibratedLamp:
    """One lamp of the proposed map: ``position`` (3,), ``cov`` (3, 3) in m^2.

    ``observations``: detections supporting the position; ``spread_m``: horizontal 1-sigma
    radius ``sqrt(cov_xx + cov_yy)``; ``scatter_m``: RMS horizontal distance of the
    back-projected central detections from the lamp (the raw spread the survey paper's filters see);
    ``frequency_std_hz``: standard error of the FDMA frequency estimate.
    """

    uid: str | None
    frequency_hz: float | None
    position: FloatArray
    observations: int
    spread_m: float
    cov: FloatArray
    identity: str = ""
    scatter_m: float = math.nan
    frequency_std_hz: float | None = None
    views: int = 0
    height_from: str = ""


@dataclass(frozen=True)
class SurveyStats:
    """Counters and fit quality of one :func:`calibrate_survey` run."""

    samples: int
    detections: int
    central_detections: int
    identities: int
    lamps: int
    height_m: float
    height_estimated: bool
    height_sigma_m: float
    refined_detections: int = 0
    gated_detections: int = 0
    refine_iterations: int = 0
    refine_rms_px: float = math.nan
    refine_chi2_dof: float = math.nan
    pixel_sigma: float = math.nan
    pixel_sigma_estimated: bool = False
    pixel_redundancy: float = math.nan
    pixel_factor: float = math.nan
    pose_factor: float = math.nan
    drift_factor: float = math.nan
    spacing_m: float = math.nan
    group_radius_m: float = math.nan
    height_spread_m: float = math.nan
    pose_model: str = ""


@dataclass(frozen=True)
class SurveyResult:
    """The proposed lamp map, the identities left out (with reasons), stats and warnings."""

    lamps: list[CalibratedLamp]
    dropped: list[DroppedLamp]
    stats: SurveyStats
    warnings: list[str] = field(default_factory=list)

    def positions(self) -> FloatArray:
        """Lamp positions (K, 3)."""
        if not self.lamps:
            return np.zeros((0, 3))
        return np.asarray(np.vstack([lamp.position for lamp in self.lamps]), dtype=np.float64)

    def by_key(self) -> dict[str, FloatArray]:
        """Positions keyed by UID, or by ``"f<Hz>"`` (rounded) for FDMA lamps."""
        out: dict[str, FloatArray] = {}
        for lamp in self.lamps:
            key = lamp.uid if lamp.uid is not None else f"f{round(lamp.frequency_hz or 0.0)}"
            out[key] = lamp.position
        return out


# ------------------------------------------------------------------------------ geometry helpers


_rotations = rotations_wc


def backproject_to_plane(
    centres: FloatArray, directions: FloatArray, height_m: float
) -> tuple[FloatArray, BoolArray]:
    """Rays ``centres`` (N, 3) + s * ``directions`` (N, 3, world) meet ``z = height_m``.

    Returns points (N, 3) and a mask (N,) of rays that reach the plane upwards (s > 0).
    """
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    dz = d[:, 2]
    ok = dz > 1e-6
    s = np.where(ok, (height_m - c[:, 2]) / np.where(ok, dz, 1.0), np.nan)
    ok &= s > 0
    pts = c + s[:, None] * d
    return np.asarray(pts, dtype=np.float64), np.asarray(ok, dtype=np.bool_)


@dataclass(frozen=True)
class RayFit:
    """Least-squares closest point of a bundle of rays.

    ``point`` (3,); ``cov`` (3, 3): covariance of the point for unit-variance perpendicular ray
    error, scaled by the fit's residual variance; ``rms_m``: RMS perpendicular distance of the
    inlier rays; ``spread_deg``: angular spread of the inlier rays (the triangulation baseline);
    ``inliers`` (N,); ``ok``: enough rays and spread.
    """

    point: FloatArray
    cov: FloatArray
    rms_m: float
    spread_deg: float
    inliers: BoolArray
    ok: bool


def triangulate_rays(
    origins: FloatArray,
    directions: FloatArray,
    *,
    min_spread_deg: float = 3.0,
    gate_m: float = 0.05,
    iterations: int = 3,
) -> RayFit:
    """Closest point to the rays ``origins`` (N, 3) + s * ``directions`` (N, 3).

    Minimises the sum of squared perpendicular distances (``sum (I - d d^T) (p - o) = 0``), with
    a few rounds of rejecting rays farther than ``max(gate_m, 3 * median)`` from the point.
    """
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    n = len(o)
    inl = np.ones(n, dtype=np.bool_)
    nan3 = np.full(3, np.nan)
    if n < 2:
        return RayFit(nan3, np.full((3, 3), np.nan), math.nan, 0.0, inl, False)
    point = nan3
    a = np.eye(3)
    for _ in range(max(1, iterations)):
        proj = np.eye(3)[None] - d[inl, :, None] * d[inl, None, :]
        a = proj.sum(axis=0)
        b = np.einsum("nij,nj->i", proj, o[inl])
        if np.linalg.cond(a) > 1e12:
            return RayFit(nan3, np.full((3, 3), np.nan), math.nan, 0.0, inl, False)
        point = np.linalg.solve(a, b)
        off = point - o
        perp = off - np.einsum("ni,ni->n", off, d)[:, None] * d
        dist = np.linalg.norm(perp, axis=1)
        new = dist <= max(gate_m, 3.0 * float(np.median(dist[inl])))
        if new.sum() < 2 or np.array_equal(new, inl):
            break
        inl = new
    off = point - o[inl]
    dist = np.linalg.norm(off - np.einsum("ni,ni->n", off, d[inl])[:, None] * d[inl], axis=1)
    m = int(inl.sum())
    mean_d = d[inl].mean(axis=0)
    mean_d /= np.linalg.norm(mean_d)
    spread = float(np.degrees(np.arccos(np.clip(d[inl] @ mean_d, -1.0, 1.0))).max()) * 2.0
    rms = float(np.sqrt(np.mean(dist**2)))
    var = float(np.sum(dist**2)) / max(1, 2 * m - 3)
    cov = np.linalg.inv(a) * var
    ok = m >= 2 and spread >= min_spread_deg
    return RayFit(np.asarray(point), np.asarray(cov), rms, spread, inl, ok)


# ------------------------------------------------------------------------------ identities


@dataclass(frozen=True)
class FrequencyClusters:
    """Result of :func:`cluster_frequencies`: ``labels`` (N,) cluster index or -1 (trimmed as a
    frequency outlier), ``centers`` (K,) Hz (mean of members), ``counts`` (K,), ``std_hz`` (K,)
    standard deviation of the members."""

    labels: IntArray
    centers: FloatArray
    counts: IntArray
    std_hz: FloatArray


def cluster_frequencies(
    frequencies_hz: FloatArray,
    *,
    bandwidth_hz: float = 60.0,
    valley_ratio: float = 0.6,
    trim_sigma: float = 3.0,
) -> FrequencyClusters:
    """Cluster 1-D frequencies (N,) without knowing the number of lamps.

    Kernel density (Gaussian, ``bandwidth_hz``) on a grid; each local maximum is a cluster,
    bounded by the density minima between neighbours. Adjacent clusters whose valley is at
    least ``valley_ratio`` of the lower peak are merged (noise bumps on one lamp's spread).
    Members farther than ``trim_sigma`` standard deviations (robust, floor ``bandwidth_hz``)
    from their cluster's median get label -1. Frequencies further apart than ``8 *
    bandwidth_hz`` never share a cluster.
    """
    f = np.asarray(frequencies_hz, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(f)):
        raise ValueError("frequencies must be finite")
    if not bandwidth_hz > 0:
        raise ValueError("bandwidth_hz must be positive")
    n = len(f)
    labels = np.full(n, -1, dtype=np.int64)
    if n == 0:
        return FrequencyClusters(labels, np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros(0))
    order = np.argsort(f, kind="stable")
    fs = f[order]
    breaks = np.flatnonzero(np.diff(fs) > 8.0 * bandwidth_hz) + 1
    bounds: list[tuple[float, float]] = []  # [lo, hi) frequency range of each cluster
    for seg in np.split(fs, breaks):
        step = bandwidth_hz / 5.0
        grid = np.arange(seg[0] - 4 * bandwidth_hz, seg[-1] + 4 * bandwidth_hz + step, step)
        if len(grid) * len(seg) <= 4_000_000:
            dens = np.exp(-0.5 * ((grid[:, None] - seg[None, :]) / bandwidth_hz) ** 2).sum(axis=1)
        else:
            dens = _density_binned(grid, seg, bandwidth_hz)
        interior = (dens[1:-1] > dens[:-2]) & (dens[1:-1] >= dens[2:])
        peaks = [int(i) + 1 for i in np.flatnonzero(interior)]
        if not peaks:
            peaks = [int(np.argmax(dens))]
        # valleys between consecutive peaks; merge while the shallowest valley is too shallow
        while len(peaks) > 1:
            ratios = []
            for a, b in zip(peaks[:-1], peaks[1:], strict=True):
                valley = float(dens[a : b + 1].min())
                ratios.append(valley / min(float(dens[a]), float(dens[b])))
            k = int(np.argmax(ratios))
            if ratios[k] < valley_ratio:
                break
            a, b = peaks[k], peaks[k + 1]
            peaks[k : k + 2] = [a if dens[a] >= dens[b] else b]
        cuts = [float(seg[0]) - 1.0]
        for a, b in zip(peaks[:-1], peaks[1:], strict=True):
            cuts.append(float(grid[a + int(np.argmin(dens[a : b + 1]))]))
        cuts.append(float(seg[-1]) + 1.0)
        bounds += [(cuts[i], cuts[i + 1]) for i in range(len(cuts) - 1)]
    centers, counts, stds = [], [], []
    k = 0
    for lo, hi in bounds:
        members = np.flatnonzero((f >= lo) & (f < hi))
        if members.size == 0:
            continue
        vals = f[members]
        med = float(np.median(vals))
        scale = max(bandwidth_hz, 1.4826 * float(np.median(np.abs(vals - med))))
        keep = members[np.abs(vals - med) <= trim_sigma * scale]
        if keep.size == 0:
            continue
        labels[keep] = k
        centers.append(float(f[keep].mean()))
        counts.append(int(keep.size))
        stds.append(float(f[keep].std()))
        k += 1
    return FrequencyClusters(
        labels, np.asarray(centers), np.asarray(counts, dtype=np.int64), np.asarray(stds)
    )


def _density_binned(grid: FloatArray, values: FloatArray, bandwidth: float) -> FloatArray:
    """Gaussian KDE (on ``grid`` (G,), uniform) of many ``values`` via a histogram convolution."""
    step = float(grid[1] - grid[0])
    edges = np.concatenate([grid - step / 2, [grid[-1] + step / 2]])
    hist, _ = np.histogram(values, bins=edges)
    half = int(math.ceil(4 * bandwidth / step))
    kern = np.exp(-0.5 * (np.arange(-half, half + 1) * step / bandwidth) ** 2)
    return np.asarray(np.convolve(hist.astype(np.float64), kern, mode="same"), dtype=np.float64)


# ------------------------------------------------------------------------------ the filters


def sigma_filter(
    points: FloatArray, k: float = 2.0, *, robust: bool = False, floor: float = 0.0
) -> BoolArray:
    """Keep-mask (N,) of ``points`` (N, D) within ``k`` standard deviations of the centre.

    Per coordinate, as in the survey paper: a point is dropped when any coordinate is more than
    ``k * sigma`` from the mean. ``robust``: median and 1.4826 * MAD instead of mean and
    standard deviation (one gross outlier cannot mask itself); ``floor``: sigma is never taken
    below this (repeated frames from one stop have tiny spread). Fewer than 3 points: all kept.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 1:
        p = p[:, None]
    if len(p) < 3:
        return np.ones(len(p), dtype=np.bool_)
    if robust:
        centre = np.median(p, axis=0)
        sigma = 1.4826 * np.median(np.abs(p - centre), axis=0)
    else:
        centre = p.mean(axis=0)
        sigma = p.std(axis=0)
    sigma = np.maximum(sigma, floor)
    keep = np.all(np.abs(p - centre) <= k * sigma + 1e-12, axis=1)
    return np.asarray(keep, dtype=np.bool_)


def average_positions(points: FloatArray, weights: FloatArray | None = None) -> FloatArray:
    """(Weighted) mean (D,) of ``points`` (N, D); ``weights`` (N,) non-negative."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) == 0:
        raise ValueError("cannot average zero points")
    if weights is None:
        return np.asarray(p.mean(axis=0), dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.shape != (len(p),) or np.any(w < 0) or not w.sum() > 0:
        raise ValueError("weights must be (N,), non-negative, not all zero")
    return np.asarray((w[:, None] * p).sum(axis=0) / w.sum(), dtype=np.float64)


@dataclass(frozen=True)
class LampCandidate:
    """A lamp hypothesis between the filters: ``position`` (3,), ``observations`` (count),
    ``members``: identities whose detections it holds (itself included)."""

    identity: str
    position: FloatArray
    observations: int
    uid: str | None = None
    frequency_hz: float | None = None
    members: tuple[str, ...] = ()

    def all_members(self) -> tuple[str, ...]:
        return self.members or (self.identity,)


def min_occurrence_filter(
    candidates: Sequence[LampCandidate], min_observations: int = 2
) -> tuple[list[LampCandidate], list[DroppedLamp]]:
    """Drop candidates seen fewer than ``min_observations`` times."""
    kept, dropped = [], []
    for c in candidates:
        if c.observations >= min_observations:
            kept.append(c)
        else:
            dropped.append(
                DroppedLamp(c.identity, f"min_occurrences: {c.observations} < {min_observations}")
            )
    return kept, dropped


def _merge(a: LampCandidate, b: LampCandidate) -> LampCandidate:
    """Tie: the average of two candidates (position, frequency), observations summed."""
    n = a.observations + b.observations
    freq = a.frequency_hz
    if a.frequency_hz is not None and b.frequency_hz is not None:
        freq = 0.5 * (a.frequency_hz + b.frequency_hz)
    return replace(
        a,
        position=np.asarray(0.5 * (a.position + b.position), dtype=np.float64),
        observations=n,
        frequency_hz=freq,
        members=a.all_members() + b.all_members(),
    )


def _pair_filter(
    candidates: Sequence[LampCandidate],
    distance: FloatArray,
    threshold: float,
    name: str,
    unit: str,
) -> tuple[list[LampCandidate], list[DroppedLamp]]:
    """Resolve the closest pair below ``threshold`` until none is left (``distance`` (K, K))."""
    cands = list(candidates)
    alive = list(range(len(cands)))
    dist = np.array(distance, dtype=np.float64)
    np.fill_diagonal(dist, np.inf)
    dropped: list[DroppedLamp] = []
    while len(alive) > 1:
        sub = dist[np.ix_(alive, alive)]
        flat = int(np.argmin(sub))
        i, j = alive[flat // len(alive)], alive[flat % len(alive)]
        dij = float(dist[i, j])
        if not dij < threshold:
            break
        a, b = cands[i], cands[j]
        if a.observations == b.observations:
            first, second = (i, j) if a.identity <= b.identity else (j, i)
            cands[first] = _merge(cands[first], cands[second])
            alive.remove(second)
            dropped.append(
                DroppedLamp(
                    cands[second].identity,
                    f"{name}: tie with {cands[first].identity} at {dij:.3g} {unit}, averaged",
                )
            )
            # distances of the merged candidate: mean of the two (refreshed by the caller's metric)
            dist[first, :] = dist[:, first] = 0.5 * (dist[first, :] + dist[second, :])
            dist[first, first] = np.inf
        else:
            win, lose = (i, j) if a.observations > b.observations else (j, i)
            alive.remove(lose)
            dropped.append(
                DroppedLamp(
                    cands[lose].identity,
                    f"{name}: {dij:.3g} {unit} from {cands[win].identity} "
                    f"({cands[lose].observations} < {cands[win].observations} observations)",
                )
            )
    return [cands[i] for i in alive], dropped


def spatial_filter(
    candidates: Sequence[LampCandidate], min_spacing_m: float = 1.0
) -> tuple[list[LampCandidate], list[DroppedLamp]]:
    """Two candidates closer than ``min_spacing_m`` (horizontally): keep the one with more
    observations; on a tie, average them."""
    if not candidates:
        return [], []
    xy = np.vstack([c.position[:2] for c in candidates])
    dist = np.linalg.norm(xy[:, None] - xy[None], axis=2)
    return _pair_filter(candidates, dist, min_spacing_m, "spatial", "m")


def spectral_filter(
    candidates: Sequence[LampCandidate], min_spacing_hz: float = 100.0
) -> tuple[list[LampCandidate], list[DroppedLamp]]:
    """FDMA candidates whose frequencies are closer than ``min_spacing_hz``: keep the more
    observed; on a tie, average them. Candidates without a frequency pass unchanged."""
    fdma = [c for c in candidates if c.frequency_hz is not None]
    other = [c for c in candidates if c.frequency_hz is None]
    if not fdma:
        return list(candidates), []
    f = np.array([c.frequency_hz for c in fdma], dtype=np.float64)
    kept, dropped = _pair_filter(
        fdma, np.abs(f[:, None] - f[None]), min_spacing_hz, "spectral", "Hz"
    )
    return other + kept, dropped


# ------------------------------------------------------------------------------ the pipeline


@dataclass(frozen=True)
class _Obs:
    """Flattened detections (M of them)."""

    sample: IntArray  # (M,)
    ts: FloatArray  # (M,)
    centres: FloatArray  # (M, 3)
    angles: FloatArray  # (M, 3) yaw, pitch, roll deg
    xn: FloatArray  # (M, 2) undistorted normalised
    dirs: FloatArray  # (M, 3) unit rays in world
    radius_px: FloatArray  # (M,)
    uid: list[str | None]
    freq: FloatArray  # (M,) nan for ITF
    pose_cov6: FloatArray  # (M, 6, 6)


def _flatten(
    samples: Sequence[SurveySample], camera: CameraModel, config: CalibrationConfig
) -> _Obs:
    sig = np.asarray(config.default_pose_sigma, dtype=np.float64)
    default_cov = np.diag(sig**2)
    s_idx, ts, uvs, uid, freq = [], [], [], [], []
    for i, s in enumerate(samples):
        for d in s.detections:
            s_idx.append(i)
            ts.append(float(s.ts))
            uvs.append((float(d.u), float(d.v)))
            uid.append(d.uid)
            freq.append(math.nan if d.frequency_hz is None else float(d.frequency_hz))
    m = len(s_idx)
    si = np.asarray(s_idx, dtype=np.int64)
    poses = np.array([s.pose for s in samples], dtype=np.float64).reshape(-1, 4)
    tilts = np.array([(s.pitch_deg, s.roll_deg) for s in samples], dtype=np.float64).reshape(-1, 2)
    covs6 = np.zeros((len(samples), 6, 6))
    for i, s in enumerate(samples):
        covs6[i, :4, :4] = default_cov if s.pose_cov is None else s.pose_cov
        covs6[i, 4, 4] = covs6[i, 5, 5] = config.tilt_sigma_deg**2
    uv = np.asarray(uvs, dtype=np.float64).reshape(-1, 2)
    xn = camera.normalized(uv) if m else np.zeros((0, 2))
    angles = np.column_stack([poses[si, 3], tilts[si, 0], tilts[si, 1]]) if m else np.zeros((0, 3))
    rots = _rotations(angles[:, 0], angles[:, 1], angles[:, 2])
    rays = np.column_stack([xn, np.ones(m)])
    dirs = np.einsum("mij,mj->mi", rots, rays)
    dirs /= np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-12)
    radius = np.hypot(uv[:, 0] - camera.cx, uv[:, 1] - camera.cy)
    return _Obs(
        si,
        np.asarray(ts, dtype=np.float64),
        poses[si, :3] if m else np.zeros((0, 3)),
        angles,
        xn,
        dirs,
        radius,
        uid,
        np.asarray(freq, dtype=np.float64),
        covs6[si] if m else np.zeros((0, 6, 6)),
    )


def _validate_camera(camera: CameraModel) -> None:
    vals = (camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy)
    if not all(_finite(v) for v in vals) or camera.fx <= 0 or camera.fy <= 0:
        raise ValueError("camera must have finite positive focal lengths and a finite centre")
    if camera.width <= 0 or camera.height <= 0:
        raise ValueError("camera width and height must be positive")


def _identity_labels(obs: _Obs, config: CalibrationConfig) -> tuple[list[str], FrequencyClusters]:
    """Identity string per detection ('' for trimmed frequency outliers)."""
    ident = [f"uid:{u}" if u is not None else "" for u in obs.uid]
    fd = np.flatnonzero(np.array([u is None for u in obs.uid], dtype=np.bool_))
    clusters = cluster_frequencies(
        obs.freq[fd],
        bandwidth_hz=config.frequency_bandwidth_hz,
        valley_ratio=config.frequency_valley_ratio,
    )
    for m, lab in zip(fd, clusters.labels, strict=True):
        if lab >= 0:
            ident[int(m)] = f"fdma:{int(lab)}"
    return ident, clusters


def _compact_groups(pts: FloatArray, radius: float, min_size: int) -> list[IntArray]:
    """Compact groups (index arrays, largest first) of 2-D ``pts``: the densest point's
    neighbourhood within ``radius`` (re-centred on its median), removed, and again."""
    remaining = np.arange(len(pts))
    groups: list[IntArray] = []
    while len(remaining) >= max(1, min_size):
        p = pts[remaining]
        seeds = p if len(p) <= 800 else p[np.linspace(0, len(p) - 1, 800).astype(np.int64)]
        d2 = ((seeds[:, None, :] - p[None, :, :]) ** 2).sum(axis=2)
        centre = seeds[int(np.argmax((d2 <= radius**2).sum(axis=1)))]
        members = np.zeros(len(p), dtype=np.bool_)
        for _ in range(3):
            members = np.hypot(*(p - centre).T) <= radius
            centre = np.median(p[members], axis=0)
        if members.sum() < max(1, min_size):
            break
        groups.append(remaining[members])
        remaining = remaining[~members]
    groups.sort(key=len, reverse=True)
    return groups


def _views(centres: FloatArray, radius_m: float = 0.05) -> int:
    """Distinct camera places among ``centres`` (n, 3): leaders more than ``radius_m`` apart
    (the frames of one stop, with their pose jitter, are one place)."""
    xy = np.asarray(centres, dtype=np.float64).reshape(-1, 3)[:, :2]
    # one point per (radius / 2) cell, in order of appearance: the frames of a stop are one
    _, first = np.unique(np.floor(xy / (0.5 * radius_m)), axis=0, return_index=True)
    xy = xy[np.sort(first)]
    leaders = np.empty_like(xy)
    n = 0
    r2 = radius_m**2
    for c in xy:
        if n == 0 or float(np.min(np.sum((leaders[:n] - c) ** 2, axis=1))) > r2:
            leaders[n] = c
            n += 1
    return n


def _data_spacing(cands: Sequence[LampCandidate]) -> float:
    """Half the median nearest-neighbour distance of the well-observed candidates (nan when
    fewer than two): the spacing of the site's lamps, from the data."""
    if len(cands) < 2:
        return math.nan
    obs = np.array([c.observations for c in cands], dtype=np.float64)
    strong = [c for c, n in zip(cands, obs, strict=True) if n >= 0.25 * float(np.median(obs))]
    if len(strong) < 2:
        return math.nan
    xy = np.vstack([c.position[:2] for c in strong])
    d = np.linalg.norm(xy[:, None] - xy[None], axis=2)
    np.fill_diagonal(d, np.inf)
    return 0.5 * float(np.median(d.min(axis=1)))


def calibrate_survey(
    samples: Sequence[SurveySample],
    camera: CameraModel,
    config: CalibrationConfig | None = None,
) -> SurveyResult:
    """Lamp map from survey ``samples`` seen with ``camera`` (see the module docstring).

    Raises ``ValueError`` for bad input (no samples, bad config or camera, lamp plane not above
    the cameras, no lamp height estimable at all); a survey without usable detections gives an
    empty map with a warning; what the data cannot determine is said in ``warnings``.
    """
    cfg = config or CalibrationConfig()
    cfg.validate()
    _validate_camera(camera)
    if not samples:
        raise ValueError("survey has no samples")
    for i, smp in enumerate(samples):
        if not isinstance(smp, SurveySample):
            raise ValueError(f"samples[{i}] must be a SurveySample, got {type(smp)!r}")
    obs = _flatten(samples, camera, cfg)
    warnings: list[str] = []
    dropped: list[DroppedLamp] = []
    m = len(obs.sample)
    cam_z = np.array([smp.pose[2] for smp in samples])
    top_cam = float(cam_z.max())
    if cfg.lamp_height_m is not None and not cfg.lamp_height_m > top_cam:
        raise ValueError(
            f"lamp_height_m {cfg.lamp_height_m} must be above every camera "
            f"(max camera z {top_cam:.3f} m)"
        )
    given = cfg.lamp_height_m is not None

    def empty(msg: str, height: float, first: int = 0) -> SurveyResult:
        warnings.append(msg)
        stats = SurveyStats(len(samples), m, first, 0, 0, height, not given, math.nan)
        return SurveyResult([], dropped, stats, warnings)

    if m == 0:
        return empty("survey has no detections", cfg.lamp_height_m or math.nan)
    ident, clusters = _identity_labels(obs, cfg)
    ids = np.array(ident, dtype=object)
    upward = (obs.dirs[:, 2] > 0.05) & (ids != "")
    names = sorted(set(ids[upward].tolist()))
    by_name = {n: np.flatnonzero(upward & (ids == n)) for n in names}

    # 1. heights: per identity, the closest point of all its rays (parallax across views)
    z_of: dict[str, float] = {}
    zs, ws = [], []
    for name, sel in by_name.items():
        if len(sel) < 3:
            continue
        fit = triangulate_rays(
            obs.centres[sel], obs.dirs[sel], min_spread_deg=cfg.min_ray_spread_deg
        )
        if fit.ok and np.isfinite(fit.cov[2, 2]) and fit.point[2] > top_cam:
            z_of[name] = float(fit.point[2])
            zs.append(float(fit.point[2]))
            ws.append(float(fit.inliers.sum()))
    if given:
        h0 = float(cfg.lamp_height_m or 0.0)
    elif zs:
        order = np.argsort(zs)
        cw = np.cumsum(np.asarray(ws)[order])
        h0 = float(np.asarray(zs)[order][int(np.searchsorted(cw, 0.5 * cw[-1]))])
    else:
        raise ValueError(
            "lamp height cannot be estimated: no lamp was seen from poses far enough apart "
            f"(ray spread >= {cfg.min_ray_spread_deg} deg); give lamp_height_m"
        )

    # 2. back-projection of every detection at its identity's height
    z_det = np.full(m, h0)
    if not given:
        for name, z in z_of.items():
            z_det[by_name[name]] = z
    s_ray = (z_det - obs.centres[:, 2]) / np.where(upward, obs.dirs[:, 2], 1.0)
    pts = obs.centres + s_ray[:, None] * obs.dirs
    first = upward & (s_ray > 0)
    if cfg.center_radius_px is not None:
        first &= obs.radius_px <= cfg.center_radius_px
    n_first = int(first.sum())
    if n_first == 0:
        where = f"within {cfg.center_radius_px:g} px of the image centre"
        return empty(
            f"no detection {where if cfg.center_radius_px else 'reaches a lamp above'}", h0
        )

    # 3. the grouping radius from the data: the pooled scatter of the identities
    scat = []
    for name in names:
        p = pts[by_name[name][first[by_name[name]]], :2]
        if len(p) >= 5:
            scat.append(float(np.median(np.hypot(*(p - np.median(p, axis=0)).T))) / 1.177)
    pooled = float(np.median(scat)) if scat else cfg.outlier_floor_m
    radius = max(4.0 * pooled, 3.0 * cfg.outlier_floor_m)

    # 4. per identity: compact groups; a decoded UID is one lamp, never merged with another
    poses4 = np.array([smp.pose for smp in samples], dtype=np.float64)
    tilts = np.array([(smp.pitch_deg, smp.roll_deg) for smp in samples], dtype=np.float64)
    margin = 0.02 * min(camera.width, camera.height)
    # where the detector reports lamps at all (some report only those near the centre)
    reach = float(np.percentile(obs.radius_px, 99)) if m >= 20 else math.inf
    cands: list[LampCandidate] = []
    members_of: dict[str, IntArray] = {}
    freq_of = {f"fdma:{k}": float(c) for k, c in enumerate(clusters.centers)}
    for name in names:
        sel = by_name[name][first[by_name[name]]]
        if len(sel) == 0:
            continue
        groups = _compact_groups(pts[sel, :2], radius, 1)
        main = sel[groups[0]]
        for extra in groups[1:]:
            other = sel[extra]
            if len(other) < cfg.min_observations or _views(obs.centres[other]) < 2:
                continue
            where = np.median(pts[other], axis=0)
            n_in_view = int(_in_view(where, poses4, tilts, camera, margin, reach).sum())
            n_seen = len(np.unique(obs.sample[other]))
            if n_seen < cfg.min_detect_ratio * max(1, n_in_view):
                continue  # a few misdetections, not a lamp
            d = float(np.hypot(*(where[:2] - np.median(pts[main, :2], 0))))
            what = (
                "misdecoded or moved"
                if name.startswith("uid:")
                else "a repeated frequency or a misdetection"
            )
            warnings.append(
                f"{name} seen at two places {d:.2f} m apart ({len(main)} and {len(other)} "
                f"detections): {what}; kept the place with more detections"
            )
            dropped.append(DroppedLamp(name, f"second place: {d:.2f} m away, {len(other)} det."))
        keep = sigma_filter(
            pts[main, :2], cfg.outlier_k, robust=cfg.outlier_robust, floor=cfg.outlier_floor_m
        )
        members_of[name] = main
        pos = average_positions(pts[main[keep]])
        uid = name[4:] if name.startswith("uid:") else None
        cands.append(LampCandidate(name, pos, int(keep.sum()), uid, freq_of.get(name), (name,)))
    cands, drop = min_occurrence_filter(cands, cfg.min_observations)
    dropped += drop
    # 5. FDMA: the survey paper's spatial and spectral filters, the spacing from the data
    spacing = cfg.min_spacing_m if cfg.min_spacing_m is not None else _data_spacing(cands)
    spacing = max(spacing, radius) if math.isfinite(spacing) else radius
    fdma = [c for c in cands if c.uid is None]
    decoded = [c for c in cands if c.uid is not None]
    fdma, drop = spatial_filter(fdma, spacing)
    dropped += drop
    fdma, drop = spectral_filter(fdma, cfg.min_frequency_spacing_hz)
    dropped += drop
    if decoded and fdma:
        uxy = np.vstack([c.position[:2] for c in decoded])
        kept_f = []
        for c in fdma:
            d = np.linalg.norm(uxy - c.position[:2], axis=1)
            k = int(np.argmin(d))
            if d[k] < spacing:
                dropped.append(
                    DroppedLamp(c.identity, f"spatial: {d[k]:.3g} m from {decoded[k].identity}")
                )
            else:
                kept_f.append(c)
        fdma = kept_f
    cands = decoded + fdma
    if not cands:
        return empty("no lamp survived the filters", h0, n_first)

    # 6. first guess of every lamp: its height from its own rays (parallax), else the others'
    k_lamps = len(cands)
    init = np.vstack([c.position for c in cands])
    z_prior = np.zeros((k_lamps, 2))
    wide = upward & (s_ray > 0)
    radius_refine = cfg.refine_radius_px or cfg.center_radius_px
    if radius_refine is not None:
        wide &= obs.radius_px <= radius_refine
    lamp_of = np.full(m, -1, dtype=np.int64)
    for jj, c in enumerate(cands):
        sel = by_name[c.identity]
        sel = sel[wide[sel]]
        near = np.hypot(*(pts[sel, :2] - init[jj, :2]).T) <= 2.0 * radius
        lamp_of[sel[near]] = jj
        lamp_of[members_of[c.identity]] = jj
    parallax = np.zeros(k_lamps, dtype=np.bool_)
    for jj in range(k_lamps):
        sel = np.flatnonzero(lamp_of == jj)
        if given:
            init[jj, 2] = h0
            z_prior[jj] = (h0, 1e-6)
            continue
        fit = triangulate_rays(
            obs.centres[sel], obs.dirs[sel], min_spread_deg=cfg.min_ray_spread_deg
        )
        if len(sel) >= 3 and fit.ok and fit.point[2] > top_cam:
            init[jj] = fit.point
            z_prior[jj] = (fit.point[2], math.inf)
            parallax[jj] = True
    if not given:
        if not parallax.any():
            raise ValueError(
                "lamp height cannot be estimated: no lamp was seen from poses far enough apart "
                f"(ray spread >= {cfg.min_ray_spread_deg} deg); give lamp_height_m"
            )
        zk = init[parallax, 2]
        z_med = float(np.median(zk))
        z_sig = max(0.05, 1.4826 * float(np.median(np.abs(zk - z_med)))) if len(zk) > 2 else 0.5
        for jn in np.flatnonzero(~parallax):
            sel = np.flatnonzero(lamp_of == jn)
            bp, _ = backproject_to_plane(obs.centres[sel], obs.dirs[sel], z_med)
            init[jn] = [*np.median(bp[:, :2], axis=0), z_med]
            z_prior[jn] = (z_med, z_sig)
            warnings.append(
                f"{cands[int(jn)].identity}: no parallax (seen from too few places or too close to "
                f"one direction): height not determined, taken as the other lamps' median "
                f"{z_med:.2f} +- {z_sig:.2f} m"
            )

    # 7. joint refinement: lamps and robot poses, the reported poses as the prior
    used = np.flatnonzero(lamp_of >= 0)
    samp_ids, samp_idx = np.unique(obs.sample[used], return_inverse=True)
    pose_cov6 = np.zeros((len(samp_ids), 6, 6))
    pose_cov6[samp_idx] = obs.pose_cov6[used]
    ts_all = np.array([float(smp.ts) for smp in samples])
    pose_model = cfg.pose_model
    if pose_model == "auto":
        grows = pose_covariance_grows(pose_cov6, ts_all[samp_ids])
        pose_model = "random_walk" if grows else "gauss_markov"
    br = None
    if cfg.refine:
        br = adjust_bundle(
            init,
            lamp_of[used],
            samp_idx.astype(np.int64),
            obs.centres[used],
            obs.angles[used],
            obs.xn[used],
            (camera.fx, camera.fy),
            pose_cov6=pose_cov6,
            z_prior=z_prior,
            pixel_sigma=cfg.pixel_sigma,
            estimate_pixel_sigma=cfg.estimate_pixel_sigma,
            gate=cfg.refine_gate,
            max_iterations=cfg.max_iterations,
            sample_ts=ts_all[samp_ids],
            correlation_s=cfg.pose_correlation_s,
            jitter_share=cfg.pose_jitter_share,
            velocity=pose_velocities(ts_all, poses4[:, :2])[samp_ids],
            sync_s=cfg.pose_sync_s,
            pose_model=pose_model,
        )
        positions, covs, inl = br.lamps, br.covs.copy(), br.inliers
        if not br.converged:
            warnings.append(f"refinement stopped after {br.iterations} iterations unconverged")
        if br.pose_factor > 1.5:
            warnings.append(
                f"the lamps need pose corrections {math.sqrt(br.pose_factor):.1f} x larger than "
                "the reported pose_cov says: the robot's pose covariance looks optimistic; the "
                "lamp covariances are widened by that factor"
            )
    else:
        positions, inl = init, np.ones(len(used), dtype=np.bool_)
        covs = np.zeros((k_lamps, 3, 3))
        for jj in range(k_lamps):
            sel = used[lamp_of[used] == jj]
            spread = pts[sel, :2].std(axis=0) if len(sel) > 1 else np.full(2, np.nan)
            covs[jj, 0, 0], covs[jj, 1, 1] = spread**2 / max(1, len(sel))

    # 8. per lamp: detection ratio, views; the answer
    lamps: list[CalibratedLamp] = []
    for jj, c in enumerate(cands):
        mine = used[(lamp_of[used] == jj) & inl]
        n_det = len(mine)
        seen = np.unique(obs.sample[mine])
        judged_at = np.asarray(positions[jj], dtype=np.float64)
        if not given and not parallax[jj]:
            # a lamp without parallax is as high as the others: judged there (a few stray
            # detections fit exactly by a "lamp" just above the camera, which hardly any frame
            # would have in view)
            judged_at = np.array([judged_at[0], judged_at[1], z_prior[jj, 0]])
        in_view = _in_view(judged_at, poses4, tilts, camera, margin, reach)
        ratio = len(seen) / max(1, int(in_view.sum()))
        if n_det < cfg.min_observations:
            dropped.append(
                DroppedLamp(c.identity, f"min_occurrences: {n_det} < {cfg.min_observations}")
            )
            continue
        if ratio < cfg.min_detect_ratio:
            dropped.append(
                DroppedLamp(
                    c.identity,
                    f"spurious: detected in {len(seen)} of {int(in_view.sum())} frames with it "
                    "in view",
                )
            )
            continue
        views = _views(obs.centres[mine])
        if views < 2:
            warnings.append(
                f"{c.identity}: seen from a single place only: its position rests on one pose"
            )
        central_mine = members_of[c.identity]
        bp, _ = backproject_to_plane(
            obs.centres[central_mine], obs.dirs[central_mine], float(positions[jj, 2])
        )
        scatter = float(np.sqrt(np.mean(np.sum((bp[:, :2] - positions[jj, :2]) ** 2, axis=1))))
        freq_hz, freq_std = None, None
        if c.frequency_hz is not None:
            labs = [int(n[5:]) for n in c.all_members() if n.startswith("fdma:")]
            cnt = clusters.counts[labs]
            freq_hz = float(np.sum(clusters.centers[labs] * cnt) / cnt.sum())
            pooled_f = float(np.sqrt(np.sum(clusters.std_hz[labs] ** 2 * cnt) / cnt.sum()))
            freq_std = pooled_f / math.sqrt(float(cnt.sum()))
        cov = np.asarray(covs[jj], dtype=np.float64)
        lamps.append(
            CalibratedLamp(
                uid=c.uid,
                frequency_hz=freq_hz,
                position=np.asarray(positions[jj], dtype=np.float64),
                observations=n_det,
                spread_m=float(math.sqrt(max(0.0, cov[0, 0] + cov[1, 1]))),
                cov=cov,
                identity=c.identity,
                scatter_m=scatter,
                frequency_std_hz=freq_std,
                views=views,
                height_from="given" if given else ("parallax" if parallax[jj] else "others"),
            )
        )
    lamps.sort(key=lambda lamp: (lamp.uid or "", lamp.frequency_hz or 0.0))
    if lamps:
        zl = np.array([lamp.position[2] for lamp in lamps])
        zsig = np.array([math.sqrt(max(0.0, float(lamp.cov[2, 2]))) for lamp in lamps])
        height, height_sigma = float(np.median(zl)), float(np.median(zsig))
        height_spread = float(zl.std())
    else:
        height, height_sigma, height_spread = h0, math.nan, math.nan
    stats = SurveyStats(
        samples=len(samples),
        detections=m,
        central_detections=n_first,
        identities=len(set(ident) - {""}),
        lamps=len(lamps),
        height_m=height,
        height_estimated=not given,
        height_sigma_m=height_sigma if not given else math.nan,
        refined_detections=int(len(used)),
        gated_detections=int((~inl).sum()),
        refine_iterations=br.iterations if br else 0,
        refine_rms_px=br.rms_px if br else math.nan,
        refine_chi2_dof=br.chi2_dof if br else math.nan,
        pixel_sigma=br.pixel_sigma if br else math.nan,
        pixel_sigma_estimated=br.pixel_sigma_estimated if br else False,
        pixel_redundancy=br.r_pixels if br else math.nan,
        pixel_factor=br.pixel_factor if br else math.nan,
        pose_factor=br.pose_factor if br else math.nan,
        drift_factor=br.drift_factor if br else math.nan,
        spacing_m=float(spacing),
        group_radius_m=float(radius),
        height_spread_m=height_spread,
        pose_model=pose_model,
    )
    return SurveyResult(lamps, dropped, stats, warnings)


def pose_velocities(ts: FloatArray, xy: FloatArray, max_gap_s: float = 0.5) -> FloatArray:
    """Each sample's horizontal velocity (N, 2) from its neighbours in time (central
    differences; one-sided at a gap of more than ``max_gap_s``; zero where both are)."""
    n = len(ts)
    out = np.zeros((n, 2))
    if n < 2:
        return out
    order = np.argsort(ts, kind="stable")
    t, p = ts[order], xy[order]
    dt = np.diff(t)
    ok = (dt > 1e-6) & (dt <= max_gap_s)
    v_seg = np.where(ok[:, None], np.diff(p, axis=0) / np.where(ok, dt, 1.0)[:, None], 0.0)
    num = np.zeros((n, 2))
    cnt = np.zeros(n)
    num[1:] += v_seg
    cnt[1:] += ok
    num[:-1] += v_seg
    cnt[:-1] += ok
    out[order] = num / np.maximum(cnt, 1.0)[:, None]
    return out


def _in_view(
    lamp: FloatArray,
    poses: FloatArray,
    tilts: FloatArray,
    camera: CameraModel,
    margin: float,
    reach_px: float = math.inf,
) -> BoolArray:
    """Samples (N,) whose camera (reported pose) has ``lamp`` (3,) inside the image and within
    ``reach_px`` of the principal point (how far from it the detector reports lamps at all)."""
    rots = _rotations(poses[:, 3], tilts[:, 0], tilts[:, 1])
    pc = np.einsum("nji,nj->ni", rots, lamp[None, :] - poses[:, :3])
    front = pc[:, 2] > 1e-6
    z = np.where(front, pc[:, 2], 1.0)
    x, y = pc[:, 0] / z, pc[:, 1] / z
    u = camera.cx + camera.fx * x
    v = camera.cy + camera.fy * y
    inside = (u >= margin) & (u <= camera.width - margin)
    inside &= (v >= margin) & (v <= camera.height - margin)
    inside &= np.hypot(u - camera.cx, v - camera.cy) <= reach_px
    return np.asarray(front & inside, dtype=np.bool_)
