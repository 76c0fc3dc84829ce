"""The survey bundle: its per-lamp covariance and redundancies against the dense generalised
least squares (the pose drift correlated over time), a known drift recovered, its noise
estimates (pixel sigma from the pixels' redundancy, the pose factor), and against the errors of
simulated surveys over many seeds."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from app.positioning.calibration.bundle import (
    BundleResult,
    adjust_bundle,
    pose_covariance_grows,
    rotations_wc,
)
from app.positioning.calibration.survey import CalibrationConfig, calibrate_survey
from app.positioning.synth import survey as ss

CAM = ss.rpi_camera()
FXY = (CAM.fx, CAM.fy)


def _project(lamps: np.ndarray, poses: np.ndarray, j: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Normalised image points (M, 2) of lamps[j] from poses[s] = (x, y, z, yaw, pitch, roll)."""
    rots = rotations_wc(poses[s, 3], poses[s, 4], poses[s, 5])
    pc = np.einsum("mji,mj->mi", rots, lamps[j] - poses[s, :3])
    return pc[:, :2] / pc[:, 2:3]


def _small_problem() -> dict[str, np.ndarray]:
    """Two lamps, 12 samples along a line 1 s apart, every sample sees both (exact pixels)."""
    lamps = np.array([[0.0, 0.0, 2.0], [0.5, 0.2, 2.3]])
    n_s = 12
    poses = np.zeros((n_s, 6))
    poses[:, 0] = np.linspace(-0.6, 1.0, n_s)
    poses[:, 1] = 0.1 * np.sin(np.arange(n_s))
    poses[:, 2] = 0.2
    poses[:, 3] = np.linspace(0.0, 40.0, n_s)
    s = np.repeat(np.arange(n_s), 2)
    j = np.tile(np.arange(2), n_s)
    cov6 = np.diag([0.02**2, 0.015**2, 0.004**2, 0.8**2, 0.2**2, 0.2**2])
    return {
        "lamps": lamps,
        "poses": poses,
        "s": s,
        "j": j,
        "xn": _project(lamps, poses, j, s),
        "cov6": np.repeat(cov6[None], n_s, axis=0),
        "ts": np.arange(n_s, dtype=np.float64),
    }


def _pose_jacobian(p: dict[str, np.ndarray]) -> np.ndarray:
    """d(pixels)/d(lamps, six pose corrections per sample), numerically, (2 M, 3 K + 6 S)."""
    lamps, poses, s, j = p["lamps"], p["poses"], p["s"], p["j"]
    k, n_s = len(lamps), len(poses)
    n = 3 * k + 6 * n_s

    def res(theta: np.ndarray) -> np.ndarray:
        lp = theta[: 3 * k].reshape(k, 3)
        dp = theta[3 * k :].reshape(n_s, 6)
        return ((_project(lp, poses + dp, j, s) - p["xn"]) * np.array(FXY)).ravel()

    theta0 = np.concatenate([lamps.ravel(), np.zeros(6 * n_s)])
    jac = np.zeros((2 * len(s), n))
    for c in range(n):
        h = 1e-6 if c < 3 * k or (c - 3 * k) % 6 < 3 else 1e-5
        up, dn = theta0.copy(), theta0.copy()
        up[c] += h
        dn[c] -= h
        jac[:, c] = (res(up) - res(dn)) / (2 * h)
    return jac


