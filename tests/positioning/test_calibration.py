"""Lamp-map calibration from a robot survey: pipeline, filters, anchors, simulator."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from app.positioning.calibration.align import align_to_anchors, pairwise_distance_errors
from app.positioning.calibration.survey import (
    CalibrationConfig,
    Detection,
    LampCandidate,
    SurveySample,
    average_positions,
    calibrate_survey,
    cluster_frequencies,
    min_occurrence_filter,
    pose_velocities,
    sigma_filter,
    spatial_filter,
    spectral_filter,
    triangulate_rays,
)
from app.positioning.camera import CameraModel
from app.positioning.geometry import Pose, rot_z
from app.positioning.synth import survey as ss

CAM = ss.rpi_camera()
PAPER_BOUNDS = (-0.3, -0.3, 1.85, 1.8)


def _cand(name: str, xy: tuple[float, float], n: int, f: float | None = None) -> LampCandidate:
    return LampCandidate(name, np.array([xy[0], xy[1], 2.0]), n, frequency_hz=f, members=(name,))


def _matched(result, truth):  # type: ignore[no-untyped-def]
    pairs = ss.match_lamps(result, truth)
    t = np.array([truth[i].position for i, _ in pairs])
    e = np.array([result.lamps[j].position for _, j in pairs])
    return pairs, t, e


# ------------------------------------------------------------------------------ pipeline


@pytest.mark.parametrize("route_kind", ["stop_and_go", "zigzag"])
def test_paper_fdma_survey_recovers_four_lamps(route_kind: str) -> None:
    lamps = ss.paper_fdma_lamps()
    if route_kind == "stop_and_go":
        route = ss.stop_and_go_route(PAPER_BOUNDS, 0.2, 0.1)
    else:
        route = ss.zigzag_route(PAPER_BOUNDS, 0.2)
    survey = ss.simulate_survey(lamps, CAM, route, camera_height_m=0.2, rng=1)
    res = calibrate_survey(survey.samples, CAM, CalibrationConfig(lamp_height_m=1.5))
    assert len(res.lamps) == 4
    pairs, t, e = _matched(res, survey.lamps_map)
    assert len(pairs) == 4
    assert np.linalg.norm(t[:, :2] - e[:, :2], axis=1).max() < 0.06
    assert pairwise_distance_errors(t, e, dims=2).mean() < 0.03
    for i, j in pairs:
        freq = res.lamps[j].frequency_hz
        assert freq is not None and abs(freq - lamps[i].frequency_hz) < 40.0  # type: ignore[operator]
        assert res.lamps[j].observations >= 2
        assert 0.0 < res.lamps[j].spread_m < 0.1
        assert res.lamps[j].cov.shape == (3, 3)
    # misdetected / spurious frequencies were found and dropped, each with a reason
    assert all(d.reason for d in res.dropped)


def test_itf_grid_with_estimated_height_and_wide_refinement() -> None:
    lamps = ss.warehouse_itf_lamps(nx=3, ny=2, spacing_m=2.5, height_m=4.0)
    route = ss.stop_and_go_route((-0.5, -0.5, 5.5, 3.0), 0.5, 0.25)
    survey = ss.simulate_survey(lamps, CAM, route, camera_height_m=0.5, rng=3)
    for radius in (None, 1500.0):
        res = calibrate_survey(survey.samples, CAM, CalibrationConfig(refine_radius_px=radius))
        assert [lamp.uid for lamp in res.lamps] == [lamp.uid for lamp in lamps]
        assert res.stats.height_estimated
        # centre-only rays give a short triangulation baseline; the wide refinement a long one
        tol = 0.1 if radius is None else 0.03
        assert abs(res.stats.height_m - 4.0) < tol
        assert res.stats.height_sigma_m < tol
        _, t, e = _matched(res, survey.lamps_map)
        assert np.linalg.norm(t[:, :2] - e[:, :2], axis=1).max() < 0.06
        assert np.all(np.abs(e[:, 2] - 4.0) < tol)
    # misdecoded UIDs (random, seen once) are dropped by the minimum-occurrence filter
    assert any(d.reason.startswith("min_occurrences") for d in res.dropped)


def test_refinement_weights_detections_by_pose_covariance() -> None:
    """Half the samples have a 20 cm pose error but say so in pose_cov: they barely count."""
    cam = CameraModel(width=1000, height=1000, fx=800.0, fy=800.0, cx=499.5, cy=499.5)
    lamp = np.array([[0.3, -0.2, 2.0]])
    rng = np.random.default_rng(0)
    samples = []
    for k in range(40):
        x, y = rng.uniform(-0.1, 0.1, 2) + lamp[0, :2]
        uv, _ = cam.project(lamp, Pose.from_ypr(x, y, 0.2, 30.0))
        bad = k % 2 == 1
        rx, ry = (x + 0.2, y) if bad else (x, y)
        sig = 0.3 if bad else 0.005
        cov = np.diag([sig**2, sig**2, 1e-6, 0.01])
        samples.append(
            SurveySample(k * 0.1 * 60, (rx, ry, 0.2, 30.0), cov, [Detection("0042", None, *uv[0])])
        )
    cfg = CalibrationConfig(lamp_height_m=2.0, outlier_floor_m=0.5)
    res = calibrate_survey(samples, cam, cfg)
    assert len(res.lamps) == 1
    assert np.linalg.norm(res.lamps[0].position[:2] - lamp[0, :2]) < 0.01
    plain = calibrate_survey(samples, cam, CalibrationConfig(lamp_height_m=2.0, refine=False))
    assert np.linalg.norm(plain.lamps[0].position[:2] - lamp[0, :2]) > 0.05


def test_anchor_alignment_of_a_survey_in_a_shifted_map_frame() -> None:
    lamps = ss.paper_fdma_lamps()
    route = ss.stop_and_go_route(PAPER_BOUNDS, 0.2, 0.1)
    survey = ss.simulate_survey(
        lamps, CAM, route, camera_height_m=0.2, map_from_world=(3.0, -1.0, 40.0), rng=5
    )
    res = calibrate_survey(survey.samples, CAM, CalibrationConfig(lamp_height_m=1.5))
    est = res.by_key()
    known = {lamp.key: lamp.position for lamp in lamps}
    # frequencies are estimates: key the estimate by the nearest true frequency
    est = {
        min(known, key=lambda k: abs(float(k[1:]) - float(key[1:]))): p for key, p in est.items()
    }
    sim = align_to_anchors({k: est[k] for k in ("f1570", "f4920")}, known)
    assert sim.mode == "2d"
    assert abs(sim.yaw_deg + 40.0) < 2.0
    world = sim.apply_to_result(res)
    pairs, t, e = _matched(world, lamps)
    assert len(pairs) == 4
    assert np.linalg.norm(t - e, axis=1).max() < 0.08


# ------------------------------------------------------------------------------ the filters


def test_sigma_filter_paper_rule_robust_and_floor() -> None:
    rng = np.random.default_rng(0)
    pts = np.vstack([rng.normal(0.0, 0.01, (30, 2)), [[0.5, 0.0]]])
    keep = sigma_filter(pts, 2.0)
    assert not keep[-1] and keep[:-1].mean() > 0.8
    # a gross outlier among few points masks itself with mean/std but not with median/MAD
    few = np.array([[0.0, 0.0], [0.01, 0.0], [-0.01, 0.0], [0.0, 0.01], [5.0, 5.0]])
    assert sigma_filter(few, 2.0).all()
    assert not sigma_filter(few, 2.0, robust=True)[-1]
    # identical repeated frames: the floor keeps a point 2 cm away
    stop = np.array([[0.0, 0.0]] * 6 + [[0.02, 0.0]])
    assert not sigma_filter(stop, 2.0, robust=True)[-1]
    assert sigma_filter(stop, 2.0, robust=True, floor=0.03).all()
    assert sigma_filter(np.array([[0.0, 0.0], [9.0, 9.0]])).all()  # < 3 points: all kept


def test_average_positions() -> None:
    pts = np.array([[0.0, 0.0, 2.0], [1.0, 2.0, 2.0]])
    assert_allclose(average_positions(pts), [0.5, 1.0, 2.0])
    assert_allclose(average_positions(pts, np.array([3.0, 1.0])), [0.25, 0.5, 2.0])
    with pytest.raises(ValueError, match="zero points"):
        average_positions(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="weights"):
        average_positions(pts, np.array([-1.0, 1.0]))


def test_min_occurrence_filter() -> None:
    kept, dropped = min_occurrence_filter([_cand("a", (0, 0), 1), _cand("b", (3, 0), 2)], 2)
    assert [c.identity for c in kept] == ["b"]
    assert dropped[0].identity == "a" and "1 < 2" in dropped[0].reason


def test_spatial_filter_keeps_more_observed_and_averages_ties() -> None:
    cands = [
        _cand("a", (0.0, 0.0), 10),
        _cand("b", (0.4, 0.0), 3),  # misdecoded twin of a
        _cand("c", (5.0, 0.0), 4),
        _cand("d", (5.0, 0.6), 4),  # tie with c
        _cand("e", (9.0, 0.0), 1),
    ]
    kept, dropped = spatial_filter(cands, 1.0)
    by_id = {c.identity: c for c in kept}
    assert set(by_id) == {"a", "c", "e"}
    assert_allclose(by_id["a"].position[:2], [0.0, 0.0])
    assert_allclose(by_id["c"].position[:2], [5.0, 0.3])
    assert by_id["c"].observations == 8 and set(by_id["c"].members) == {"c", "d"}
    reasons = {d.identity: d.reason for d in dropped}
    assert reasons["b"].startswith("spatial") and "3 < 10" in reasons["b"]
    assert "averaged" in reasons["d"]


def test_spectral_filter_only_looks_at_fdma() -> None:
    cands = [
        _cand("f1", (0.0, 0.0), 9, 2030.0),
        _cand("f2", (3.0, 0.0), 2, 2090.0),  # within 100 Hz of f1: fewer observations
        _cand("f3", (6.0, 0.0), 5, 2870.0),
        _cand("f4", (9.0, 0.0), 5, 2930.0),  # tie with f3
        _cand("uid", (12.0, 0.0), 1),
    ]
    kept, dropped = spectral_filter(cands, 100.0)
    by_id = {c.identity: c for c in kept}
    assert set(by_id) == {"f1", "f3", "uid"}
    assert by_id["f3"].frequency_hz == pytest.approx(2900.0)
    assert {d.identity for d in dropped} == {"f2", "f4"}


def test_cluster_frequencies_unknown_count() -> None:
    rng = np.random.default_rng(2)
    true = np.array([1570.0, 2030.0, 2870.0, 4920.0, 3400.0, 5600.0])
    f = np.concatenate([t + rng.normal(0.0, 100.0, 60) for t in true])
    f = np.concatenate([f, [9000.0, 12000.0]])  # stray misdetections
    cl = cluster_frequencies(f)
    big = cl.counts >= 10
    assert big.sum() == len(true)
    assert_allclose(np.sort(cl.centers[big]), np.sort(true), atol=40.0)
    assert cl.labels.shape == f.shape
    one = cluster_frequencies(np.array([2000.0, 2010.0, 1990.0]))
    assert len(one.centers) == 1 and one.counts[0] == 3
    assert len(cluster_frequencies(np.zeros(0)).centers) == 0
    with pytest.raises(ValueError, match="finite"):
        cluster_frequencies(np.array([1.0, math.nan]))


def test_triangulate_rays_and_degenerate_bundle() -> None:
    rng = np.random.default_rng(4)
    target = np.array([1.0, 2.0, 3.0])
    origins = np.column_stack([rng.uniform(-0.5, 2.5, (20, 2)), np.full(20, 0.3)])
    dirs = target - origins + rng.normal(0.0, 0.002, (20, 3))
    dirs[3] += [0.5, 0.0, 0.0]  # one wrong ray
    fit = triangulate_rays(origins, dirs)
    assert fit.ok and not fit.inliers[3]
    assert_allclose(fit.point, target, atol=0.01)
    same = triangulate_rays(np.zeros((5, 3)), np.tile([0.0, 0.1, 1.0], (5, 1)))
    assert not same.ok


# ------------------------------------------------------------------------------ anchors, metric


def test_align_to_anchors_recovers_a_known_similarity() -> None:
    rng = np.random.default_rng(7)
    pts = np.column_stack([rng.uniform(0, 10, (6, 2)), rng.uniform(3.5, 4.5, 6)])
    r = rot_z(math.radians(25.0))
    t = np.array([2.0, -3.0, 0.1])
    site = 1.03 * pts @ r.T + t
    est = {str(i): p for i, p in enumerate(pts)}
    known = {str(i): p for i, p in enumerate(site)}
    sim = align_to_anchors(est, known)
    assert sim.mode == "3d"
    assert sim.scale == pytest.approx(1.03, abs=1e-9)
    assert_allclose(sim.rotation, r, atol=1e-9)
    assert sim.rms_m < 1e-9
    two = align_to_anchors({k: est[k] for k in "01"}, known)
    assert two.mode == "2d" and two.yaw_deg == pytest.approx(25.0, abs=1e-6)
    assert_allclose(two.apply(pts[:2, :]), site[:2], atol=1e-9)
    rigid = align_to_anchors(est, known, mode="2d", with_scale=False)
    assert rigid.scale == 1.0 and rigid.rms_m > 0.01
    with pytest.raises(ValueError, match="at least 2 anchors"):
        align_to_anchors({"0": pts[0]}, known)
    with pytest.raises(ValueError, match="coincide"):
        align_to_anchors({"a": pts[0], "b": pts[0]}, {"a": site[0], "b": site[1]})
    with pytest.raises(ValueError, match="non-collinear"):
        align_to_anchors({k: est[k] for k in "01"}, known, mode="3d")


def test_pairwise_distance_errors_are_frame_free() -> None:
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 5, (5, 3))
    moved = pts @ rot_z(1.0).T + np.array([1.0, 2.0, 3.0])
    errs = pairwise_distance_errors(pts, moved)
    assert errs.shape == (10,) and errs.max() < 1e-12
    bumped = pts.copy()
    bumped[0, 0] += 0.1
    assert pairwise_distance_errors(pts, bumped, dims=2).max() == pytest.approx(0.1, abs=0.1)
    with pytest.raises(ValueError, match="shape"):
        pairwise_distance_errors(pts, pts[:3])


# ------------------------------------------------------------------------------ bad input


def test_bad_samples_raise_clear_value_errors() -> None:
    with pytest.raises(ValueError, match="uid or a frequency_hz"):
        Detection(None, None, 1.0, 2.0)
    with pytest.raises(ValueError, match="pixel"):
        Detection("1234", None, math.nan, 2.0)
    with pytest.raises(ValueError, match="frequency_hz"):
        Detection(None, -5.0, 1.0, 2.0)
    with pytest.raises(ValueError, match="4 finite numbers"):
        SurveySample(0.0, (1.0, 2.0, 0.2), None, [])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="4x4"):
        SurveySample(0.0, (1.0, 2.0, 0.2, 0.0), np.eye(3), [])
    with pytest.raises(ValueError, match="symmetric"):
        SurveySample(0.0, (1.0, 2.0, 0.2, 0.0), np.triu(np.ones((4, 4))), [])
    with pytest.raises(ValueError, match="semi-definite"):
        SurveySample(0.0, (1.0, 2.0, 0.2, 0.0), -np.eye(4), [])
    with pytest.raises(ValueError, match="ts"):
        SurveySample(math.inf, (1.0, 2.0, 0.2, 0.0), None, [])


def test_bad_surveys_and_configs() -> None:
    det = [Detection("1234", None, CAM.cx, CAM.cy)]
    one = [SurveySample(0.0, (0.0, 0.0, 0.2, 0.0), None, det)]
    with pytest.raises(ValueError, match="no samples"):
        calibrate_survey([], CAM)
    with pytest.raises(ValueError, match="above every camera"):
        calibrate_survey(one, CAM, CalibrationConfig(lamp_height_m=0.1))
    with pytest.raises(ValueError, match="lamp height cannot be estimated"):
        calibrate_survey(one * 3, CAM)
    with pytest.raises(ValueError, match="center_radius_px"):
        calibrate_survey(one, CAM, CalibrationConfig(center_radius_px=-1.0))
    with pytest.raises(ValueError, match="min_observations"):
        calibrate_survey(one, CAM, CalibrationConfig(min_observations=0))
    for share in (0.0, 1.5, math.nan):
        with pytest.raises(ValueError, match="pose_jitter_share"):
            calibrate_survey(one, CAM, CalibrationConfig(pose_jitter_share=share))
    with pytest.raises(ValueError, match="pose_sync_s"):
        calibrate_survey(one, CAM, CalibrationConfig(pose_sync_s=-0.01))
    empty = calibrate_survey(
        [SurveySample(0.0, (0.0, 0.0, 0.2, 0.0), None, [])], CAM, CalibrationConfig(lamp_height_m=2)
    )
    assert empty.lamps == [] and "no detections" in empty.warnings[0]
    edge = [SurveySample(0.0, (0.0, 0.0, 0.2, 0.0), None, [Detection("1234", None, 5.0, 5.0)])]
    # the survey paper's centre-only filters, asked for; by default every detection counts and
    # a lamp seen from one place only is kept with a warning
    far = calibrate_survey(
        edge * 3, CAM, CalibrationConfig(lamp_height_m=2.0, center_radius_px=300)
    )
    assert far.lamps == [] and "image centre" in far.warnings[0]
    lone = calibrate_survey(edge * 3, CAM, CalibrationConfig(lamp_height_m=2.0))
    assert len(lone.lamps) == 1 and any("single place" in w for w in lone.warnings)
    single = calibrate_survey(one, CAM, CalibrationConfig(lamp_height_m=2.0))
    assert single.lamps == [] and single.dropped[0].reason.startswith("min_occurrences")


def test_stray_detections_sharing_a_frequency_are_no_lamp() -> None:
    """Two misdetections (random frequencies) that happen to share one, seen from two places
    only: no parallax, so the refinement holds them at the other lamps' height only by a
    prior, and two views fit exactly by a "lamp" just above the camera, which hardly a frame
    has in view. Judged at the height it was given, it is what it is: detected in 2 of the
    577 frames that would see it (the zig-zag survey of the bench where it once got through)."""
    survey = ss.simulate_survey(
        ss.paper_fdma_lamps(),
        CAM,
        ss.zigzag_route(PAPER_BOUNDS, 0.2, speed_mps=0.3),
        camera_height_m=0.2,
        rng=np.random.default_rng([30, 1, 1, 96]),
    )
    res = calibrate_survey(survey.samples, CAM)
    assert len(res.lamps) == len(ss.match_lamps(res, survey.lamps_map)) == 4
    assert any(d.reason.startswith("spurious: detected in 2 of") for d in res.dropped)


def test_velocities_from_the_reported_poses() -> None:
    """The synchronisation error scales with the speed, taken from the reported poses: a
    zig-zag at 0.3 m/s has it along each leg; standing at a stop, or a gap in time, has none."""
    route = ss.zigzag_route(PAPER_BOUNDS, 0.2, speed_mps=0.3)
    vel = pose_velocities(route.t, route.xy)
    speed = np.linalg.norm(vel, axis=1)
    assert np.median(speed) == pytest.approx(0.3, rel=1e-6)
    turn = np.linalg.norm(route.vel[1:] - route.vel[:-1], axis=1) > 1e-9
    straight = ~(np.concatenate([[False], turn]) | np.concatenate([turn, [False]]))
    assert_allclose(vel[straight], route.vel[straight], atol=1e-9)
    stops = ss.stop_and_go_route(PAPER_BOUNDS, 0.2, 0.1)
    assert not np.any(pose_velocities(stops.t, stops.xy))  # frames at a stop, legs > 0.5 s
    assert not np.any(pose_velocities(np.zeros(1), np.zeros((1, 2))))


def test_simulator_inputs_and_truth() -> None:
    route = ss.zigzag_route(PAPER_BOUNDS, 0.2)
    assert len(route) > 100 and np.all(np.diff(route.t) > 0)
    with pytest.raises(ValueError, match="bounds"):
        ss.stop_and_go_route((1.0, 0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="above the camera"):
        ss.simulate_survey(ss.paper_fdma_lamps(0.1), CAM, route, camera_height_m=0.2)
    a = ss.simulate_survey(ss.paper_fdma_lamps(), CAM, route, rng=9)
    b = ss.simulate_survey(ss.paper_fdma_lamps(), CAM, route, rng=9)
    assert a.samples[50].detections == b.samples[50].detections
    assert np.array_equal(a.reported_poses, b.reported_poses)
    err = np.linalg.norm(a.reported_poses[:, :2] - a.true_poses[:, :2], axis=1)
    assert 0.005 < float(np.sqrt(np.mean(err**2))) < 0.06  # ~2 cm SLAM-like drift


# ------------------------------------------------------------------------------ any site, defaults


BED_NOISE = ss.SurveyNoise(pose_sigma_m=0.02, yaw_sigma_deg=1.0, pixel_sigma=0.5)


def _bed_survey(lamps: list[ss.SimLamp] | None = None, seed: int = 1) -> ss.SimulatedSurvey:
    """The Raspberry Pi paper's bed: the robot camera 15 cm up stops under each lamp, 8 frames."""
    bed = lamps or ss.rpi_bed_lamps()
    stops = np.array([lamp.position[:2] for lamp in ss.rpi_bed_lamps()])
    route = ss.stops_route(stops, frames_per_stop=8)
    return ss.simulate_survey(bed, CAM, route, camera_height_m=0.15, noise=BED_NOISE, rng=seed)


