"""Rotation conventions of app.positioning.geometry."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from app.positioning.geometry import (
    GRAVITY_WORLD,
    Pose,
    gravity_in_camera,
    rot_z,
    rotation_from_ypr,
    tilt_from_gravity,
    ypr_from_rotation,
)

ANGLES = [
    (0.0, 0.0, 0.0),
    (30.0, 5.0, -3.0),
    (-170.0, -10.0, 10.0),
    (179.0, 45.0, -60.0),
    (90.0, -80.0, 120.0),
]


@pytest.mark.parametrize(("yaw", "pitch", "roll"), ANGLES)
def test_ypr_round_trip(yaw: float, pitch: float, roll: float) -> None:
    r = rotation_from_ypr(yaw, pitch, roll)
    assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    assert_allclose(ypr_from_rotation(r), (yaw, pitch, roll), atol=1e-9)


def test_level_camera_looks_up_with_x_east() -> None:
    r = rotation_from_ypr(0.0, 0.0, 0.0)
    assert_allclose(r[:, 2], [0.0, 0.0, 1.0])  # optical axis up
    assert_allclose(r[:, 0], [1.0, 0.0, 0.0])  # x axis east
    assert_allclose(gravity_in_camera(r), [0.0, 0.0, -1.0])


def test_world_to_camera_matches_convention() -> None:
    pose = Pose.from_ypr(1.0, 2.0, 0.5, 40.0, 3.0, -2.0)
    pts = np.array([[1.5, 2.5, 2.0], [0.0, 0.0, 3.0]])
    assert_allclose(pose.world_to_camera(pts), (pts - pose.position) @ pose.r_wc)
    assert_allclose(pose.ypr(), (40.0, 3.0, -2.0), atol=1e-9)


@pytest.mark.parametrize(("yaw", "pitch", "roll"), ANGLES[:4])
def test_tilt_from_gravity_properties(yaw: float, pitch: float, roll: float) -> None:
    r_wc = rotation_from_ypr(yaw, pitch, roll)
    g = gravity_in_camera(r_wc)
    r_lc = tilt_from_gravity(g * 9.81)  # scale does not matter
    assert_allclose(r_lc @ r_lc.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r_lc) == pytest.approx(1.0)
    # Levelled frame z is up: gravity maps to world gravity.
    assert_allclose(r_lc @ g, GRAVITY_WORLD, atol=1e-12)
    # Zero yaw of the camera x axis, and R_wc = Rz(yaw) @ R_lc with yaw = heading.
    assert ypr_from_rotation(r_lc)[0] == pytest.approx(0.0, abs=1e-9)
    assert_allclose(rot_z(np.radians(yaw)) @ r_lc, r_wc, atol=1e-9)


def test_tilt_from_gravity_camera_x_vertical_falls_back() -> None:
    r_lc = tilt_from_gravity(np.array([1.0, 0.0, 0.0]))  # camera x axis points down
    assert_allclose(r_lc @ r_lc.T, np.eye(3), atol=1e-12)
    assert_allclose(r_lc @ np.array([1.0, 0.0, 0.0]), GRAVITY_WORLD, atol=1e-12)


@pytest.mark.parametrize("bad", [np.zeros(3), np.array([np.nan, 0.0, -1.0])])
def test_tilt_from_gravity_rejects_bad_vectors(bad: np.ndarray) -> None:
    with pytest.raises(ValueError):
        tilt_from_gravity(bad)