def _pose_error_covariance(
    p: dict[str, np.ndarray], tau: float, jitter: float, sync: np.ndarray | None = None
) -> np.ndarray:
    """The pose errors' covariance (6 S, 6 S), written out densely: in x, y, yaw ``cov6``
    correlated across samples as exp(-|dt| / tau), the rest white; on top, white, ``jitter``
    times the x, y, yaw part and ``sync`` (S, 2) a white error along it."""
    n_s = len(p["poses"])
    rho = np.exp(-np.abs(p["ts"][:, None] - p["ts"][None, :]) / tau)
    out = np.zeros((6 * n_s, 6 * n_s))
    xyyaw = np.ix_([0, 1, 3], [0, 1, 3])
    for a in range(n_s):
        for b in range(n_s):
            drift = np.zeros((6, 6))
            drift[xyyaw] = p["cov6"][a][xyyaw]
            blk = rho[a, b] * drift
            if a == b:
                blk += p["cov6"][a] - drift + jitter * drift
                if sync is not None:
                    blk[:2, :2] += np.outer(sync[a], sync[a])
            out[6 * a : 6 * a + 6, 6 * b : 6 * b + 6] = blk
    return out


def _solve_small(p: dict[str, np.ndarray], **kw: object) -> BundleResult:
    return adjust_bundle(
        p["lamps"],
        p["j"],
        p["s"],
        p["poses"][p["s"], :3],
        p["poses"][p["s"], 3:],
        p["xn"],
        FXY,
        pose_cov6=p["cov6"],
        pixel_sigma=0.7,
        estimate_pixel_sigma=False,
        **kw,  # type: ignore[arg-type]
    )


def test_covariance_and_redundancies_are_the_dense_generalised_least_squares() -> None:
    """The drift chain is the correlated pose prior exactly: on a problem small enough to write
    the pose errors' whole covariance (drift correlated over time, white jitter, a
    synchronisation error along the velocity) and invert it, the lamps' covariance is the
    inverse of the dense normal matrix and the redundancies of the pixels and of the pose prior
    are its traces."""
    p = _small_problem()
    tau, white = 5.0, 0.1
    vel = np.gradient(p["poses"][:, :2], p["ts"], axis=0)  # about 0.15 m/s
    res = _solve_small(
        p, sample_ts=p["ts"], correlation_s=tau, jitter_share=white, velocity=vel, sync_s=0.03
    )
    assert res.converged
    assert_allclose(res.lamps, p["lamps"], atol=1e-9)
    k = len(p["lamps"])
    jac = _pose_jacobian(p)
    n_pix = jac.T @ jac / 0.7**2
    n_prior = np.zeros_like(n_pix)
    n_prior[3 * k :, 3 * k :] = np.linalg.inv(_pose_error_covariance(p, tau, white, 0.03 * vel))
    ninv = np.linalg.inv(n_pix + n_prior)
    for kk in range(k):
        block = ninv[3 * kk : 3 * kk + 3, 3 * kk : 3 * kk + 3]
        assert_allclose(res.covs[kk], block, rtol=1e-5, atol=1e-6 * np.abs(block).max())
    assert res.r_pixels == pytest.approx(len(jac) - np.trace(ninv @ n_pix), abs=1e-5)
    assert res.r_poses == pytest.approx(6 * len(p["poses"]) - np.trace(ninv @ n_prior), abs=1e-5)
    assert res.drift.shape == (len(p["poses"]), 3)


def test_generalised_least_squares_beats_independent_pose_priors() -> None:
    """With the pose errors correlated in time, the drift chain's estimate is the best linear
    one: its covariance is below the true covariance (the sandwich) of the estimate that takes
    each sample's pose prior as independent, which is what the refinement does without sample
    times, and which then claims a smaller covariance than it has."""
    p = _small_problem()
    tau, white = 5.0, 0.1
    gls = _solve_small(p, sample_ts=p["ts"], correlation_s=tau, jitter_share=white)
    indep = _solve_small(p)
    k = len(p["lamps"])
    jac = _pose_jacobian(p)
    p_info = np.zeros((jac.shape[1], jac.shape[1]))
    for a in range(len(p["poses"])):
        sl = slice(3 * k + 6 * a, 3 * k + 6 * a + 6)
        p_info[sl, sl] = np.linalg.inv(p["cov6"][a])
    middle = jac.T @ jac / 0.7**2
    ninv = np.linalg.inv(middle + p_info)
    pb = p_info[3 * k :, 3 * k :]
    middle[3 * k :, 3 * k :] += pb @ _pose_error_covariance(p, tau, white) @ pb
    sandwich = (ninv @ middle @ ninv)[: 3 * k, : 3 * k]
    for kk in range(k):
        sl3 = slice(3 * kk, 3 * kk + 3)
        assert np.all(np.linalg.eigvalsh(sandwich[sl3, sl3] - gls.covs[kk]) > -1e-12)
        assert np.trace(gls.covs[kk]) < 0.95 * np.trace(sandwich[sl3, sl3])
        assert_allclose(indep.covs[kk], ninv[sl3, sl3], rtol=1e-5)
        assert np.trace(indep.covs[kk]) < np.trace(sandwich[sl3, sl3])
    assert not np.any(indep.drift)