def _consistent(res, survey) -> float:  # type: ignore[no-untyped-def]
    """Fraction of lamps within 2 sigma (horizontal: 2 spread_m; height: 2 sigma_z)."""
    pairs, t, e = _matched(res, survey.lamps_map)
    ok = []
    for (_, j), ti, ei in zip(pairs, t, e, strict=True):
        lamp = res.lamps[j]
        ok.append(
            np.hypot(*(ei[:2] - ti[:2])) <= 2 * lamp.spread_m
            and abs(ei[2] - ti[2]) <= 2 * math.sqrt(lamp.cov[2, 2])
        )
    return float(np.mean(ok))


def test_rpi_bed_with_defaults_finds_all_nine_lamps_and_their_height() -> None:
    """The failing case: with the old defaults 3 of 9 lamps (a 1 m spatial filter merged
    different UIDs) at 3.90 m (height from centre rays only)."""
    survey = _bed_survey()
    res = calibrate_survey(survey.samples, CAM)
    assert [lamp.uid for lamp in res.lamps] == [lamp.uid for lamp in survey.lamps]
    _, t, e = _matched(res, survey.lamps_map)
    assert np.abs(e[:, 2] - 2.04).max() < 0.02
    errs = pairwise_distance_errors(t, e, dims=2)
    assert errs.mean() < 0.01 and np.percentile(errs, 80) < 0.02
    assert all(lamp.height_from == "parallax" and lamp.views >= 4 for lamp in res.lamps)
    assert _consistent(res, survey) >= 0.85
    assert not res.warnings


