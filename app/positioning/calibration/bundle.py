"""Joint refinement of a surveyed lamp map: lamps and robot poses (a small bundle adjustment).

Unknowns: every lamp's ``(x, y, z)``; per survey sample a correction ``(dx, dy, dz, dyaw,
dpitch, droll)`` of the camera pose the robot reported; and the robot's pose *drift* (x, y, yaw)
at every sample. Measurements: the pixels of the detections (reprojection error, isotropic
``pixel_sigma``), the reported poses as a prior (the robot's odometry / SLAM) and, where given,
a prior on a lamp's height.

The prior is the robot's pose error model, a slowly varying drift plus a per-frame jitter: the
drift is a Gauss-Markov (Ornstein-Uhlenbeck) process over time, ``d_k = a_k d_(k-1) + q_k``
with ``a_k = exp(-dt_k / correlation_s)`` and ``q_k ~ N(0, (1 - a_k^2) D)`` (``D`` its
stationary covariance), and each sample's correction differs from it by white noise, ``delta_s
- d_s ~ N(0, W)``. ``D`` is the reported ``pose_cov`` in x, y and yaw; ``W`` its z, pitch and
roll, a per-frame jitter of ``jitter_share`` times ``D`` on top and, while the robot moves, its
pose/image synchronisation error along the velocity. Taking the whole reported covariance as
the drift and adding the jitter to it errs on the safe side: whatever the true split of
``pose_cov`` into drift and a jitter of up to ``jitter_share``, the model's pose covariance is
at least the true one, and so is the lamps' covariance it gives. Frames close together in time thus
share their pose error, and what the prior trusts is the motion between them (the odometry),
not each reported pose on its own: this is the generalised least-squares solution for
correlated pose errors, whose precision is sparse (a chain), where independent per-sample
priors would count a pass's shared drift as many independent measurements.

Dead-reckoned poses (odometry only, ``pose_model="random_walk"``) have no bounded drift: their
error is a random walk, carried from sample to sample as odometry carries it, ``d_k = F_k
d_(k-1) + q_k``, ``F_k`` the heading error's effect on the position along the reported step and
``q_k ~ N(0, P_k - F_k P_(k-1) F_k^T)`` what the reported covariance ``P`` gains beyond that: a
chain again, with 3 x 3 blocks.

Levenberg-Marquardt on the normal equations. Each sample's six corrections are eliminated first
(independent 6 x 6 blocks once the drift and the lamps are given), then the drift (block
tridiagonal in time: :class:`~app.positioning.calibration.blocktri.BlockTridiagonal`, cyclic
reduction), which leaves ``3 K x 3 K`` for K lamps; robust Huber weights and a gate on the
whitened pixel residual. It starts from the reported poses (no correction, no drift) and the
survey's own first guess of the lamps.

Noise: the pixel sigma by variance-component estimation (the pixels' chi-square over their
own redundancy ``n - tr(N^-1 N_pixels)``, where that redundancy is large enough to tell);
convergence by the lamps' step in units of their sigma.

Covariances: the lamps' block of ``N^-1``, in three parts (``N^-1 N_group N^-1``): the
pixels', the pose prior's (drift and jitter) and the height priors'. The pixel and pose parts
are each scaled by their own variance factor when it exceeds 1 (reported ``pose_cov`` too
optimistic: the pose prior's chi-square, drift innovations included, over its redundancy; pixel
sigma given but contradicted by the residuals). docs/calibration.md says what this covers and
how it was checked.

This is VLP Hub's own step beyond *Calibrating a VLP system with a mobile robot*
(docs/references.md), whose filters give the first guess. Conventions: see
:mod:`app.positioning.calibration.survey` (pose angles in degrees, ``R_wc = Rz(yaw) @ Ry(pitch)
@ Rx(roll)``, pixels undistorted to normalised coordinates ``xn`` by the caller).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from app.positioning.calibration.blocktri import BlockTridiagonal
from app.positioning.geometry import FloatArray

__all__ = ["BundleResult", "adjust_bundle", "pose_covariance_grows", "rotations_wc"]

IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]
DEG = math.pi / 180.0
#: A variance component is estimated only from this much redundancy (its relative standard
#: error sqrt(2 / r) is then <= 20 %); below it the model's own value stands.
MIN_REDUNDANCY = 50.0
#: A variance factor of the pose priors (never below 1: it can only widen) needs less: 20
#: (relative standard error <= 32 %); a short survey's drift chain has a few dozen.
MIN_FACTOR_REDUNDANCY = 20.0
#: Levenberg-Marquardt damping (times the diagonal): the start, and the factor it goes down by
#: after a good step and up by after a bad one. Small: the first guess is close and the drift
#: makes the problem ill-conditioned along the lamp heights, where a larger damping crawls.
LM_START, LM_FACTOR, LM_MIN = 1e-6, 10.0, 1e-12


def rotations_wc(yaw_deg: FloatArray, pitch_deg: FloatArray, roll_deg: FloatArray) -> FloatArray:
    """``R_wc = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` for (N,) angles in degrees -> (N, 3, 3)."""
    y, p, r = np.radians(yaw_deg), np.radians(pitch_deg), np.radians(roll_deg)
    cy, sy, cp, sp, cr, sr = np.cos(y), np.sin(y), np.cos(p), np.sin(p), np.cos(r), np.sin(r)
    out = np.empty((len(y), 3, 3))
    out[:, 0, 0] = cy * cp
    out[:, 0, 1] = cy * sp * sr - sy * cr
    out[:, 0, 2] = cy * sp * cr + sy * sr
    out[:, 1, 0] = sy * cp
    out[:, 1, 1] = sy * sp * sr + cy * cr
    out[:, 1, 2] = sy * sp * cr - cy * sr
    out[:, 2, 0] = -sp
    out[:, 2, 1] = cp * sr
    out[:, 2, 2] = cp * cr
    return out


@dataclass(frozen=True)
class BundleResult:
    """Output of :func:`adjust_bundle`: ``lamps`` (K, 3), ``covs`` (K, 3, 3) m^2 (pixels, poses
    with their correlated drift, height priors), ``pose_delta`` (S, 6) corrections (m, m, m,
    deg, deg, deg), ``inliers`` (M,), ``pixel_sigma`` (the one used), ``rms_px``, ``chi2_dof``,
    ``iterations``, ``converged``; ``pixel_sigma_estimated``: the data set the pixel sigma (else
    it is the one given: the pixels' redundancy ``r_pixels`` was too small to tell);
    ``r_pixels`` / ``r_poses``: redundancy of the pixels and of the pose priors (jitter and
    drift); ``pixel_factor``: the variance factor (>= 1) applied to the pixels' part of
    ``covs``; ``pose_factor``: the larger of those applied to the jitter's and the drift's parts
    (``drift_factor``: the drift's); ``drift`` (S, 3): the estimated drift (x, y in m, yaw in
    deg) at each sample, the slowly varying part of ``pose_delta`` (zero without sample times);
    ``r_drift``: the drift chain's share of ``r_poses`` (nan without it)."""

    lamps: FloatArray
    covs: FloatArray
    pose_delta: FloatArray
    inliers: BoolArray
    pixel_sigma: float
    rms_px: float
    chi2_dof: float
    iterations: int
    converged: bool
    pixel_sigma_estimated: bool = False
    r_pixels: float = math.nan
    r_poses: float = math.nan
    pixel_factor: float = 1.0
    pose_factor: float = 1.0
    drift: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    r_drift: float = math.nan
    drift_factor: float = 1.0


class _Problem:
    def __init__(
        self,
        lamp_index: IntArray,
        sample_index: IntArray,
        centres: FloatArray,
        angles_deg: FloatArray,
        xn: FloatArray,
        scale: FloatArray,
    ) -> None:
        self.j = lamp_index
        self.s = sample_index
        self.centres = centres
        self.angles = angles_deg
        self.xn = xn
        self.scale = scale

    def residuals(self, lamps: FloatArray, delta: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Pixel residuals (M, 2) and camera-frame points (M, 3)."""
        d = delta[self.s]
        c = self.centres + d[:, :3]
        ang = self.angles + d[:, 3:]
        rots = rotations_wc(ang[:, 0], ang[:, 1], ang[:, 2])
        pc = ((lamps[self.j] - c)[:, None, :] @ rots)[:, 0, :]
        z = np.where(pc[:, 2] > 1e-6, pc[:, 2], 1e-6)
        res = (pc[:, :2] / z[:, None] - self.xn) * self.scale
        return np.asarray(res, dtype=np.float64), np.asarray(pc, dtype=np.float64)

    def jacobians(self, lamps: FloatArray, delta: FloatArray) -> tuple[FloatArray, FloatArray]:
        """d(res)/d(lamp) (M, 2, 3) and d(res)/d(pose delta) (M, 2, 6), angles per degree."""
        d = delta[self.s]
        c = self.centres + d[:, :3]
        ang = self.angles + d[:, 3:]
        rots = rotations_wc(ang[:, 0], ang[:, 1], ang[:, 2])
        rel = lamps[self.j] - c
        pc = (rel[:, None, :] @ rots)[:, 0, :]
        z = np.where(pc[:, 2] > 1e-6, pc[:, 2], 1e-6)
        m = len(z)
        dpi = np.zeros((m, 2, 3))
        dpi[:, 0, 0] = dpi[:, 1, 1] = 1.0 / z
        dpi[:, 0, 2] = -pc[:, 0] / z**2
        dpi[:, 1, 2] = -pc[:, 1] / z**2
        jl = self.scale[None, :, None] * (dpi @ np.swapaxes(rots, 1, 2))
        jp = np.empty((m, 2, 6))
        jp[:, :, :3] = -jl
        base = pc[:, :2] / z[:, None]
        eps = 1e-4  # deg
        for k in range(3):
            a2 = ang.copy()
            a2[:, k] += eps
            r2 = rotations_wc(a2[:, 0], a2[:, 1], a2[:, 2])
            p2 = (rel[:, None, :] @ r2)[:, 0, :]
            z2 = np.where(p2[:, 2] > 1e-6, p2[:, 2], 1e-6)
            jp[:, :, 3 + k] = (p2[:, :2] / z2[:, None] - base) / eps * self.scale
        return np.asarray(jl, dtype=np.float64), jp


def _pairs_in_samples(s_sorted: IntArray) -> tuple[IntArray, IntArray]:
    """All ordered index pairs (a, b) of detections (sorted by sample) in the same sample."""
    m = len(s_sorted)
    if m == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    _, start, count = np.unique(s_sorted, return_index=True, return_counts=True)
    group = np.repeat(np.arange(len(start)), count)
    rep = count[group]
    ia = np.repeat(np.arange(m), rep)
    first = np.repeat(np.cumsum(rep) - rep, rep)
    ib = start[group][ia] + (np.arange(len(ia)) - first)
    return ia.astype(np.int64), ib.astype(np.int64)


def _sum_by(idx: IntArray, vals: FloatArray, n: int) -> FloatArray:
    """``out[k] = sum of vals[idx == k]`` for (M, ...) ``vals`` -> (n, ...) (bincount, not the
    slow ``np.add.at``)."""
    tail = vals.shape[1:]
    q = int(np.prod(tail)) if tail else 1
    flat = (idx[:, None] * q + np.arange(q)[None, :]).ravel()
    out = np.bincount(flat, weights=vals.reshape(len(idx), q).ravel(), minlength=n * q)
    return np.asarray(out.reshape((n, *tail)), dtype=np.float64)


def _bmv(mat: FloatArray, x: FloatArray) -> FloatArray:
    """Batched ``mat[k] @ x[k]`` for (n, 3, 3) ``mat`` and (n, 3) or (n, 3, r) ``x``."""
    if x.ndim == 2:
        return np.asarray(np.einsum("kij,kj->ki", mat, x), dtype=np.float64)
    return np.asarray(np.einsum("kij,kjr->kir", mat, x), dtype=np.float64)


@dataclass(frozen=True)
class _PosePrior:
    """The reported poses as a prior. Per sample ``s``: the white part ``delta_s - el_s u_s ~
    N(0, W_s)`` (``winfo`` = ``W_s^-1``, (S, 6, 6)), where ``u_s`` (3,) is the drift and
    ``el_s`` (S, 6, 3) maps it into the pose correction (rows x, y, yaw): for the Gauss-Markov
    model ``u`` is in units of its stationary sigma, ``el_s`` a square root of the drift
    covariance; for the random walk ``u`` is the drift itself (m, m, deg), ``el_s`` the
    identity in those rows. The drift chain, in time order (``order``; ``rank`` is each
    sample's place in it): ``u_k = A_k u_(k-1) + q_k``, ``q_k ~ N(0, V_k)``, with ``amat``
    (S, 3, 3) the ``A_k`` (``A_0 = 0``) and ``bmat`` (S, 3, 3) whitening matrices, ``B_k^T B_k
    = V_k^-1``, both in time order. ``drift`` False: no drift unknowns (no sample times), the
    whole ``pose_cov`` white. ``wchol_t`` (S, 6, 6): ``L^T`` with ``L L^T = winfo``, to whiten
    the white residuals. ``model``: ``"gauss_markov"`` or ``"random_walk"``."""

    winfo: FloatArray
    wchol_t: FloatArray
    el: FloatArray
    drift: bool
    order: IntArray
    rank: IntArray
    amat: FloatArray
    bmat: FloatArray
    model: str = "gauss_markov"

    def innovations(self, x: FloatArray) -> FloatArray:
        """Whitened chain innovations ``B_k (x_k - A_k x_(k-1))`` in time order, for ``x``
        (S, 3) or (S, 3, r) in sample order."""
        xt = x[self.order]
        q = xt.copy()
        q[1:] -= _bmv(self.amat[1:], xt[:-1])
        return _bmv(self.bmat, q)

    def chain(self, u: FloatArray) -> FloatArray:
        """``Lambda u`` (S, 3) in sample order, ``Lambda`` the chain's precision."""
        q = _bmv(np.swapaxes(self.bmat, 1, 2), self.innovations(u))
        out = q.copy()
        out[:-1] -= _bmv(np.swapaxes(self.amat[1:], 1, 2), q[1:])
        res = np.empty_like(out)
        res[self.order] = out
        return res

    def chain_blocks(self) -> tuple[FloatArray, FloatArray]:
        """``Lambda``'s diagonal blocks (S, 3, 3) in sample order and its sub-diagonal blocks
        (S, 3, 3) in time order (``[k] = Lambda[k, k - 1]``, 0 at 0)."""
        prec = np.swapaxes(self.bmat, 1, 2) @ self.bmat
        diag_t = prec.copy()
        diag_t[:-1] += np.swapaxes(self.amat[1:], 1, 2) @ prec[1:] @ self.amat[1:]
        low = -(prec @ self.amat)
        low[0] = 0.0
        diag = np.empty_like(diag_t)
        diag[self.order] = diag_t
        return diag, np.asarray(low, dtype=np.float64)


def pose_covariance_grows(pose_cov6: FloatArray, ts: FloatArray) -> bool:
    """Whether the reported pose covariance grows over the survey as dead reckoning's does
    (odometry with no external reference): the yaw variance, or the x, y one, in time order
    never shrinks (at most 2 % of the steps, rounding) and ends at least 4 times where it
    started. (The yaw's is the telling one: the position's may shrink for a step where the
    heading error's effect reverses, on a lane driven back.)"""
    pcov = np.asarray(pose_cov6, dtype=np.float64).reshape(-1, 6, 6)
    if len(pcov) < 3:
        return False
    order = np.argsort(np.asarray(ts, dtype=np.float64)[: len(pcov)], kind="stable")
    for var in (pcov[order, 3, 3], pcov[order, 0, 0] + pcov[order, 1, 1]):
        shrinks = np.diff(var) < -1e-6 * np.maximum(var[1:], 1e-300) - 1e-18
        if var[-1] >= 4.0 * max(float(var[0]), 1e-12) and np.mean(shrinks) <= 0.02:
            return True
    return False


def _psd(c: FloatArray) -> FloatArray:
    """The positive semi-definite part of symmetric (n, 3, 3) matrices."""
    vals, vecs = np.linalg.eigh(0.5 * (c + np.swapaxes(c, 1, 2)))
    return np.asarray(
        (vecs * np.clip(vals, 0.0, None)[:, None, :]) @ np.swapaxes(vecs, 1, 2), dtype=np.float64
    )


def _pose_prior(
    pcov: FloatArray,
    ts: FloatArray | None,
    tau: float,
    jitter_share: float,
    extra: FloatArray | None = None,
    model: str = "gauss_markov",
    xy: FloatArray | None = None,
) -> _PosePrior:
    """Each sample's ``pose_cov6`` (S, 6, 6) as the drift (its x, y, yaw covariance given the
    others) and a white rest (z, pitch, roll); without times the whole of ``pose_cov6`` is
    white. ``extra`` (S, 6, 6): more white covariance on top (the synchronisation error while
    moving).

    ``model`` ``"gauss_markov"``: the drift is stationary, correlated over time as ``exp(-|dt|
    / tau)``, with a white jitter on top, ``jitter_share`` of its covariance.
    ``"random_walk"`` (dead reckoning): the drift starts with the first sample's covariance and
    is carried from sample to sample as odometry carries its error, ``d_k = F_k d_(k-1) +
    q_k``: ``F_k`` turns a heading error into a position error along the step the robot made
    (``xy`` (S, 2), the reported positions; none given: no coupling), ``q_k`` what the reported
    covariance gains beyond that, ``P_k - F_k P_(k-1) F_k^T`` (its positive part; where the
    reported covariance does not grow over the survey, :func:`pose_covariance_grows`, ``2 dt /
    tau`` of it, the Gauss-Markov drift's short-term rate without its pull back); the first
    sample's covariance is also the white per-frame part on top (the odometry's error before
    it moved)."""
    n_s = len(pcov)
    # added to the white part: a floor (a pose_cov may be singular) and the extra
    more = np.eye(6)[None] * 1e-12 + (0.0 if extra is None else extra)
    order = np.arange(n_s, dtype=np.int64)
    eye3 = np.eye(3)
    if ts is None or n_s == 0:
        winfo = np.asarray(np.linalg.inv(pcov + more), dtype=np.float64)
        winfo = 0.5 * (winfo + np.swapaxes(winfo, 1, 2))
        wchol_t = np.swapaxes(np.linalg.cholesky(winfo), 1, 2)
        z3 = np.zeros((n_s, 3, 3))
        return _PosePrior(winfo, wchol_t, np.zeros((n_s, 6, 3)), False, order, order, z3, z3)
    if model not in ("gauss_markov", "random_walk"):
        raise ValueError(f"pose model must be 'gauss_markov' or 'random_walk', got {model!r}")
    cols, rest = [0, 1, 3], [2, 4, 5]
    c3 = pcov[:, cols][:, :, cols]
    x = pcov[:, cols][:, :, rest]
    # the x, y, yaw covariance given z, pitch, roll is the drift's; the white rest W = C - el
    # el^T (z, pitch, roll) plus the jitter on top stays positive definite for any share > 0
    cond = c3 - x @ np.linalg.pinv(pcov[:, rest][:, :, rest]) @ np.swapaxes(x, 1, 2)
    cond = 0.5 * (cond + np.swapaxes(cond, 1, 2))
    vals, vecs = np.linalg.eigh(cond)
    el = np.zeros((n_s, 6, 3))
    el[:, cols, :] = vecs * np.sqrt(np.clip(vals, 0.0, None))[:, None, :]
    t = np.asarray(ts, dtype=np.float64)[:n_s]
    order = np.argsort(t, kind="stable").astype(np.int64)
    rank = np.empty(n_s, dtype=np.int64)
    rank[order] = np.arange(n_s)
    dt = np.maximum(np.diff(t[order]), 0.0)
    if model == "gauss_markov":
        more = more + jitter_share * (el @ np.swapaxes(el, 1, 2))
        white = pcov - el @ np.swapaxes(el, 1, 2) + more
        a = np.zeros(n_s)
        a[1:] = np.exp(-dt / max(tau, 1e-9))
        v = np.maximum(1.0 - a**2, 1e-6)
        v[0] = 1.0
        amat = a[:, None, None] * eye3[None]
        bmat = eye3[None] / np.sqrt(v)[:, None, None]
    else:
        ct = _psd(cond[order])  # the accumulated drift covariance, time order
        first = np.zeros((6, 6))
        first[np.ix_(cols, cols)] = ct[0]
        white = pcov - el @ np.swapaxes(el, 1, 2) + first[None] + more
        el = np.zeros((n_s, 6, 3))
        el[:, cols, :] = eye3[None]
        amat = np.broadcast_to(eye3, (n_s, 3, 3)).copy()
        amat[0] = 0.0
        if xy is not None:
            step = np.diff(np.asarray(xy, dtype=np.float64).reshape(-1, 2)[order], axis=0)
            amat[1:, 0, 2] = -step[:, 1] * DEG  # yaw in degrees
            amat[1:, 1, 2] = step[:, 0] * DEG
        if pose_covariance_grows(pcov, t):
            f = amat[1:]
            gain = _psd(ct[1:] - f @ ct[:-1] @ np.swapaxes(f, 1, 2))
        else:
            gain = (2.0 * dt / max(tau, 1e-9))[:, None, None] * ct[1:]
        # a floor per axis (m^2, m^2, deg^2), relative: a step without any growth is not rigid
        floor = 1e-6 * np.einsum("kii->ki", ct)[:, :, None] * eye3[None] + 1e-14 * eye3[None]
        var = np.concatenate([ct[:1], gain]) + floor
        bmat = np.linalg.inv(np.linalg.cholesky(var))
    winfo = np.asarray(np.linalg.inv(white), dtype=np.float64)
    winfo = 0.5 * (winfo + np.swapaxes(winfo, 1, 2))
    return _PosePrior(
        winfo,
        np.swapaxes(np.linalg.cholesky(winfo), 1, 2),
        el,
        True,
        order,
        rank,
        np.asarray(amat, dtype=np.float64),
        np.asarray(bmat, dtype=np.float64),
        model,
    )


@dataclass(frozen=True)
class _Normal:
    """The normal equations at one state: lamps (``hll`` (K, 3, 3), ``gl`` (K, 3)), pose
    corrections (``haa`` (S, 6, 6), ``ga`` (S, 6)), drift (``hac`` (S, 6, 3) its coupling to the
    corrections, ``hcc`` (S, 3, 3) its own sample blocks, the chain's diagonal included, ``gc``
    (S, 3)),
    ``b`` (M, 6, 3) the lamp-pose blocks of each detection and the pixel residuals ``res``."""

    hll: FloatArray
    gl: FloatArray
    haa: FloatArray
    ga: FloatArray
    hac: FloatArray
    hcc: FloatArray
    gc: FloatArray
    b: FloatArray
    res: FloatArray


@dataclass(frozen=True)
class _Reduced:
    """The system reduced to the lamps: ``schur`` (3K, 3K) and ``rhs`` (3K,); with what it
    takes to go back: ``haa_inv`` (S, 6, 6), ``a`` (M, 6, 3) = ``haa_inv[s] b``, ``k_ac`` =
    ``haa_inv hac`` and, for the drift, its chain ``T`` (``chain``), its coupling to the lamps
    ``cpl`` (S, 3, 3K) and its gradient ``g_c`` (S, 3) once the corrections are eliminated, all
    three in time order."""

    schur: FloatArray
    rhs: FloatArray
    haa_inv: FloatArray
    a: FloatArray
    k_ac: FloatArray
    chain: BlockTridiagonal | None
    cpl: FloatArray
    g_c: FloatArray


def adjust_bundle(
    initial: FloatArray,
    lamp_index: IntArray,
    sample_index: IntArray,
    centres: FloatArray,
    angles_deg: FloatArray,
    xn: FloatArray,
    fxy: tuple[float, float],
    *,
    pose_cov6: FloatArray,
    z_prior: FloatArray | None = None,
    pixel_sigma: float = 1.0,
    estimate_pixel_sigma: bool = True,
    gate: float = 4.0,
    huber: float = 2.0,
    max_iterations: int = 20,
    sample_ts: FloatArray | None = None,
    correlation_s: float = 10.0,
    jitter_share: float = 0.1,
    velocity: FloatArray | None = None,
    sync_s: float = 0.0,
    pose_model: str = "gauss_markov",
) -> BundleResult:
    """Lamps (K, 3), pose corrections and the pose drift from M detections.

    Detection m sees lamp ``lamp_index[m]`` at normalised undistorted ``xn[m]`` from sample
    ``sample_index[m]`` (0 .. S-1), whose reported camera centre is ``centres[m]`` (M, 3) and
    angles ``angles_deg[m]`` (yaw, pitch, roll). ``pose_cov6`` (S, 6, 6): covariance of the
    reported (x, y, z, yaw, pitch, roll) in m and deg. ``z_prior`` (K, 2): mean and sigma of each
    lamp's height (sigma ``inf``: free; a tiny sigma: fixed). ``pixel_sigma``: the pixel noise,
    re-estimated when ``estimate_pixel_sigma`` from the gated pixel residuals over their
    redundancy (left as given when that is below ``MIN_REDUNDANCY``: one lamp per frame, whose
    pixels the frame's pose absorbs). ``sample_ts`` (S,): the samples' times; given, the x, y,
    yaw part of ``pose_cov6`` is a drift correlated as ``exp(-|dt| / correlation_s)``, with a
    white per-frame jitter of ``jitter_share`` of it on top; without them every sample's error
    is its own (``pose_cov6``, white).
    ``velocity`` (S, 2) m/s and ``sync_s``: a pose/image synchronisation error of ``sync_s``
    (1-sigma, s) adds a white error along the velocity, ``sync_s * velocity``, to the pose.
    ``pose_model``: ``"gauss_markov"`` (the drift above) or ``"random_walk"`` (dead-reckoned
    poses: the reported covariance is the accumulated error and its growth between samples the
    walk's step; :func:`_pose_prior`).
    """
    if not 0.0 < jitter_share <= 1.0:
        raise ValueError(f"jitter_share must be in (0, 1], got {jitter_share!r}")
    lamps = np.array(initial, dtype=np.float64).reshape(-1, 3)
    k_lamps = len(lamps)
    j = np.asarray(lamp_index, dtype=np.int64)
    s = np.asarray(sample_index, dtype=np.int64)
    order = np.argsort(s, kind="stable")
    j, s = j[order], s[order]
    prob = _Problem(
        j,
        s,
        np.asarray(centres, dtype=np.float64)[order],
        np.asarray(angles_deg, dtype=np.float64)[order],
        np.asarray(xn, dtype=np.float64)[order],
        np.array(fxy, dtype=np.float64),
    )
    m = len(j)
    n_s = int(s.max()) + 1 if m else 0
    pcov = np.asarray(pose_cov6, dtype=np.float64).reshape(-1, 6, 6)[:n_s]
    ts = None if sample_ts is None else np.asarray(sample_ts, dtype=np.float64)[:n_s]
    sync = np.zeros((n_s, 6, 6))
    if velocity is not None and sync_s > 0.0:
        vel = np.asarray(velocity, dtype=np.float64).reshape(-1, 2)[:n_s]
        sync[:, :2, :2] = sync_s**2 * vel[:, :, None] * vel[:, None, :]
    sample_xy = np.zeros((n_s, 2))
    sample_xy[s] = prob.centres[:, :2]
    prior = _pose_prior(pcov, ts, correlation_s, jitter_share, sync, pose_model, sample_xy)
    winfo, el = prior.winfo, prior.el
    el_t = np.swapaxes(el, 1, 2)
    lam_diag, lam_low = prior.chain_blocks()
    eye3 = np.eye(3)
    zp = (
        np.column_stack([lamps[:, 2], np.full(k_lamps, np.inf)])
        if z_prior is None
        else np.asarray(z_prior, dtype=np.float64).reshape(-1, 2)
    )
    z_info = np.where(np.isfinite(zp[:, 1]), 1.0 / np.maximum(zp[:, 1], 1e-9) ** 2, 0.0)
    z_mean = np.where(np.isfinite(zp[:, 1]), zp[:, 0], 0.0)
    delta = np.zeros((n_s, 6))
    u = np.zeros((n_s, 3))
    sigma = float(pixel_sigma)
    inl = np.ones(m, dtype=np.bool_)
    ia, ib = _pairs_in_samples(s)
    nk = 3 * k_lamps
    sk = s * k_lamps + j  # (sample, lamp) cell of each detection

    def white(dl: FloatArray, uu: FloatArray) -> FloatArray:
        return np.asarray(dl - (el @ uu[:, :, None])[:, :, 0], dtype=np.float64)

    def cost(lp: FloatArray, dl: FloatArray, uu: FloatArray, w: FloatArray) -> float:
        res, pc = prob.residuals(lp, dl)
        e = white(dl, uu)
        c = float(np.sum(w * np.sum(res**2, axis=1)))
        c += float(np.einsum("si,sij,sj->", e, winfo, e))
        if prior.drift:
            c += float(np.sum(prior.innovations(uu) ** 2))
        c += float(np.sum(z_info * (lp[:, 2] - z_mean) ** 2))
        return c + 1e6 * float(np.sum(pc[:, 2] <= 1e-6))

    def weights(res: FloatArray) -> FloatArray:
        e = np.linalg.norm(res, axis=1) / sigma
        hub = np.where(e <= huber, 1.0, huber / np.maximum(e, 1e-12))
        return np.asarray(inl * hub / sigma**2, dtype=np.float64)

    def normal(w: FloatArray) -> _Normal:
        res, _ = prob.residuals(lamps, delta)
        jl, jp = prob.jacobians(lamps, delta)
        wjl_t = np.swapaxes(jl * w[:, None, None], 1, 2)
        wjp_t = np.swapaxes(jp * w[:, None, None], 1, 2)
        hll = _sum_by(j, wjl_t @ jl, k_lamps)
        hll[:, 2, 2] += z_info
        gl = _sum_by(j, (wjl_t @ res[:, :, None])[:, :, 0], k_lamps)
        gl[:, 2] += z_info * (lamps[:, 2] - z_mean)
        we = (winfo @ white(delta, u)[:, :, None])[:, :, 0]
        haa = winfo + _sum_by(s, wjp_t @ jp, n_s)
        ga = we + _sum_by(s, (wjp_t @ res[:, :, None])[:, :, 0], n_s)
        hac = -(winfo @ el)
        hcc = el_t @ winfo @ el + lam_diag
        gc = -(el_t @ we[:, :, None])[:, :, 0]
        if prior.drift:
            gc += prior.chain(u)
        f64 = np.float64
        return _Normal(
            np.asarray(hll, f64),
            np.asarray(gl, f64),
            np.asarray(haa, f64),
            np.asarray(ga, f64),
            np.asarray(hac, f64),
            np.asarray(hcc, f64),
            np.asarray(gc, f64),
            np.asarray(wjp_t @ jl, f64),
            res,
        )

    def reduce(nm: _Normal, lam: float) -> _Reduced:
        hll_d = nm.hll + lam * np.einsum("kii->ki", nm.hll)[:, :, None] * eye3[None]
        haa_d = nm.haa + lam * np.einsum("sii->si", nm.haa)[:, :, None] * np.eye(6)[None]
        haa_inv = np.linalg.inv(haa_d)
        a = haa_inv[s] @ nm.b  # (M, 6, 3)
        blocks = np.swapaxes(nm.b[ia], 1, 2) @ a[ib]  # (P, 3, 3)
        rows = 3 * j[ia][:, None, None] + np.arange(3)[None, :, None]
        cols = 3 * j[ib][:, None, None] + np.arange(3)[None, None, :]
        flat = np.broadcast_to(rows * nk + cols, blocks.shape).ravel()
        pairs = np.bincount(flat, weights=blocks.ravel(), minlength=nk * nk)
        schur = -np.asarray(pairs, dtype=np.float64).reshape(nk, nk)
        for k in range(k_lamps):
            schur[3 * k : 3 * k + 3, 3 * k : 3 * k + 3] += hll_d[k]
        hinv_g = (haa_inv @ nm.ga[:, :, None])[:, :, 0]
        rhs = -nm.gl.reshape(-1).copy()
        rhs += _sum_by(j, (hinv_g[s][:, None, :] @ nm.b)[:, 0, :], k_lamps).reshape(-1)
        k_ac = haa_inv @ nm.hac
        cpl = g_c = np.zeros((0, 3))
        chain = None
        if prior.drift:
            hcc_d = nm.hcc + lam * np.einsum("sii->si", nm.hcc)[:, :, None] * eye3[None]
            hca = np.swapaxes(nm.hac, 1, 2)
            tdiag = hcc_d - hca @ k_ac
            # the drift's coupling to the lamps once the corrections are eliminated
            cells = _sum_by(sk, -(hca[s] @ a), n_s * k_lamps).reshape(n_s, k_lamps, 3, 3)
            cpl = np.swapaxes(cells, 1, 2).reshape(n_s, 3, nk)[prior.order]
            g_c = (nm.gc - (hca @ hinv_g[:, :, None])[:, :, 0])[prior.order]
            chain = BlockTridiagonal(tdiag[prior.order], lam_low)
            # eliminating the drift: C^T T^-1 C off the lamps, C^T T^-1 g onto their rhs
            quad = chain.quadratic(np.concatenate([cpl, g_c[:, :, None]], axis=2))
            schur -= quad[:nk, :nk]
            rhs += quad[:nk, nk]
        f64 = np.float64
        return _Reduced(
            np.asarray(schur, f64),
            np.asarray(rhs, f64),
            np.asarray(haa_inv, f64),
            np.asarray(a, f64),
            np.asarray(k_ac, f64),
            chain,
            np.asarray(cpl, f64),
            np.asarray(g_c, f64),
        )

    def step(nm: _Normal, rd: _Reduced) -> tuple[FloatArray, FloatArray, FloatArray]:
        try:
            dl = np.linalg.solve(rd.schur + 1e-12 * np.eye(nk), rd.rhs)
        except np.linalg.LinAlgError:
            dl = np.linalg.lstsq(rd.schur, rd.rhs, rcond=None)[0]
        dlk = dl.reshape(k_lamps, 3)
        t = -nm.ga.copy()
        t -= _sum_by(s, (nm.b @ dlk[j][:, :, None])[:, :, 0], n_s)
        du = np.zeros((n_s, 3))
        if prior.drift and rd.chain is not None:
            du[prior.order] = -rd.chain.solve(rd.g_c + rd.cpl @ dl)
            t -= (nm.hac @ du[:, :, None])[:, :, 0]
        ds = (rd.haa_inv @ t[:, :, None])[:, :, 0]
        f64 = np.float64
        return np.asarray(dlk, f64), np.asarray(ds, f64), np.asarray(du, f64)

    def posterior(w: FloatArray) -> _Posterior:
        nm = normal(w)
        return _posterior(nm, reduce(nm, 0.0), prior, delta, u, lamps, z_info, z_mean, w, inl, j, s)

    lam = LM_START
    it = 0
    converged = False
    sigma_from_data = False
    settled = False
    res, _ = prob.residuals(lamps, delta)
    w = weights(res)
    stage_done = 0
    for step_no in range(1, max_iterations + 1):
        it = step_no
        nm = normal(w)
        c0 = cost(lamps, delta, u, w)
        step_ok = False
        rel = math.inf
        for _ in range(8):
            rd = reduce(nm, lam)
            dl, ds, du = step(nm, rd)
            new_l, new_d, new_u = lamps + dl, delta + ds, u + du
            if cost(new_l, new_d, new_u, w) <= c0:
                lamps, delta, u = new_l, new_d, new_u
                lam = max(lam / LM_FACTOR, LM_MIN)
                step_ok = True
                # the step in units of each lamp coordinate's (conditional) sigma
                rel = float(np.max(np.abs(dl.reshape(-1)) * np.sqrt(np.abs(np.diag(rd.schur)))))
                break
            lam *= LM_FACTOR
        # near the solution at this noise model: the lamps move by less than 10 % of their
        # (conditional) sigma; once the noise model is settled, converged below 1 %
        small = (not step_ok) or rel < (0.01 if settled else 0.1)
        if small and settled:
            converged = True
            break
        res, _ = prob.residuals(lamps, delta)
        w = weights(res)
        if small:
            # re-estimate the noise and the outliers; stop when nothing changes any more
            changed = False
            if estimate_pixel_sigma and stage_done < 4:
                post = posterior(w)
                if post.r_pix >= MIN_REDUNDANCY:
                    # Helmert / Foerstner variance component: the pixels' chi-square over their
                    # own redundancy (the poses and the lamps take the rest)
                    new_sigma = max(0.02, sigma * math.sqrt(post.omega_pix / post.r_pix))
                    changed = abs(new_sigma - sigma) > 0.02 * sigma
                    sigma = new_sigma
                    sigma_from_data = True
            e = np.linalg.norm(res, axis=1) / sigma
            new_inl = e <= gate * math.sqrt(2.0)
            changed |= bool(np.any(new_inl != inl))
            inl = new_inl
            stage_done += 1
            w = weights(res)
            if not changed or stage_done > 5:
                settled = True
                if not step_ok or rel < 0.01:
                    converged = True
                    break

    post = posterior(w)
    n_res = 2 * int(inl.sum())
    chi2 = post.omega_pix + post.omega_white + post.omega_drift + post.omega_z
    dof = max(1, n_res + int(np.count_nonzero(z_info)) - 3 * k_lamps)
    chi2_dof = chi2 / dof
    # each variance component scaled by its own misfit, never below its model: the pixels'
    # when the data did not already set their sigma, the reported poses' always (a SLAM that
    # claims 2 cm but is off by 5 shows in the pose corrections and the drift the lamps demand),
    # the jitter and the drift each by its own, or by both together where one alone has too
    # little redundancy to tell
    f_pix = 1.0
    if not sigma_from_data and post.r_pix >= MIN_REDUNDANCY:
        f_pix = max(1.0, post.omega_pix / post.r_pix)
    r_prior = post.r_white + post.r_drift
    both = _factor(post.omega_white + post.omega_drift, r_prior, 1.0)
    f_white = _factor(post.omega_white, post.r_white, both)
    f_drift = _factor(post.omega_drift, post.r_drift, both) if prior.drift else 1.0
    if np.all(np.isfinite(post.s_inv)):
        lamp_blocks = _diag_blocks(post.s_inv)
        zc = post.s_inv[:, 2::3] * np.sqrt(z_info)[None, :]
        z_part = _diag_blocks(zc @ zc.T)
        pix_part = lamp_blocks - post.white_part - post.drift_part - z_part
        covs = f_pix * pix_part + f_white * post.white_part + f_drift * post.drift_part + z_part
    else:
        covs = np.full((k_lamps, 3, 3), np.nan)
    rms = float(np.sqrt(np.mean(np.sum(post.res[inl] ** 2, axis=1)))) if inl.any() else math.nan
    inv_order = np.empty(m, dtype=np.int64)
    inv_order[order] = np.arange(m)
    drift = (el @ u[:, :, None])[:, :, 0][:, [0, 1, 3]]
    return BundleResult(
        lamps,
        np.asarray(0.5 * (covs + covs.transpose(0, 2, 1)), dtype=np.float64),
        delta,
        np.asarray(inl[inv_order], dtype=np.bool_),
        sigma,
        rms,
        chi2_dof,
        it,
        converged,
        sigma_from_data,
        post.r_pix,
        r_prior,
        f_pix,
        max(f_white, f_drift),
        np.asarray(drift, dtype=np.float64),
        post.r_drift if prior.drift else math.nan,
        f_drift,
    )


def _factor(omega: float, r: float, otherwise: float) -> float:
    """A variance factor (>= 1) from a chi-square ``omega`` over its redundancy ``r``, or
    ``otherwise`` where ``r`` is too small to tell (below ``MIN_FACTOR_REDUNDANCY``)."""
    return max(1.0, omega / r) if r >= MIN_FACTOR_REDUNDANCY else otherwise


@dataclass(frozen=True)
class _Posterior:
    """The lamps' covariance and the variance components at a solution.

    ``s_inv`` (3K, 3K): the lamps' block of ``N^-1``; ``white_part`` / ``drift_part`` (K, 3, 3):
    the shares of its diagonal blocks that come from the white pose priors and from the drift
    chain (``N^-1 N_group N^-1``); ``r_*``: redundancy (number of
    observations minus the parameters they determine, ``n - tr(N^-1 N_group)``) of the pixels,
    the white pose priors, the drift chain and the height priors; ``omega_*``: their
    chi-square; ``res``: the pixel residuals.
    """

    s_inv: FloatArray
    white_part: FloatArray
    drift_part: FloatArray
    r_pix: float
    r_white: float
    r_drift: float
    r_z: float
    omega_pix: float
    omega_white: float
    omega_drift: float
    omega_z: float
    res: FloatArray


def _posterior(
    nm: _Normal,
    rd: _Reduced,
    prior: _PosePrior,
    delta: FloatArray,
    u: FloatArray,
    lamps: FloatArray,
    z_info: FloatArray,
    z_mean: FloatArray,
    w: FloatArray,
    inl: BoolArray,
    j: IntArray,
    s: IntArray,
) -> _Posterior:
    """Covariance, redundancies and chi-squares (see :class:`_Posterior`) from the system
    reduced at ``lambda = 0``.

    With ``P`` the pose part of ``N`` (corrections and drift) and ``C`` its coupling to the
    lamps, the pose rows of ``N^-1``'s lamp columns are ``G = -H S^-1`` with ``H = P^-1 C`` (S
    the reduced system) and its pose block is ``P^-1 + H S^-1 H^T``. So the pose prior's share
    of the lamps' covariance is ``G^T N_prior G = S^-1 (H^T N_prior H) S^-1`` and
    ``tr(N^-1 N_prior) = tr(P^-1 N_prior) + tr(S^-1 H^T N_prior H)``; ``P^-1`` is needed only on
    the blocks ``N_prior`` touches: each sample's own and the chain's neighbours, from the
    selected inverse of the drift chain. The pixels take what is left of the ``3 K + 6 S
    (+ 3 S)`` parameters.
    """
    k_lamps = len(lamps)
    nk = 3 * k_lamps
    n_s = len(nm.haa)
    nan = math.nan
    res = nm.res
    omega_pix = float(np.sum(w * np.sum(res**2, axis=1)))
    e = delta - (prior.el @ u[:, :, None])[:, :, 0]
    omega_white = float(np.einsum("si,sij,sj->", e, prior.winfo, e))
    omega_drift = float(np.sum(prior.innovations(u) ** 2)) if prior.drift else 0.0
    omega_z = float(np.sum(z_info * (lamps[:, 2] - z_mean) ** 2))
    try:
        s_inv = np.asarray(np.linalg.inv(rd.schur), dtype=np.float64)
    except np.linalg.LinAlgError:
        s_inv = np.full((nk, nk), nan)
    if not np.all(np.isfinite(s_inv)):
        z3 = np.full((k_lamps, 3, 3), nan)
        return _Posterior(
            s_inv, z3, z3, nan, nan, nan, nan, omega_pix, omega_white, omega_drift, omega_z, res
        )
    el = prior.el
    # H = P^-1 C: the drift's rows (S, 3, 3K) T^-1 C_u and the corrections' haa^-1 C - k_ac H_u;
    # the whitened rows of the white priors' residual (delta - el u) and of the chain's
    a_cells = _sum_by(s * k_lamps + j, rd.a, n_s * k_lamps).reshape(n_s, k_lamps, 6, 3)
    h_e = np.swapaxes(a_cells, 1, 2).reshape(n_s, 6, nk)
    h_u = np.zeros((n_s, 3, nk))
    if prior.drift and rd.chain is not None:
        h_u[prior.order] = rd.chain.solve(rd.cpl)
        h_e -= (rd.k_ac + el) @ h_u
    v = (prior.wchol_t @ h_e).reshape(-1, nk)
    m_white = v.T @ v
    m_drift = np.zeros((nk, nk))
    if prior.drift:
        q = prior.innovations(h_u).reshape(-1, nk)
        m_drift = q.T @ q
    # G^T N_g G = S^-1 (H^T N_g H) S^-1; tr(G^T N_g G S) = tr(S^-1 H^T N_g H)
    white_part = _diag_blocks(s_inv @ m_white @ s_inv)
    drift_part = _diag_blocks(s_inv @ m_drift @ s_inv)
    tr_white = float(np.sum(m_white * s_inv))
    tr_drift = float(np.sum(m_drift * s_inv))
    n_pose = 6 * n_s
    sd = np.zeros((n_s, 3, 3))
    if prior.drift and rd.chain is not None:
        sd_t, sl_t = rd.chain.inverse_blocks()
        lam_diag, lam_low = prior.chain_blocks()
        sd = sd_t[prior.rank]
        # tr(Lambda_kk S_kk) + 2 tr(Lambda_k,k-1 S_k-1,k), the blocks symmetric / transposed
        tr_drift += float(np.sum(lam_diag * sd))
        tr_drift += 2.0 * float(np.sum(lam_low * sl_t))
        n_pose += 3 * n_s
    # P^-1's blocks of (delta - el u) per sample: haa^-1 + (k_ac + el) T^-1_ss (k_ac + el)^T
    ke = rd.k_ac + el
    cov_e = rd.haa_inv + ke @ sd @ np.swapaxes(ke, 1, 2)
    tr_white += float(np.einsum("sij,sji->", prior.winfo, cov_e))
    tr_z = float(np.sum(z_info * np.diag(s_inv)[2::3]))
    tr_pix = nk + n_pose - tr_white - tr_drift - tr_z
    n_pix = 2 * int(inl.sum())
    return _Posterior(
        s_inv,
        white_part,
        drift_part,
        n_pix - tr_pix,
        6 * n_s - tr_white,
        3 * n_s - tr_drift if prior.drift else 0.0,
        int(np.count_nonzero(z_info)) - tr_z,
        omega_pix,
        omega_white,
        omega_drift,
        omega_z,
        res,
    )


def _diag_blocks(full: FloatArray) -> FloatArray:
    """The (K, 3, 3) diagonal blocks of a (3K, 3K) matrix."""
    k = full.shape[0] // 3
    f4 = full.reshape(k, 3, k, 3)
    idx = np.arange(k)
    return np.asarray(f4[idx, :, idx, :], dtype=np.float64)