def _ou_bed(seed: int) -> dict[str, np.ndarray]:
    """The bed's nine lamps and nine stops (8 frames each), exact poses plus a known drift
    (Ornstein-Uhlenbeck, 1.4 cm per axis, 1 deg yaw, 10 s) and 0.5 px pixel noise."""
    rng = np.random.default_rng(seed)
    lamps = np.array([lamp.position for lamp in ss.rpi_bed_lamps()])
    route = ss.stops_route(lamps[:, :2], frames_per_stop=8)
    n = len(route)
    true = np.zeros((n, 6))
    true[:, :2], true[:, 2], true[:, 3] = route.xy, 0.15, route.yaw_deg
    s, j = np.nonzero(np.linalg.norm(true[:, None, :2] - lamps[None, :, :2], axis=2) < 1.0)
    xn = _project(lamps, true, j, s) + rng.normal(0.0, 0.5 / FXY[0], (len(s), 2))
    sig = np.array([0.014, 0.014, 1.0])
    a = np.exp(-np.diff(route.t) / 10.0)
    drift = np.zeros((n, 3))
    drift[0] = rng.normal(0.0, 1.0, 3) * sig
    for k in range(1, n):
        step = rng.normal(0.0, 1.0, 3) * sig * math.sqrt(1.0 - a[k - 1] ** 2)
        drift[k] = a[k - 1] * drift[k - 1] + step
    reported = true.copy()
    reported[:, [0, 1, 3]] += drift
    cov6 = np.diag([0.014**2, 0.014**2, 0.003**2, 1.0, 0.1**2, 0.1**2])
    return {
        "lamps": lamps,
        "reported": reported,
        "s": s,
        "j": j,
        "xn": xn,
        "cov6": np.repeat(cov6[None], n, axis=0),
        "ts": route.t,
        "drift": drift,
    }


def test_a_known_drift_is_recovered_and_the_heights_with_it() -> None:
    """Eight bed surveys with a known pose drift, from a first guess 10 cm too low: the
    refinement follows the drift (what is left of it, past the map's own offset, is a small
    part of it) and the lamp heights come out within 2 cm in seven of the eight (the eighth's
    drift is the worst: 2.3 cm, within its 3 sigma); with independent pose priors (no sample
    times) the same surveys give clearly worse heights."""
    dz_gls, dz_ind, left, spread = [], [], [], []
    for seed in range(8):
        p = _ou_bed(seed)
        init = p["lamps"] + np.array([0.03, -0.02, -0.10])
        rep = p["reported"][p["s"]]
        args = (init, p["j"], p["s"], rep[:, :3], rep[:, 3:], p["xn"], FXY)
        kw = {"pose_cov6": p["cov6"], "pixel_sigma": 0.5, "estimate_pixel_sigma": False}
        gls = adjust_bundle(*args, sample_ts=p["ts"], **kw)  # type: ignore[arg-type]
        ind = adjust_bundle(*args, **kw)  # type: ignore[arg-type]
        assert gls.converged and ind.converged
        dz_gls.append(gls.lamps[:, 2] - p["lamps"][:, 2])
        assert np.all(np.abs(dz_gls[-1]) <= 3.0 * np.sqrt(gls.covs[:, 2, 2]))
        dz_ind.append(ind.lamps[:, 2] - p["lamps"][:, 2])
        # the corrected poses' error, less its mean (the map's own offset, not observable)
        after = gls.pose_delta[:, :2] + p["drift"][:, :2]
        left.append(float(np.sqrt(np.mean((after - after.mean(axis=0)) ** 2))))
        rel = p["drift"][:, :2] - p["drift"][:, :2].mean(axis=0)
        spread.append(float(np.sqrt(np.mean(rel**2))))
        # the drift is the slowly varying part of the corrections: jitter is a few mm
        assert np.sqrt(np.mean((gls.drift[:, :2] - gls.pose_delta[:, :2]) ** 2)) < 0.003
    gls_z, ind_z = np.abs(dz_gls), np.abs(dz_ind)
    assert np.sum(gls_z.max(axis=1) <= 0.02) == 7
    assert gls_z.max() < 0.025
    assert np.sqrt(np.mean(gls_z**2)) < 0.7 * np.sqrt(np.mean(ind_z**2))
    assert np.median(np.array(left) / np.array(spread)) < 0.3