def test_paper_fdma_site_with_defaults() -> None:
    survey = ss.simulate_survey(
        ss.paper_fdma_lamps(), CAM, ss.zigzag_route(PAPER_BOUNDS, 0.2), camera_height_m=0.2, rng=2
    )
    res = calibrate_survey(survey.samples, CAM)
    pairs, t, e = _matched(res, survey.lamps_map)
    assert len(res.lamps) == 4 and len(pairs) == 4
    assert pairwise_distance_errors(t, e, dims=2).mean() < 0.02
    assert np.abs(e[:, 2] - 1.5).max() < 0.02
    assert 0.3 < res.stats.spacing_m < 1.0  # half the lamps' ~1.4 m spacing, from the data


def test_mixed_itf_and_fdma_site_with_defaults() -> None:
    lamps = ss.mixed_site_lamps()
    route = ss.stop_and_go_route((-0.5, -0.5, 5.0, 3.5), 0.4, 0.2)
    survey = ss.simulate_survey(lamps, CAM, route, camera_height_m=0.3, rng=4)
    res = calibrate_survey(survey.samples, CAM)
    pairs, t, e = _matched(res, survey.lamps_map)
    assert len(res.lamps) == len(lamps) == len(pairs)
    assert sum(lamp.frequency_hz is not None for lamp in res.lamps) == 4
    assert pairwise_distance_errors(t, e, dims=2).mean() < 0.01
    assert np.abs(e[:, 2] - 3.0).max() < 0.02


