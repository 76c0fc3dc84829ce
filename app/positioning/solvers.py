"""Camera pose from identified ceiling lamps: PnP, two lamps + gravity, one lamp + gravity + yaw.

Conventions: see :mod:`app.positioning`. World x east / y north / z up, metres; OpenCV camera
axes (x right, y down, z forward); pixels (u, v) with the origin at the centre of the top-left
pixel, *distorted* (as the sensor sees them; ``CameraModel.dist`` is applied). A pose is
``r_wc`` (3, 3, camera axes -> world axes) and ``position`` (3,), the camera centre in world
metres. ``gravity_cam`` is the unit gravity vector in camera axes (an accelerometer reading; a
level upward-looking camera has ``[0, 0, -1]``). ``heading_deg`` is the yaw of the camera x axis
(counter-clockwise from world +x), ``camera_height_m`` the camera centre's world z. Angles are
degrees at the API boundary and radians inside. Sigmas are 1-sigma: ``pixel_sigma`` per pixel
coordinate, ``gravity_sigma_deg`` per tilt axis, ``lamp_sigma_m`` per lamp coordinate (how well
the lamp map was surveyed). Covariances are of the camera centre, in m^2.

Uncertainty model: every solver ends in the same linearised error propagation. The measurements
(pixels; gravity, heading and camera height when the solver uses them) are stacked with their
covariances ``W^-1`` and ``cov6 = (J^T W J)^-1`` with ``J`` the numeric Jacobian of the predicted
measurements w.r.t. the pose (camera centre, small world-frame rotation). For the closed-form
solvers the system is exactly determined, so this *is* the propagation of the input noise through
the closed form. For PnP it is scaled by ``max(1, chi2 / (2N - 6))`` so that residuals larger than
``pixel_sigma`` (or ``lamp_sigma_m``) explain widen the covariance.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum

import cv2
import numpy as np
from numpy.typing import NDArray

from app.positioning.camera import CameraModel
from app.positioning.geometry import (
    GRAVITY_WORLD,
    FloatArray,
    Pose,
    rot_z,
    tilt_from_gravity,
    ypr_from_rotation,
)

__all__ = [
    "FailReason",
    "PoseSolution",
    "Validation",
    "solve_pose",
    "validate_pose",
]

METHOD_PNP = "pnp"
METHOD_TWO_LAMP = "two_lamp_gravity"
METHOD_ONE_LAMP = "one_lamp_gravity_heading"

#: Whitened RMS residual per lamp above which a PnP fit is considered wrong (about 5 sigma).
RESIDUAL_GATE = 5.0
#: A candidate whose gravity disagrees by more than this many gravity sigmas does not fit.
GRAVITY_GATE = 5.0
#: Relative second singular value of the centred lamp positions below which lamps are collinear.
COLLINEAR_RATIO = 1e-3
#: Condition number of the information matrix above which the geometry is degenerate.
MAX_CONDITION = 1e12

_JAC_STEP = 1e-6


class FailReason(StrEnum):
    TOO_FEW_LAMPS = "too_few_lamps"
    MISSING_GRAVITY = "missing_gravity"
    MISSING_HEADING = "missing_heading"
    MISSING_HEIGHT = "missing_height"
    DEGENERATE = "degenerate_geometry"
    BEHIND_CAMERA = "behind_camera"
    ABOVE_LAMPS = "above_lamps"
    NO_CONVERGENCE = "no_convergence"
    INVALID_INPUT = "invalid_input"


@dataclass(frozen=True)
class PoseSolution:
    """Result of :func:`solve_pose`; ``ok`` False means every pose field is None / nan."""

    ok: bool
    method: str
    reason: FailReason | None
    message: str
    position: FloatArray | None
    r_wc: FloatArray | None
    covariance: FloatArray | None
    accuracy_m: float
    residual_px: float
    lamps_used: int
    inlier_mask: NDArray[np.bool_] | None

    def ypr(self) -> tuple[float, float, float]:
        """(yaw, pitch, roll) in degrees of ``r_wc``; nan on failure."""
        if self.r_wc is None:
            return (math.nan, math.nan, math.nan)
        return ypr_from_rotation(self.r_wc)


@dataclass(frozen=True)
class Validation:
    consistent: bool
    error_m: float
    reason: str


# --------------------------------------------------------------------------------------------
# Small rotation / projection helpers


def _so3_exp(w: FloatArray) -> FloatArray:
    """Rotation matrix of the rotation vector ``w`` (3,) in radians (Rodrigues)."""
    theta = float(np.linalg.norm(w))
    k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-12:
        return np.asarray(np.eye(3) + k, dtype=np.float64)
    k /= theta
    return np.asarray(
        np.eye(3) + math.sin(theta) * k + (1.0 - math.cos(theta)) * (k @ k), dtype=np.float64
    )


def _wrap_rad(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def _distort(camera: CameraModel, xn: FloatArray) -> FloatArray:
    pts = np.column_stack([xn, np.ones(len(xn))]).reshape(-1, 1, 3)
    uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), camera.matrix, camera.dist_coeffs)
    return np.asarray(uv, dtype=np.float64).reshape(-1, 2)


def _bearings(camera: CameraModel, uv: FloatArray) -> FloatArray:
    """Unit rays (N, 3) of pixels (N, 2), exact to ~1e-12 also with strong distortion.

    ``CameraModel.bearings`` relies on ``cv2.undistortPoints`` (a few fixed-point iterations,
    off by up to ~1e-5 rad near the corners of a wide lens); this polishes its result with
    Newton steps on the distortion model.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    xn = camera.normalized(uv)
    if camera.has_distortion:
        h = 1e-7
        for _ in range(4):
            n = len(xn)
            stacked = np.vstack([xn, xn + [h, 0.0], xn + [0.0, h]])
            proj = _distort(camera, stacked)
            base, du, dv = proj[:n], proj[n : 2 * n], proj[2 * n :]
            jac = np.stack([(du - base) / h, (dv - base) / h], axis=2)  # (N, 2, 2)
            step = np.linalg.solve(jac, (uv - base)[:, :, None])[:, :, 0]
            xn = xn + step
            if float(np.max(np.abs(step))) < 1e-13:
                break
    rays = np.column_stack([xn, np.ones(len(xn))])
    return np.asarray(rays / np.linalg.norm(rays, axis=1, keepdims=True), dtype=np.float64)