def test_a_drifting_ramp_does_not_scale_the_heights() -> None:
    """The pipeline on the bed with a drift that grows steadily over the survey (8 cm in x,
    -4.8 cm in y, 2.4 deg in yaw, end to end; the robot claims 1.4 cm): with the drift
    modelled every height is within a few millimetres; as independent per-sample priors (a
    correlation time far below the frame interval) the ramp scales the heights by about 1.5
    cm."""
    lamps = ss.rpi_bed_lamps()
    route = ss.stops_route(np.array([lamp.position[:2] for lamp in lamps]), frames_per_stop=8)
    quiet = ss.SurveyNoise(
        pose_sigma_m=0.0,
        yaw_sigma_deg=0.0,
        jitter_m=0.0,
        jitter_yaw_deg=0.0,
        pixel_sigma=0.5,
        report_cov=False,
    )
    survey = ss.simulate_survey(lamps, CAM, route, camera_height_m=0.15, noise=quiet, rng=0)
    cov = np.diag([0.014**2, 0.014**2, 0.003**2, 1.0])
    end = survey.samples[-1].ts
    told = []
    for smp in survey.samples:
        f = smp.ts / end - 0.5
        x, y, z, yaw = smp.pose
        pose = (x + 0.08 * f, y - 0.048 * f, z, yaw + 2.4 * f)
        told.append(dataclasses.replace(smp, pose=pose, pose_cov=cov))
    err = {}
    for tau in (10.0, 1e-3):
        res = calibrate_survey(told, CAM, CalibrationConfig(pose_correlation_s=tau))
        pairs = ss.match_lamps(res, survey.lamps_map)
        assert len(pairs) == len(res.lamps) == 9
        err[tau] = max(
            abs(res.lamps[jj].position[2] - survey.lamps_map[i].position[2]) for i, jj in pairs
        )
    assert err[10.0] < 0.005
    assert err[1e-3] > 0.012


def _bed(seed: int, noise: ss.SurveyNoise) -> ss.SimulatedSurvey:
    stops = np.array([lamp.position[:2] for lamp in ss.rpi_bed_lamps()])
    route = ss.stops_route(stops, frames_per_stop=8)
    return ss.simulate_survey(
        ss.rpi_bed_lamps(), CAM, route, camera_height_m=0.15, noise=noise, rng=seed
    )


BED_NOISE = ss.SurveyNoise(pose_sigma_m=0.02, yaw_sigma_deg=1.0, pixel_sigma=0.5)