def test_two_ceiling_heights_each_lamp_its_own_z() -> None:
    lamps = ss.warehouse_itf_lamps(nx=4, ny=2, spacing_m=1.5, height_m=3.0)
    for lamp in lamps[::2]:
        lamp.position[2] = 4.0
    route = ss.stop_and_go_route((-0.5, -0.5, 5.0, 2.0), 0.5, 0.25)
    survey = ss.simulate_survey(lamps, CAM, route, camera_height_m=0.3, rng=6)
    res = calibrate_survey(survey.samples, CAM)
    pairs, t, e = _matched(res, survey.lamps_map)
    assert len(pairs) == len(lamps) == len(res.lamps)
    assert np.abs(e[:, 2] - t[:, 2]).max() < 0.02
    assert res.stats.height_spread_m > 0.4


def test_uid_seen_at_two_places_is_reported() -> None:
    """Lamp 1209's modulator sends 1201 (a misdecode or a moved lamp): no merge, a warning."""
    lamps = ss.rpi_bed_lamps()
    lamps[8] = ss.SimLamp(lamps[8].position, uid="1201")
    survey = _bed_survey(lamps)
    res = calibrate_survey(survey.samples, CAM)
    assert len(res.lamps) == 8 and "1201" in [lamp.uid for lamp in res.lamps]
    assert any(
        "uid:1201 seen at two places" in w and "misdecoded or moved" in w for w in res.warnings
    )