def _yaw_rad(r_wc: FloatArray) -> float:
    return math.atan2(float(r_wc[1, 0]), float(r_wc[0, 0]))


def _project(
    camera: CameraModel, world: FloatArray, r_wc: FloatArray, position: FloatArray
) -> FloatArray:
    uv, _ = camera.project(world, Pose(position, r_wc))
    return uv


def _to_cv(r_wc: FloatArray, position: FloatArray) -> tuple[FloatArray, FloatArray]:
    r_cw = r_wc.T
    rvec, _ = cv2.Rodrigues(r_cw)
    tvec = -r_cw @ position
    return np.asarray(rvec, dtype=np.float64).reshape(3, 1), np.asarray(
        tvec, dtype=np.float64
    ).reshape(3, 1)


def _from_cv(rvec: FloatArray, tvec: FloatArray) -> tuple[FloatArray, FloatArray]:
    r_cw, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    r_cw = np.asarray(r_cw, dtype=np.float64)
    position = -r_cw.T @ np.asarray(tvec, dtype=np.float64).reshape(3)
    return np.asarray(r_cw.T, dtype=np.float64), np.asarray(position, dtype=np.float64)


def _kabsch(p_c: FloatArray, p_w: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Proper rigid transform with ``p_w ~ R_wc @ p_c + position`` (least squares)."""
    mc, mw = p_c.mean(axis=0), p_w.mean(axis=0)
    h = (p_c - mc).T @ (p_w - mw)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r_wc = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return np.asarray(r_wc, dtype=np.float64), np.asarray(mw - r_wc @ mc, dtype=np.float64)


# --------------------------------------------------------------------------------------------
# Uncertainty: one linearised propagation shared by all solvers


@dataclass(frozen=True)
class _Priors:
    """Non-pixel measurements a solver used, with their 1-sigma (radians / metres)."""

    gravity_cam: FloatArray | None = None
    gravity_sigma: float = 0.0
    heading_rad: float | None = None
    heading_sigma: float = 0.0
    height_m: float | None = None
    height_sigma: float = 0.0


def _numeric_jacobian(
    fun: Callable[[FloatArray, FloatArray], FloatArray],
    r_wc: FloatArray,
    position: FloatArray,
    wrap: bool = False,
) -> FloatArray:
    """Central-difference Jacobian of ``fun(r_wc, position)`` w.r.t. (centre, world rotation)."""
    cols: list[FloatArray] = []
    for k in range(6):
        step = np.zeros(3)
        step[k % 3] = _JAC_STEP
        if k < 3:
            plus, minus = fun(r_wc, position + step), fun(r_wc, position - step)
        else:
            plus = fun(_so3_exp(step) @ r_wc, position)
            minus = fun(_so3_exp(-step) @ r_wc, position)
        diff = plus - minus
        if wrap:
            diff = (diff + math.pi) % (2.0 * math.pi) - math.pi
        cols.append(np.asarray(diff, dtype=np.float64).ravel() / (2.0 * _JAC_STEP))
    return np.asarray(np.column_stack(cols), dtype=np.float64)


@dataclass(frozen=True)
class _Uncertainty:
    cov6: FloatArray  # (6, 6) over (centre xyz, world rotation xyz)
    chi2: float  # whitened squared pixel residual
    condition: float


def _uncertainty(
    camera: CameraModel,
    world: FloatArray,
    pixels: FloatArray,
    r_wc: FloatArray,
    position: FloatArray,
    pixel_sigma: float,
    lamp_sigma: float,
    priors: _Priors,
) -> _Uncertainty:
    n = len(world)
    uv = _project(camera, world, r_wc, position)
    j_pix = _numeric_jacobian(
        lambda r, p: _project(camera, world, r, p).ravel(), r_wc, position
    )  # (2N, 6)
    info = np.zeros((6, 6))
    chi2 = 0.0
    for i in range(n):
        ji = j_pix[2 * i : 2 * i + 2]
        # A lamp displaced by dL moves its pixel like the camera displaced by -dL.
        cov_i = pixel_sigma**2 * np.eye(2) + lamp_sigma**2 * (ji[:, :3] @ ji[:, :3].T)
        w_i = np.linalg.inv(cov_i)
        info += ji.T @ w_i @ ji
        r_i = pixels[i] - uv[i]
        chi2 += float(r_i @ w_i @ r_i)
    if priors.gravity_cam is not None:
        j_g = _numeric_jacobian(lambda r, p: r.T @ GRAVITY_WORLD, r_wc, position)
        info += j_g.T @ j_g / priors.gravity_sigma**2
    if priors.heading_rad is not None:
        j_h = _numeric_jacobian(lambda r, p: np.array([_yaw_rad(r)]), r_wc, position, wrap=True)
        info += j_h.T @ j_h / priors.heading_sigma**2
    if priors.height_m is not None:
        j_z = np.zeros((1, 6))
        j_z[0, 2] = 1.0
        info += j_z.T @ j_z / priors.height_sigma**2
    eig = np.linalg.eigvalsh(info)
    condition = float(eig[-1] / eig[0]) if eig[0] > 0 else math.inf
    cov6 = np.linalg.pinv(info) if not np.isfinite(condition) else np.linalg.inv(info)
    return _Uncertainty(np.asarray(cov6, dtype=np.float64), chi2, condition)


# --------------------------------------------------------------------------------------------
# Candidate evaluation


@dataclass(frozen=True)
class _Candidate:
    r_wc: FloatArray
    position: FloatArray
    residual_px: float  # RMS of per-lamp residual norms
    whitened_rms: float  # RMS of per-lamp residual norms in units of the expected sigma
    cost: float  # whitened squared residual (+ gravity term)
    gravity_err_deg: float  # nan without gravity
    invalid: FailReason | None
    detail: str


def _evaluate(
    camera: CameraModel,
    world: FloatArray,
    pixels: FloatArray,
    r_wc: FloatArray,
    position: FloatArray,
    pixel_sigma: float,
    lamp_sigma: float,
    gravity_cam: FloatArray | None,
    gravity_sigma: float,
) -> _Candidate:
    p_c = (world - position) @ r_wc
    z = p_c[:, 2]
    invalid: FailReason | None = None
    detail = ""
    if np.any(z <= 1e-9):
        invalid = FailReason.BEHIND_CAMERA
        detail = f"{int(np.sum(z <= 1e-9))} lamp(s) behind the camera"
    elif position[2] >= float(np.min(world[:, 2])):
        invalid = FailReason.ABOVE_LAMPS
        detail = (
            f"best fit puts the camera at z={position[2]:.2f} m, above the lamps "
            f"(lowest z={float(np.min(world[:, 2])):.2f} m): mirrored lamp map or camera model?"
        )
    uv = _project(camera, world, r_wc, position)
    res = pixels - uv
    sq = np.sum(res**2, axis=1)
    f_mean = 0.5 * (camera.fx + camera.fy)
    depth = np.maximum(np.abs(z), 1e-6)
    sigma_eff2 = pixel_sigma**2 + (lamp_sigma * f_mean / depth) ** 2
    wsq = sq / sigma_eff2
    cost = float(np.sum(wsq))  # chi2 of the pixels (isotropic approximation)
    grav_err = math.nan
    if gravity_cam is not None:
        pred = r_wc.T @ GRAVITY_WORLD
        cosang = float(np.clip(pred @ gravity_cam, -1.0, 1.0))
        grav_err = math.degrees(math.acos(cosang))
        cost += (math.radians(grav_err) / gravity_sigma) ** 2
    return _Candidate(
        r_wc=r_wc,
        position=position,
        residual_px=float(np.sqrt(np.mean(sq))),
        whitened_rms=float(np.sqrt(np.mean(wsq))),
        cost=cost,
        gravity_err_deg=grav_err,
        invalid=invalid,
        detail=detail,
    )


def _fits(c: _Candidate) -> bool:
    """Pixel residual within the gate (gravity only ranks candidates, see ``_solve_pnp``)."""
    return c.whitened_rms <= RESIDUAL_GATE


def _gravity_gate_deg(gravity_sigma_deg: float) -> float:
    # PnP's own tilt is uncertain by a few degrees with 3-4 close lamps, so never below 5 deg.
    return max(GRAVITY_GATE * gravity_sigma_deg, 5.0)


# --------------------------------------------------------------------------------------------
# PnP


def _p3p(bearings: FloatArray, world: FloatArray) -> list[tuple[FloatArray, FloatArray]]:
    """All P3P poses for 3 lamps (OpenCV 5 needs 4 points for its P3P solvers).

    With distances ``s_i`` along the unit bearings, ``s2`` and ``s3`` follow from ``s1`` through
    the law of cosines (two signs each); the remaining side gives a 1-D equation in ``s1`` whose
    sign changes are bracketed on a dense grid and polished by bisection.
    """
    j1, j2, j3 = bearings
    c_ab, c_ac, c_bc = float(j1 @ j2), float(j1 @ j3), float(j2 @ j3)
    d12 = float(np.linalg.norm(world[0] - world[1]))
    d13 = float(np.linalg.norm(world[0] - world[2]))
    d23 = float(np.linalg.norm(world[1] - world[2]))
    s1_max = min(
        d12 / math.sqrt(max(1.0 - c_ab**2, 1e-15)), d13 / math.sqrt(max(1.0 - c_ac**2, 1e-15))
    )

    def branches(
        s1: FloatArray, sign2: float, sign3: float
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        r2 = np.sqrt(np.maximum(d12**2 - s1**2 * (1.0 - c_ab**2), 0.0))
        r3 = np.sqrt(np.maximum(d13**2 - s1**2 * (1.0 - c_ac**2), 0.0))
        s2 = s1 * c_ab + sign2 * r2
        s3 = s1 * c_ac + sign3 * r3
        f = s2**2 + s3**2 - 2.0 * s2 * s3 * c_bc - d23**2
        return f, s2, s3

    out: list[tuple[FloatArray, FloatArray]] = []
    grid = np.linspace(1e-6, s1_max * (1.0 - 1e-12), 4000)
    for sign2 in (1.0, -1.0):
        for sign3 in (1.0, -1.0):
            f, _, _ = branches(grid, sign2, sign3)
            idx = np.nonzero(np.sign(f[:-1]) * np.sign(f[1:]) < 0)[0]
            for i in idx:
                lo, hi = float(grid[i]), float(grid[i + 1])
                f_lo = float(f[i])
                for _ in range(60):
                    mid = 0.5 * (lo + hi)
                    f_mid = float(branches(np.array([mid]), sign2, sign3)[0][0])
                    if (f_mid < 0) == (f_lo < 0):
                        lo, f_lo = mid, f_mid
                    else:
                        hi = mid
                s1 = np.array([0.5 * (lo + hi)])
                _, s2, s3 = branches(s1, sign2, sign3)
                if s2[0] <= 0 or s3[0] <= 0:
                    continue
                p_c = np.vstack([s1[0] * j1, s2[0] * j2, s3[0] * j3])
                out.append(_kabsch(p_c, world))
    return out


def _refine_lm(
    camera: CameraModel,
    world: FloatArray,
    pixels: FloatArray,
    r_wc: FloatArray,
    position: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    rvec, tvec = _to_cv(r_wc, position)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-12)
    rv, tv = cv2.solvePnPRefineLM(
        world.reshape(-1, 1, 3),
        pixels.reshape(-1, 1, 2),
        camera.matrix,
        camera.dist_coeffs,
        rvec,
        tvec,
        criteria,
    )
    return _from_cv(np.asarray(rv, dtype=np.float64), np.asarray(tv, dtype=np.float64))


def _pnp_candidates(
    camera: CameraModel,
    world: FloatArray,
    pixels: FloatArray,
    gravity_cam: FloatArray | None,
) -> list[tuple[FloatArray, FloatArray]]:
    n = len(world)
    obj = world.reshape(-1, 1, 3)
    img = pixels.reshape(-1, 1, 2)
    seeds: list[tuple[FloatArray, FloatArray]] = []
    flags = [cv2.SOLVEPNP_SQPNP]
    if n >= 4:
        flags += [cv2.SOLVEPNP_IPPE, cv2.SOLVEPNP_EPNP]
    for flag in flags:
        try:
            _, rvecs, tvecs, _ = cv2.solvePnPGeneric(
                obj, img, camera.matrix, camera.dist_coeffs, flags=flag
            )
        except cv2.error:
            continue
        for rv, tv in zip(rvecs, tvecs, strict=False):
            seeds.append(
                _from_cv(np.asarray(rv, dtype=np.float64), np.asarray(tv, dtype=np.float64))
            )
    if n == 3:
        seeds += _p3p(_bearings(camera, pixels), world)
    if gravity_cam is not None:
        # The most separated pair with gravity gives a seed in the gravity-consistent basin.
        d = np.linalg.norm(world[:, None, :2] - world[None, :, :2], axis=2)
        i, j = np.unravel_index(int(np.argmax(d)), d.shape)
        two = _two_lamp_closed_form(camera, world[[i, j]], pixels[[i, j]], gravity_cam, None)
        if not isinstance(two[0], FailReason):
            seeds.append((np.asarray(two[0]), np.asarray(two[1])))
    out: list[tuple[FloatArray, FloatArray]] = []
    for r_wc, position in seeds:
        if not (np.all(np.isfinite(r_wc)) and np.all(np.isfinite(position))):
            continue
        try:
            r_wc, position = _refine_lm(camera, world, pixels, r_wc, position)
        except cv2.error:
            pass
        if not (np.all(np.isfinite(r_wc)) and np.all(np.isfinite(position))):
            continue
        if any(
            np.linalg.norm(position - p) < 1e-7 and np.linalg.norm(r_wc - r) < 1e-7 for r, p in out
        ):
            continue
        out.append((r_wc, position))
    return out


def _best_pnp(
    camera: CameraModel,
    world: FloatArray,
    pixels: FloatArray,
    pixel_sigma: float,
    lamp_sigma: float,
    gravity_cam: FloatArray | None,
    gravity_sigma_deg: float,
) -> tuple[_Candidate | None, _Candidate | None, list[_Candidate]]:
    """(best fitting valid candidate, best fitting invalid candidate, all candidates)."""
    gravity_sigma = math.radians(gravity_sigma_deg)
    cands = [
        _evaluate(camera, world, pixels, r, p, pixel_sigma, lamp_sigma, gravity_cam, gravity_sigma)
        for r, p in _pnp_candidates(camera, world, pixels, gravity_cam)
    ]
    fitting = [c for c in cands if _fits(c)]
    valid = [c for c in fitting if c.invalid is None]
    invalid = [c for c in fitting if c.invalid is not None]
    best_valid = None
    if valid:
        if gravity_cam is None and len(world) == 3 and len(valid) > 1:
            # Three lamps and no gravity: P3P is ambiguous; prefer the most upward-looking pose
            # (lamps are on the ceiling), the closest one to a level camera.
            best_valid = max(valid, key=lambda c: float(c.r_wc[2, 2]))
        else:
            best_valid = min(valid, key=lambda c: c.cost)
    best_invalid = min(invalid, key=lambda c: c.cost) if invalid else None
    return best_valid, best_invalid, cands


def _solve_pnp(
    camera: CameraModel,
    world: FloatArray,
    pixels: FloatArray,
    gravity_cam: FloatArray | None,
    heading_deg: float | None,
    pixel_sigma: float,
    lamp_sigma: float,
    gravity_sigma_deg: float,
) -> PoseSolution:
    n = len(world)
    mask = np.ones(n, dtype=bool)
    notes: list[str] = []
    best, best_invalid, cands = _best_pnp(
        camera, world, pixels, pixel_sigma, lamp_sigma, gravity_cam, gravity_sigma_deg
    )
    if best is None and best_invalid is not None and best_invalid.invalid is not None:
        return _fail(best_invalid.invalid, best_invalid.detail, METHOD_PNP)
    gate_deg = _gravity_gate_deg(gravity_sigma_deg)
    if (
        best is not None
        and best_invalid is not None
        and best_invalid.invalid is not None
        and best.gravity_err_deg > gate_deg
        and best_invalid.gravity_err_deg <= gate_deg
    ):
        detail = f"{best_invalid.detail}; only that pose agrees with gravity_cam"
        return _fail(best_invalid.invalid, detail, METHOD_PNP)
    if best is None and n >= 5:
        loo: list[tuple[int, _Candidate]] = []
        for drop in range(n):
            keep = np.arange(n) != drop
            b, _, _ = _best_pnp(
                camera,
                world[keep],
                pixels[keep],
                pixel_sigma,
                lamp_sigma,
                gravity_cam,
                gravity_sigma_deg,
            )
            if b is not None:
                loo.append((drop, b))
        if loo:
            drop, best = min(loo, key=lambda t: t[1].cost)
            mask[drop] = False
            notes.append(f"lamp {drop} rejected as an outlier (leave-one-out)")
    if best is None:
        if not cands:
            return _fail(FailReason.NO_CONVERGENCE, "PnP found no pose", METHOD_PNP)
        top = min(cands, key=lambda c: c.cost)
        if top.invalid is not None:
            return _fail(top.invalid, top.detail, METHOD_PNP)
        best = top
        notes.append(
            f"residual {top.residual_px:.1f} px is large for pixel_sigma={pixel_sigma:g}: "
            "pose unreliable (misidentified lamp or wrong map?)"
        )
    if n == 3 and gravity_cam is None:
        distinct = {tuple(np.round(c.position, 3)) for c in cands if c.invalid is None and _fits(c)}
        if len(distinct) > 1:
            notes.append(
                f"3 lamps without gravity_cam: {len(distinct)} P3P poses fit; "
                "chose the most upward-looking"
            )
    w, p = world[mask], pixels[mask]
    unc = _uncertainty(camera, w, p, best.r_wc, best.position, pixel_sigma, lamp_sigma, _Priors())
    degenerate = unc.condition > MAX_CONDITION
    if degenerate and gravity_cam is None:
        return _fail(
            FailReason.DEGENERATE, "PnP pose is not observable from these lamps", METHOD_PNP
        )
    dof = 2 * len(w) - 6
    scale = max(1.0, unc.chi2 / dof) if dof > 0 else 1.0
    cov = unc.cov6[:3, :3] * scale
    msg = f"PnP with {int(mask.sum())} lamps"
    if gravity_cam is not None and not math.isnan(best.gravity_err_deg):
        # Compare with the combined uncertainty of gravity and of the PnP tilt itself.
        tilt_var = scale * max(float(unc.cov6[3, 3]), float(unc.cov6[4, 4]))
        limit = math.degrees(
            GRAVITY_GATE * math.sqrt(math.radians(gravity_sigma_deg) ** 2 + tilt_var)
        )
        if not degenerate and best.gravity_err_deg > limit:
            text = (
                f"gravity_cam disagrees with the PnP tilt by {best.gravity_err_deg:.1f} deg "
                f"(limit {limit:.1f} deg), not fused"
            )
            if len(w) == 3:
                # Three lamps cannot check themselves: a mirrored map fits them exactly.
                return _fail(
                    FailReason.NO_CONVERGENCE,
                    f"{text}: no 3-lamp pose fits pixels and gravity (mirrored lamp map or "
                    "camera model, misidentified lamp or bad gravity reading?)",
                    METHOD_PNP,
                )
            notes.append(text)
        else:
            fused = _fuse_gravity(
                camera, w, p, best, pixel_sigma, lamp_sigma, gravity_cam, gravity_sigma_deg
            )
            if fused.invalid is not None:
                return _fail(fused.invalid, fused.detail, METHOD_PNP)
            priors = _Priors(gravity_cam=gravity_cam, gravity_sigma=math.radians(gravity_sigma_deg))
            unc = _uncertainty(
                camera, w, p, fused.r_wc, fused.position, pixel_sigma, lamp_sigma, priors
            )
            if unc.condition > MAX_CONDITION:
                return _fail(
                    FailReason.DEGENERATE, "PnP pose is not observable from these lamps", METHOD_PNP
                )
            g_chi2 = (math.radians(fused.gravity_err_deg) / math.radians(gravity_sigma_deg)) ** 2
            scale = max(1.0, (unc.chi2 + g_chi2) / (dof + 2))
            cov = unc.cov6[:3, :3] * scale
            best = fused
            msg += " + gravity"
    _heading_note(best.r_wc, heading_deg, notes)
    return _success(METHOD_PNP, msg, notes, best, cov, mask)


def _fuse_gravity(
    camera: CameraModel,
    world: FloatArray,
    pixels: FloatArray,
    start: _Candidate,
    pixel_sigma: float,
    lamp_sigma: float,
    gravity_cam: FloatArray,
    gravity_sigma_deg: float,
) -> _Candidate:
    """Levenberg-Marquardt on whitened pixel residuals plus the gravity direction.

    The horizontal position of a PnP pose is strongly coupled with its tilt (shifting the
    camera and tilting it back barely changes the image of a small lamp patch); an
    accelerometer pins the tilt, so fusing it is worth most with few or close lamps.
    """
    f_mean = 0.5 * (camera.fx + camera.fy)
    depth = np.maximum(((world - start.position) @ start.r_wc)[:, 2], 1e-6)
    sigma = np.sqrt(pixel_sigma**2 + (lamp_sigma * f_mean / depth) ** 2)[:, None]
    g_sigma = math.radians(gravity_sigma_deg)

    def residual(r_wc: FloatArray, position: FloatArray) -> FloatArray:
        rp = (pixels - _project(camera, world, r_wc, position)) / sigma
        rg = (gravity_cam - r_wc.T @ GRAVITY_WORLD) / g_sigma
        return np.concatenate([rp.ravel(), rg])

    r_wc, position = start.r_wc, start.position
    res = residual(r_wc, position)
    cost = float(res @ res)
    lam = 1e-3
    for _ in range(30):
        jac = _numeric_jacobian(residual, r_wc, position)
        jtj, jtr = jac.T @ jac, jac.T @ res
        step: FloatArray = np.asarray(
            np.linalg.solve(jtj + lam * np.diag(np.diag(jtj) + 1e-12), -jtr), dtype=np.float64
        )
        r_new, p_new = _so3_exp(step[3:]) @ r_wc, position + step[:3]
        res_new = residual(r_new, p_new)
        cost_new = float(res_new @ res_new)
        if cost_new < cost:
            r_wc, position, res, cost = r_new, p_new, res_new, cost_new
            lam = max(lam / 10.0, 1e-9)
            if float(np.max(np.abs(step))) < 1e-10:
                break
        else:
            lam *= 10.0
            if lam > 1e6:
                break
    return _evaluate(
        camera, world, pixels, r_wc, position, pixel_sigma, lamp_sigma, gravity_cam, g_sigma
    )


# --------------------------------------------------------------------------------------------
# Two lamps + gravity, one lamp + gravity + heading


def _two_lamp_closed_form(
    camera: CameraModel,
    world: FloatArray,
    pixels: FloatArray,
    gravity_cam: FloatArray,
    heading_deg: float | None,
) -> tuple[FloatArray, FloatArray] | tuple[FailReason, str]:
    r_lc = tilt_from_gravity(gravity_cam)
    d = _bearings(camera, pixels) @ r_lc.T  # rays in the levelled frame, (2, 3)
    if np.any(d[:, 2] <= 1e-9):
        return (
            FailReason.ABOVE_LAMPS,
            "a lamp ray points level or downwards: camera is not below it",
        )
    f = d[:, :2] / d[:, 2:3]  # horizontal offset per metre of height
    delta = float(world[0, 2] - world[1, 2])
    w_vec = world[0, :2] - world[1, :2]
    dist = float(np.linalg.norm(w_vec))
    df = f[0] - f[1]
    a = float(df @ df)
    if dist < 1e-6 or a < 1e-12:
        return FailReason.DEGENERATE, "the two lamps coincide in the map or in the image"
    # |H (f1 - f2) + delta f2| = dist with H the height of lamp 1 above the camera.
    b = 2.0 * delta * float(df @ f[1])
    c = delta**2 * float(f[1] @ f[1]) - dist**2
    disc = b * b - 4.0 * a * c
    if disc < 0:
        return FailReason.DEGENERATE, "lamp heights are inconsistent with the image"
    roots = [(-b + s * math.sqrt(disc)) / (2.0 * a) for s in (1.0, -1.0)]
    sols: list[tuple[FloatArray, FloatArray]] = []
    for h1 in roots:
        h2 = h1 - delta
        if h1 <= 0 or h2 <= 0:
            continue
        v_vec = h1 * f[0] - h2 * f[1]
        yaw = math.atan2(w_vec[1], w_vec[0]) - math.atan2(v_vec[1], v_vec[0])
        rz = rot_z(yaw)
        centre_xy = np.mean(
            [world[0, :2] - h1 * rz[:2, :2] @ f[0], world[1, :2] - h2 * rz[:2, :2] @ f[1]], axis=0
        )
        position = np.array([centre_xy[0], centre_xy[1], world[0, 2] - h1])
        sols.append((np.asarray(rz @ r_lc, dtype=np.float64), position))
    if not sols:
        return FailReason.ABOVE_LAMPS, "no camera height below both lamps fits the image"
    if len(sols) > 1 and heading_deg is not None:
        sols.sort(key=lambda s: abs(_wrap_rad(_yaw_rad(s[0]) - math.radians(heading_deg))))
    elif len(sols) > 1:
        sols.sort(key=lambda s: -float(world[0, 2] - s[1][2]))
    return sols[0]


def _solve_two_lamp(
    camera: CameraModel,
    world: FloatArray,
    pixels: FloatArray,
    gravity_cam: FloatArray,
    heading_deg: float | None,
    pixel_sigma: float,
    lamp_sigma: float,
    gravity_sigma_deg: float,
    mask: NDArray[np.bool_],
    note: str = "",
) -> PoseSolution:
    sol = _two_lamp_closed_form(camera, world, pixels, gravity_cam, heading_deg)
    if isinstance(sol[0], FailReason):
        return _fail(sol[0], str(sol[1]), METHOD_TWO_LAMP)
    r_wc, position = np.asarray(sol[0]), np.asarray(sol[1])
    priors = _Priors(gravity_cam=gravity_cam, gravity_sigma=math.radians(gravity_sigma_deg))
    unc = _uncertainty(camera, world, pixels, r_wc, position, pixel_sigma, lamp_sigma, priors)
    if unc.condition > MAX_CONDITION:
        return _fail(FailReason.DEGENERATE, "two-lamp pose is not observable", METHOD_TWO_LAMP)
    cand = _evaluate(
        camera,
        world,
        pixels,
        r_wc,
        position,
        pixel_sigma,
        lamp_sigma,
        gravity_cam,
        math.radians(gravity_sigma_deg),
    )
    notes = [note] if note else []
    _heading_note(r_wc, heading_deg, notes)
    return _success(METHOD_TWO_LAMP, "2 lamps + gravity", notes, cand, unc.cov6[:3, :3], mask)


def _two_lamp_fallback(
    camera: CameraModel,
    world: FloatArray,
    pixels: FloatArray,
    gravity_cam: FloatArray,
    heading_deg: float | None,
    pixel_sigma: float,
    lamp_sigma: float,
    gravity_sigma_deg: float,
    note: str,
) -> PoseSolution:
    """Two-lamp solver on the most separated pair of ``world`` (N >= 3, PnP unusable)."""
    dd = np.linalg.norm(world[:, None, :] - world[None, :, :], axis=2)
    i, j = np.unravel_index(int(np.argmax(dd)), dd.shape)
    mask = np.zeros(len(world), dtype=bool)
    mask[[i, j]] = True
    return _solve_two_lamp(
        camera,
        world[mask],
        pixels[mask],
        gravity_cam,
        heading_deg,
        pixel_sigma,
        lamp_sigma,
        gravity_sigma_deg,
        mask,
        note=note,
    )


def _solve_one_lamp(
    camera: CameraModel,
    world: FloatArray,
    pixels: FloatArray,
    gravity_cam: FloatArray,
    heading_deg: float,
    camera_height_m: float,
    pixel_sigma: float,
    lamp_sigma: float,
    gravity_sigma_deg: float,
    heading_sigma_deg: float,
    height_sigma_m: float,
) -> PoseSolution:
    r_wc = rot_z(math.radians(heading_deg)) @ tilt_from_gravity(gravity_cam)
    ray = r_wc @ _bearings(camera, pixels)[0]
    height = float(world[0, 2]) - camera_height_m
    if height <= 0:
        return _fail(
            FailReason.ABOVE_LAMPS,
            f"camera_height_m={camera_height_m:.2f} is not below the lamp (z={world[0, 2]:.2f})",
            METHOD_ONE_LAMP,
        )
    if ray[2] <= 1e-9:
        return _fail(
            FailReason.ABOVE_LAMPS, "the lamp ray points level or downwards", METHOD_ONE_LAMP
        )
    position = world[0] - ray * (height / ray[2])
    priors = _Priors(
        gravity_cam=gravity_cam,
        gravity_sigma=math.radians(gravity_sigma_deg),
        heading_rad=math.radians(heading_deg),
        heading_sigma=math.radians(heading_sigma_deg),
        height_m=camera_height_m,
        height_sigma=height_sigma_m,
    )
    unc = _uncertainty(camera, world, pixels, r_wc, position, pixel_sigma, lamp_sigma, priors)
    cand = _evaluate(
        camera,
        world,
        pixels,
        r_wc,
        position,
        pixel_sigma,
        lamp_sigma,
        gravity_cam,
        math.radians(gravity_sigma_deg),
    )
    return _success(
        METHOD_ONE_LAMP,
        "1 lamp + gravity + heading + height",
        [],
        cand,
        unc.cov6[:3, :3],
        np.ones(1, dtype=bool),
    )


# --------------------------------------------------------------------------------------------
# Results


def _fail(reason: FailReason, message: str, method: str = "") -> PoseSolution:
    return PoseSolution(
        ok=False,
        method=method,
        reason=reason,
        message=message,
        position=None,
        r_wc=None,
        covariance=None,
        accuracy_m=math.nan,
        residual_px=math.nan,
        lamps_used=0,
        inlier_mask=None,
    )


def _success(
    method: str,
    message: str,
    notes: list[str],
    cand: _Candidate,
    cov: FloatArray,
    mask: NDArray[np.bool_],
) -> PoseSolution:
    cov = 0.5 * (cov + cov.T)
    acc = math.sqrt(max(float(cov[0, 0] + cov[1, 1]), 0.0))
    text = "; ".join([message, *notes])
    return PoseSolution(
        ok=True,
        method=method,
        reason=None,
        message=text,
        position=np.asarray(cand.position, dtype=np.float64).copy(),
        r_wc=np.asarray(cand.r_wc, dtype=np.float64).copy(),
        covariance=np.asarray(cov, dtype=np.float64),
        accuracy_m=acc,
        residual_px=cand.residual_px,
        lamps_used=int(mask.sum()),
        inlier_mask=np.asarray(mask, dtype=bool).copy(),
    )


def _heading_note(r_wc: FloatArray, heading_deg: float | None, notes: list[str]) -> None:
    if heading_deg is None:
        return
    diff = _wrap_deg(math.degrees(_yaw_rad(r_wc)) - heading_deg)
    if abs(diff) > 10.0:
        notes.append(f"heading_deg disagrees with the solved yaw by {diff:.0f} deg")


# --------------------------------------------------------------------------------------------
# Public API


def _finite_positive(x: float) -> bool:
    return bool(np.isfinite(x)) and x > 0


def solve_pose(
    world: FloatArray,
    pixels: FloatArray,
    camera: CameraModel,
    *,
    gravity_cam: FloatArray | None = None,
    heading_deg: float | None = None,
    camera_height_m: float | None = None,
    pixel_sigma: float = 1.0,
    gravity_sigma_deg: float = 1.0,
    heading_sigma_deg: float = 3.0,
    height_sigma_m: float = 0.05,
    lamp_sigma_m: float = 0.0,
) -> PoseSolution:
    """Camera pose from lamps at ``world`` (N, 3) seen at ``pixels`` (N, 2).

    Dispatch by what is available: N >= 3 -> PnP (gravity, if given, picks among ambiguous
    candidates; collinear lamps with gravity fall back to the two-lamp solver on the most
    separated pair); N == 2 + ``gravity_cam`` -> two-lamp closed form; N == 1 + ``gravity_cam`` +
    ``heading_deg`` + ``camera_height_m`` -> one-lamp solution. Never raises: bad input or
    geometry gives ``ok=False`` with a :class:`FailReason` and a message.

    ``lamp_sigma_m`` (an extension; default 0) is the 1-sigma survey error of each lamp
    coordinate. It is added to the pixel noise in the covariance and in the PnP residual gate.
    """
    try:
        w = np.asarray(world, dtype=np.float64)
        px = np.asarray(pixels, dtype=np.float64)
    except (TypeError, ValueError):
        return _fail(FailReason.INVALID_INPUT, "world and pixels must be numeric arrays")
    if w.size == 0 and px.size == 0:
        return _fail(FailReason.TOO_FEW_LAMPS, "no lamps in view")
    if w.ndim != 2 or w.shape[1] != 3 or px.ndim != 2 or px.shape[1] != 2 or len(w) != len(px):
        return _fail(
            FailReason.INVALID_INPUT,
            f"world must be (N, 3) and pixels (N, 2); got {w.shape} and {px.shape}",
        )
    if not (np.all(np.isfinite(w)) and np.all(np.isfinite(px))):
        return _fail(FailReason.INVALID_INPUT, "world and pixels must be finite")
    sigmas = (pixel_sigma, gravity_sigma_deg, heading_sigma_deg, height_sigma_m)
    if not all(_finite_positive(float(s)) for s in sigmas) or not (
        np.isfinite(lamp_sigma_m) and lamp_sigma_m >= 0
    ):
        return _fail(FailReason.INVALID_INPUT, "sigmas must be finite and positive")
    g: FloatArray | None = None
    if gravity_cam is not None:
        g = np.asarray(gravity_cam, dtype=np.float64).reshape(-1)
        norm = float(np.linalg.norm(g)) if g.shape == (3,) else math.nan
        if not (np.isfinite(norm) and norm > 1e-9):
            return _fail(
                FailReason.INVALID_INPUT, "gravity_cam must be a finite non-zero (3,) vector"
            )
        g = g / norm
    if heading_deg is not None and not np.isfinite(heading_deg):
        return _fail(FailReason.INVALID_INPUT, "heading_deg must be finite")
    if camera_height_m is not None and not np.isfinite(camera_height_m):
        return _fail(FailReason.INVALID_INPUT, "camera_height_m must be finite")

    n = len(w)
    try:
        if n >= 3:
            centred = w - w.mean(axis=0)
            sv = np.linalg.svd(centred, compute_uv=False)
            if sv[0] < 1e-6 or sv[1] < COLLINEAR_RATIO * sv[0]:
                if g is None:
                    return _fail(
                        FailReason.DEGENERATE,
                        f"{n} lamps are collinear: PnP is ambiguous (give gravity_cam to use "
                        "the two-lamp solver)",
                        METHOD_PNP,
                    )
                return _two_lamp_fallback(
                    camera,
                    w,
                    px,
                    g,
                    heading_deg,
                    pixel_sigma,
                    lamp_sigma_m,
                    gravity_sigma_deg,
                    f"{n} collinear lamps: used the outer two",
                )
            pnp = _solve_pnp(
                camera, w, px, g, heading_deg, pixel_sigma, lamp_sigma_m, gravity_sigma_deg
            )
            if pnp.reason is FailReason.DEGENERATE and g is not None:
                return _two_lamp_fallback(
                    camera,
                    w,
                    px,
                    g,
                    heading_deg,
                    pixel_sigma,
                    lamp_sigma_m,
                    gravity_sigma_deg,
                    f"{pnp.message}: used the outer two lamps + gravity",
                )
            return pnp
        if n == 2:
            if g is None:
                return _fail(
                    FailReason.MISSING_GRAVITY, "2 usable lamps and no gravity_cam: PnP needs 3"
                )
            return _solve_two_lamp(
                camera,
                w,
                px,
                g,
                heading_deg,
                pixel_sigma,
                lamp_sigma_m,
                gravity_sigma_deg,
                np.ones(2, dtype=bool),
            )
        if g is None:
            return _fail(
                FailReason.MISSING_GRAVITY,
                "1 usable lamp and no gravity_cam: needs gravity_cam, heading_deg and "
                "camera_height_m (or 3 lamps for PnP)",
            )
        if heading_deg is None:
            return _fail(
                FailReason.MISSING_HEADING, "1 usable lamp and no heading_deg: yaw is unknown"
            )
        if camera_height_m is None:
            return _fail(
                FailReason.MISSING_HEIGHT,
                "1 usable lamp and no camera_height_m: distance to the lamp is unknown",
            )
        return _solve_one_lamp(
            camera,
            w,
            px,
            g,
            float(heading_deg),
            float(camera_height_m),
            pixel_sigma,
            lamp_sigma_m,
            gravity_sigma_deg,
            heading_sigma_deg,
            height_sigma_m,
        )
    except (cv2.error, np.linalg.LinAlgError, ValueError, FloatingPointError) as exc:
        return _fail(FailReason.NO_CONVERGENCE, f"numerical failure: {exc}")


def validate_pose(
    solution: PoseSolution,
    claimed_position: FloatArray,
    claimed_yaw_deg: float | None = None,
    *,
    min_tolerance_m: float = 0.10,
    sigma_factor: float = 3.0,
    yaw_tolerance_deg: float = 10.0,
) -> Validation:
    """Is a claimed pose consistent with a solved one?

    ``error_m`` is the *horizontal* (x, y) distance between the claimed and solved camera
    centres, since ``accuracy_m`` is a horizontal accuracy. The claim is consistent when
    ``error_m <= max(min_tolerance_m, sigma_factor * accuracy_m)`` and, when ``claimed_yaw_deg``
    is given, the yaw differs by at most ``yaw_tolerance_deg``.
    """
    if not solution.ok or solution.position is None or solution.r_wc is None:
        why = solution.reason.value if solution.reason is not None else "unknown"
        return Validation(False, math.nan, f"no solved pose to compare with ({why})")
    claim = np.asarray(claimed_position, dtype=np.float64).reshape(-1)
    if claim.size < 2 or not np.all(np.isfinite(claim[:3])):
        return Validation(False, math.nan, "claimed position is not a finite (3,) vector")
    error = float(np.linalg.norm(claim[:2] - solution.position[:2]))
    acc = solution.accuracy_m if np.isfinite(solution.accuracy_m) else 0.0
    tol = max(min_tolerance_m, sigma_factor * acc)
    if error > tol:
        return Validation(
            False,
            error,
            f"claimed position is {error * 100:.1f} cm away (tolerance {tol * 100:.1f} cm)",
        )
    if claimed_yaw_deg is not None:
        yaw_err = abs(_wrap_deg(solution.ypr()[0] - claimed_yaw_deg))
        if not np.isfinite(yaw_err) or yaw_err > yaw_tolerance_deg:
            return Validation(
                False,
                error,
                f"claimed yaw is {yaw_err:.1f} deg off (tolerance {yaw_tolerance_deg:g} deg)",
            )
    return Validation(True, error, f"within {tol * 100:.1f} cm of the solved position")