def test_pixel_sigma_from_the_pixels_own_redundancy() -> None:
    """Many lamps per frame: the pixel noise is measured (1.5 px given, 1 px assumed); one lamp
    per frame (the FDMA site): the poses absorb the pixels, the sigma stays the one given."""
    noisy = dataclasses.replace(BED_NOISE, pixel_sigma=1.5)
    res = calibrate_survey(_bed(5, noisy).samples, CAM)
    assert res.stats.pixel_sigma_estimated
    assert 1.3 < res.stats.pixel_sigma < 1.7
    fdma = ss.simulate_survey(
        ss.paper_fdma_lamps(),
        CAM,
        ss.stop_and_go_route((-0.3, -0.3, 1.85, 1.8), 0.2, 0.1),
        camera_height_m=0.2,
        rng=5,
    )
    res = calibrate_survey(fdma.samples, CAM, CalibrationConfig(pixel_sigma=0.8))
    assert not res.stats.pixel_sigma_estimated
    assert res.stats.pixel_sigma == 0.8


def test_optimistic_pose_covariance_widens_and_warns() -> None:
    """The robot drifts 6 cm / 3 deg but reports 2 cm / 1 deg: the lamps' pose corrections
    give it away, the covariance grows and a warning says so."""
    loud = dataclasses.replace(BED_NOISE, pose_sigma_m=0.06, yaw_sigma_deg=3.0, jitter_m=0.01)
    honest_cov = _bed(0, BED_NOISE).samples[0].pose_cov
    survey = _bed(7, loud)
    told = [dataclasses.replace(smp, pose_cov=honest_cov) for smp in survey.samples]
    res = calibrate_survey(told, CAM)
    assert res.stats.pose_factor > 1.5
    assert any("pose covariance looks optimistic" in w for w in res.warnings)
    plain = calibrate_survey(_bed(7, BED_NOISE).samples, CAM)
    assert plain.stats.pose_factor < 1.5
    assert not any("optimistic" in w for w in plain.warnings)


def test_reported_sigma_matches_the_errors_over_seeds() -> None:
    """The bed over 16 surveys: the mean Mahalanobis distance of the 3-D lamp errors is about
    3 (it is 3 for an exact covariance; lamps of one survey share its drift, so the mean of 144
    correlated terms is only good to ~+-0.7), and >= 85 % are within 2 sigma."""
    d2, within = [], []
    for seed in range(100, 116):
        survey = _bed(seed, BED_NOISE)
        res = calibrate_survey(survey.samples, CAM)
        for i, jj in ss.match_lamps(res, survey.lamps_map):
            lamp = res.lamps[jj]
            err = lamp.position - survey.lamps_map[i].position
            d2.append(float(err @ np.linalg.solve(lamp.cov, err)))
            within.append(
                math.hypot(err[0], err[1]) <= 2 * lamp.spread_m
                and abs(err[2]) <= 2 * math.sqrt(lamp.cov[2, 2])
            )
    assert len(d2) == 16 * 9
    assert 2.0 < float(np.mean(d2)) < 4.5
    assert float(np.mean(within)) >= 0.85