def test_degenerate_views_are_warned_not_silent() -> None:
    bed = ss.rpi_bed_lamps()
    # one stop only: no parallax at all -> the height cannot be estimated
    one = ss.simulate_survey(
        bed, CAM, ss.stops_route(np.zeros((1, 2))), camera_height_m=0.15, noise=BED_NOISE, rng=3
    )
    with pytest.raises(ValueError, match="lamp height cannot be estimated"):
        calibrate_survey(one.samples, CAM)
    given = calibrate_survey(one.samples, CAM, CalibrationConfig(lamp_height_m=2.04))
    assert len(given.lamps) == 9
    assert sum("single place" in w for w in given.warnings) == 9
    # a far lamp seen from a single stop, the others from several: its height is not determined
    far = ss.SimLamp(np.array([3.0, 0.0, 2.04]), uid="1299")
    route = ss.stops_route(np.array([[-0.62, 0.0], [0.0, 0.0], [0.62, 0.0], [2.4, 0.0]]))
    survey = ss.simulate_survey(
        [*bed, far], CAM, route, camera_height_m=0.15, noise=BED_NOISE, rng=3
    )
    res = calibrate_survey(survey.samples, CAM)
    lamp = next(lp for lp in res.lamps if lp.uid == "1299")
    assert lamp.height_from == "others"
    assert any(w.startswith("uid:1299: no parallax") for w in res.warnings)


