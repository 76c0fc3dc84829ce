"""Block cyclic reduction for the survey bundle's drift chain, against dense linear algebra."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from app.positioning.calibration.blocktri import BlockTridiagonal


def _random_system(n: int, b: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A random SPD block-tridiagonal matrix: its blocks and the dense (n b, n b) matrix."""
    rng = np.random.default_rng(seed)
    diag = np.zeros((n, b, b))
    lower = np.zeros((n, b, b))
    dense = np.zeros((n * b, n * b))
    for i in range(n):
        m = rng.normal(size=(b, b))
        diag[i] = m @ m.T + 4.0 * b * np.eye(b)  # diagonally dominant: SPD
        if i:
            lower[i] = rng.normal(size=(b, b))
    for i in range(n):
        dense[i * b : (i + 1) * b, i * b : (i + 1) * b] = diag[i]
        if i:
            dense[i * b : (i + 1) * b, (i - 1) * b : i * b] = lower[i]
            dense[(i - 1) * b : i * b, i * b : (i + 1) * b] = lower[i].T
    assert np.linalg.eigvalsh(dense).min() > 0
    return diag, lower, dense


@pytest.mark.parametrize("n", [1, 2, 3, 4, 7, 8, 13, 64])
def test_solve_quadratic_and_selected_inverse_match_dense(n: int) -> None:
    """Every length (odd and even at every level of the reduction): the solve (one and many
    right-hand sides), ``c^T T^-1 c`` and the diagonal and sub-diagonal blocks of ``T^-1``."""
    b = 3
    diag, lower, dense = _random_system(n, b, seed=n)
    rng = np.random.default_rng(100 + n)
    bt = BlockTridiagonal(diag, lower)
    rhs = rng.normal(size=(n, b, 5))
    want = np.linalg.solve(dense, rhs.reshape(n * b, 5)).reshape(n, b, 5)
    assert_allclose(bt.solve(rhs), want, atol=1e-12)
    assert_allclose(bt.solve(rhs[:, :, 0]), want[:, :, 0], atol=1e-12)
    flat = rhs.reshape(n * b, 5)
    assert_allclose(bt.quadratic(rhs), flat.T @ np.linalg.solve(dense, flat), atol=1e-12)
    inv = np.linalg.inv(dense)
    d, low = bt.inverse_blocks()
    for i in range(n):
        assert_allclose(d[i], inv[i * b : (i + 1) * b, i * b : (i + 1) * b], atol=1e-12)
        if i:
            assert_allclose(low[i], inv[i * b : (i + 1) * b, (i - 1) * b : i * b], atol=1e-12)
    assert not np.any(low[0])


def test_a_long_chain_and_bad_shapes() -> None:
    """A stiff chain (a random walk's precision: neighbours nearly equal) of 5,000 blocks is
    solved to the dense answer's accuracy; wrong shapes are refused."""
    n = 5000
    a = np.exp(-0.01)
    v = 1.0 - a**2
    diag = np.repeat(((1.0 + a**2) / v * np.eye(3))[None], n, axis=0)
    diag[-1] = np.eye(3) / v
    diag[0] = np.eye(3) * (1.0 + a**2 / v)
    lower = np.repeat((-a / v * np.eye(3))[None], n, axis=0)
    bt = BlockTridiagonal(diag, lower)
    x = np.random.default_rng(0).normal(size=(n, 3))
    t_x = np.einsum("nij,nj->ni", diag, x)
    t_x[1:] += np.einsum("nij,nj->ni", lower[1:], x[:-1])
    t_x[:-1] += np.einsum("nji,nj->ni", lower[1:], x[1:])
    assert_allclose(bt.solve(t_x), x, atol=1e-8)
    with pytest.raises(ValueError, match="diag and lower"):
        BlockTridiagonal(np.zeros((0, 3, 3)), np.zeros((0, 3, 3)))
    with pytest.raises(ValueError, match="rhs"):
        bt.solve(np.zeros((n - 1, 3)))
    with pytest.raises(ValueError, match="c must be"):
        bt.quadratic(np.zeros((n, 3)))