def _dead_reckoned(p: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The small problem's poses as dead reckoning reports them: the x, y, yaw covariance
    propagated from sample to sample, ``P_k = F_k P_(k-1) F_k^T + Q_k``, ``F_k`` the heading
    error's effect on the step's position. Returns the samples' ``cov6`` (S, 6, 6) and the
    dense covariance (6 S, 6 S) of their errors (the walk, the rest white, and the first
    sample's covariance white on top, as the model takes it)."""
    poses = p["poses"]
    n_s = len(poses)
    xyyaw = [0, 1, 3]
    deg = math.pi / 180.0
    f = np.repeat(np.eye(3)[None], n_s, axis=0)
    step = np.diff(poses[:, :2], axis=0)
    f[1:, 0, 2], f[1:, 1, 2] = -step[:, 1] * deg, step[:, 0] * deg
    q = np.diag([0.004**2, 0.003**2, 0.3**2])
    p3 = np.zeros((n_s, 3, 3))
    p3[0] = np.diag([0.002**2, 0.002**2, 0.1**2])
    for k in range(1, n_s):
        p3[k] = f[k] @ p3[k - 1] @ f[k].T + q * (1.0 + 0.5 * math.sin(k))
    cov6 = np.repeat(np.diag([0.0, 0.0, 0.004**2, 0.0, 0.2**2, 0.2**2])[None], n_s, axis=0)
    cov6[:, 0:2, 0:2] = p3[:, 0:2, 0:2]
    cov6[:, 0:2, 3] = p3[:, 0:2, 2]
    cov6[:, 3, 0:2] = p3[:, 2, 0:2]
    cov6[:, 3, 3] = p3[:, 2, 2]
    dense = np.zeros((6 * n_s, 6 * n_s))
    for a in range(n_s):
        phi = np.eye(3)  # F_a ... F_(b+1)
        for b in range(a, -1, -1):
            blk = phi @ p3[b]
            ia, ib = [6 * a + c for c in xyyaw], [6 * b + c for c in xyyaw]
            dense[np.ix_(ia, ib)] = blk
            dense[np.ix_(ib, ia)] = blk.T
            phi = phi @ f[b]
        white = cov6[a].copy()
        white[np.ix_(xyyaw, xyyaw)] = p3[0]
        dense[6 * a : 6 * a + 6, 6 * a : 6 * a + 6] += white
    return cov6, dense


def test_random_walk_is_the_dense_generalised_least_squares() -> None:
    """Dead-reckoned poses: the random-walk chain, with the heading error carried into the
    position along each step, is the prior of the whole walk's covariance exactly: the lamps'
    covariance is the inverse of the dense normal matrix, the redundancies its traces."""
    p = _small_problem()
    cov6, dense = _dead_reckoned(p)
    p["cov6"] = cov6
    assert pose_covariance_grows(cov6, p["ts"])
    res = _solve_small(p, sample_ts=p["ts"], pose_model="random_walk")
    assert res.converged
    assert_allclose(res.lamps, p["lamps"], atol=1e-9)
    k = len(p["lamps"])
    jac = _pose_jacobian(p)
    n_pix = jac.T @ jac / 0.7**2
    n_prior = np.zeros_like(n_pix)
    n_prior[3 * k :, 3 * k :] = np.linalg.inv(dense)
    ninv = np.linalg.inv(n_pix + n_prior)
    for kk in range(k):
        block = ninv[3 * kk : 3 * kk + 3, 3 * kk : 3 * kk + 3]
        assert_allclose(res.covs[kk], block, rtol=1e-4, atol=1e-5 * np.abs(block).max())
    assert res.r_pixels == pytest.approx(len(jac) - np.trace(ninv @ n_pix), abs=1e-3)
    assert res.r_poses == pytest.approx(6 * len(p["poses"]) - np.trace(ninv @ n_prior), abs=1e-3)


def test_which_pose_covariances_grow_like_dead_reckoning() -> None:
    ts = np.arange(50, dtype=np.float64)
    base = np.diag([0.02**2, 0.02**2, 0.01**2, 1.0, 0.04, 0.04])
    const = np.repeat(base[None], 50, axis=0)
    assert not pose_covariance_grows(const, ts)
    walk = const.copy()
    walk[:, 3, 3] = 0.01 + 0.2 * ts  # the heading's variance grows, never shrinks
    walk[:, 0, 0] = 1e-4 * (1.0 + ts + 5.0 * np.sin(ts) ** 2)  # the position's may shrink
    assert pose_covariance_grows(walk, ts)
    assert pose_covariance_grows(walk[::-1], ts[::-1])  # time order, not list order
    slam = const.copy()
    slam[:, 3, 3] = 0.5 + 4.0 * (ts % 10)  # grows, then a loop closure brings it back
    slam[:, 0, 0] = 1e-4 * (1.0 + ts % 10)
    assert not pose_covariance_grows(slam, ts)