ODOMETRY = ss.SurveyNoise(pixel_sigma=0.5, odometry_m_per_sqrt_m=0.01)


def _odometry_bed(seed: int, noise: ss.SurveyNoise = ODOMETRY) -> ss.SimulatedSurvey:
    bed = ss.rpi_bed_lamps()
    stops = np.array([lp.position[:2] for lp in bed])
    route = ss.stops_route(stops, frames_per_stop=8)
    return ss.simulate_survey(bed, CAM, route, camera_height_m=0.15, noise=noise, rng=seed)


def _errors(result, survey):  # type: ignore[no-untyped-def]
    """Pairwise horizontal errors, height errors and the reported height sigmas."""
    pairs = ss.match_lamps(result, survey.lamps_map)
    assert len(pairs) == len(result.lamps) == len(survey.lamps_map)
    t = np.array([survey.lamps_map[i].position for i, _ in pairs])
    e = np.array([result.lamps[j].position for _, j in pairs])
    sz = np.array([math.sqrt(result.lamps[j].cov[2, 2]) for _, j in pairs])
    return pairwise_distance_errors(t, e, dims=2), e[:, 2] - t[:, 2], sz


def test_simulated_dead_reckoning_is_a_random_walk() -> None:
    """The simulator's odometry: the error starts at zero and grows with the distance driven,
    as the covariance it reports does (which grows, never shrinking in heading)."""
    errs, spans = [], []
    for seed in range(20):
        sv = _odometry_bed(seed)
        err = sv.reported_poses[:, :2] - sv.true_poses[:, :2]
        assert np.all(np.abs(err[0]) < 0.01)  # the start: only the per-frame jitter
        errs.append(err[-1])
        cov = np.array([s.pose_cov for s in sv.samples])
        assert np.all(np.diff(cov[:, 3, 3]) >= 0)
        spans.append(cov[-1, 0, 0] + cov[-1, 1, 1])
    # the end's spread is what the propagated covariance says (20 walks: within a factor 2)
    spread = float(np.mean(np.sum(np.array(errs) ** 2, axis=1)))
    assert 0.5 < spread / float(np.mean(spans)) < 2.0


def test_dead_reckoned_survey_with_defaults_is_solved_as_a_random_walk() -> None:
    """Odometry only (no external reference): the defaults see the reported covariance grow
    and take the poses' error as a random walk; the map is as good as with a SLAM's bounded
    drift and the reported height sigma is the error's, where the Gauss-Markov drift of a SLAM
    (forced) finds heights twice as far off and claims a sigma several times too small."""
    got: dict[str, tuple[list[float], list[float], list[float]]] = {
        "random_walk": ([], [], []),
        "gauss_markov": ([], [], []),
    }
    for seed in range(300, 308):
        sv = _odometry_bed(seed)
        for model, cfg in (
            ("random_walk", CalibrationConfig()),
            ("gauss_markov", CalibrationConfig(pose_model="gauss_markov")),
        ):
            res = calibrate_survey(sv.samples, CAM, cfg)
            assert res.stats.pose_model == model
            if model == "random_walk":
                assert not res.warnings
            pair, dz, sz = _errors(res, sv)
            got[model][0].extend(pair.tolist())
            got[model][1].extend(dz.tolist())
            got[model][2].extend(sz.tolist())

    def rms(v: list[float]) -> float:
        return math.sqrt(float(np.mean(np.square(v))))

    pair_rw, z_rw, s_rw = got["random_walk"]
    _, z_gm, s_gm = got["gauss_markov"]
    assert float(np.mean(pair_rw)) < 0.006 and float(np.max(np.abs(z_rw))) < 0.025
    assert 0.5 < rms(z_rw) / rms(s_rw) < 1.6, (rms(z_rw), rms(s_rw))
    assert rms(z_gm) > 1.5 * rms(z_rw) and rms(z_gm) / rms(s_gm) > 1.8, (rms(z_gm), rms(s_gm))


def test_random_walk_asked_for_with_a_constant_pose_covariance() -> None:
    """A robot that reports a fixed covariance (or none) gives the data nothing to tell dead
    reckoning by: the defaults take its drift as a SLAM's; asked for, the random walk steps by
    ``2 dt / pose_correlation_s`` of the covariance, and its sigma is on the safe side."""
    noise = ss.SurveyNoise(pixel_sigma=0.5, odometry_m_per_sqrt_m=0.01, report_cov=False)
    z, s = [], []
    for seed in (310, 311, 312):
        sv = _odometry_bed(seed, noise)
        assert calibrate_survey(sv.samples, CAM).stats.pose_model == "gauss_markov"
        res = calibrate_survey(sv.samples, CAM, CalibrationConfig(pose_model="random_walk"))
        assert res.stats.pose_model == "random_walk"
        pair, dz, sz = _errors(res, sv)
        assert float(np.mean(pair)) < 0.01 and float(np.max(np.abs(dz))) < 0.025
        z += dz.tolist()
        s += sz.tolist()
    assert math.sqrt(float(np.mean(np.square(z)))) < math.sqrt(float(np.mean(np.square(s))))
