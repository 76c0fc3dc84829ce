"""Symmetric positive definite block-tridiagonal systems by block cyclic reduction.

The survey bundle's robot-pose drift is a Markov chain over the samples in time order, so its
part of the normal matrix is block tridiagonal (:mod:`app.positioning.calibration.bundle`).
Cyclic (odd-even) reduction eliminates every odd block against its two even neighbours, which
leaves a block-tridiagonal system half the size (the Schur complement on the even blocks, again
SPD), down to one block: ``log2(n)`` levels, each one batched matrix product over all its
blocks, so the work is O(n) numpy operations in O(log n) calls instead of a Python loop over
the samples. :meth:`BlockTridiagonal.solve` solves for many right-hand sides at once;
:meth:`BlockTridiagonal.inverse_blocks` gives the diagonal and first sub-diagonal blocks of the
inverse (a "selected inversion": the even blocks of the inverse are the inverse of the reduced
system, the odd ones follow from them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.positioning.geometry import FloatArray

__all__ = ["BlockTridiagonal"]


def _t(a: FloatArray) -> FloatArray:
    return np.swapaxes(a, -1, -2)


def _mm(a: FloatArray, x: FloatArray) -> FloatArray:
    """Batched ``a @ x`` for (n, b, b) blocks and (n, b, r) right-hand sides (einsum: numpy's
    batched matmul is slower for many small blocks)."""
    return np.asarray(np.einsum("nij,njr->nir", a, x), dtype=np.float64)


def _sym_inv(a: FloatArray) -> FloatArray:
    inv = np.asarray(np.linalg.inv(a), dtype=np.float64)
    return np.asarray(0.5 * (inv + _t(inv)), dtype=np.float64)


@dataclass(frozen=True)
class _Level:
    """One reduction step of a system of ``n`` blocks: ``d_inv`` (n // 2, b, b) the inverses of
    the odd diagonal blocks, ``lo`` (n // 2, b, b) ``T[2k+1, 2k]``, ``lr`` (n // 2, b, b)
    ``T[2k+2, 2k+1]`` (zero where block 2k+2 does not exist)."""

    n: int
    d_inv: FloatArray
    lo: FloatArray
    lr: FloatArray


class BlockTridiagonal:
    """``T`` with diagonal blocks ``diag`` (n, b, b) and sub-diagonal blocks ``lower`` (n, b, b),
    ``lower[i] = T[i, i - 1]`` (``lower[0]`` is ignored); ``T`` must be symmetric positive
    definite (the super-diagonal blocks are ``lower[i + 1]^T``)."""

    def __init__(self, diag: FloatArray, lower: FloatArray) -> None:
        d = np.asarray(diag, dtype=np.float64)
        low = np.array(lower, dtype=np.float64)
        if d.ndim != 3 or d.shape[1] != d.shape[2] or low.shape != d.shape or len(d) == 0:
            raise ValueError("diag and lower must both be (n, b, b) with n >= 1")
        low[0] = 0.0
        self.n, self.b = d.shape[0], d.shape[1]
        self._levels: list[_Level] = []
        while len(d) > 1:
            n = len(d)
            n_o, n_e = n // 2, n - n // 2
            d_inv = _sym_inv(d[1::2])
            lo = low[1::2]
            lr = np.zeros_like(lo)
            lr[: n_e - 1] = low[2::2]
            # the even blocks after eliminating the odd ones: a Schur complement, again SPD
            d_e = np.zeros((n_o + 1, self.b, self.b))
            d_e[:n_e] = d[0::2]
            d_e[:n_o] -= _t(lo) @ d_inv @ lo
            d_e[1:] -= lr @ d_inv @ _t(lr)
            low_e = np.zeros((n_e, self.b, self.b))
            low_e[1:] = -(lr @ d_inv @ lo)[: n_e - 1]
            self._levels.append(_Level(n, d_inv, lo, lr))
            d, low = d_e[:n_e], low_e
        self._top_inv = _sym_inv(d)

    def solve(self, rhs: FloatArray) -> FloatArray:
        """``T^-1 rhs`` for ``rhs`` (n, b) or (n, b, r)."""
        r = np.asarray(rhs, dtype=np.float64)
        vec = r.ndim == 2
        x = r[:, :, None] if vec else r
        if x.shape[:2] != (self.n, self.b):
            raise ValueError(f"rhs must be ({self.n}, {self.b}[, r]), got {r.shape}")
        odd_rhs: list[FloatArray] = []
        for lev in self._levels:
            n_o, n_e = lev.n // 2, lev.n - lev.n // 2
            ro = _mm(lev.d_inv, x[1::2])
            odd_rhs.append(ro)
            re = np.zeros((n_o + 1, *x.shape[1:]))
            re[:n_e] = x[0::2]
            re[:n_o] -= _mm(_t(lev.lo), ro)
            re[1:] -= _mm(lev.lr, ro)
            x = re[:n_e]
        x = _mm(self._top_inv, x)
        for lev, ro in zip(reversed(self._levels), reversed(odd_rhs), strict=True):
            n_o, n_e = lev.n // 2, lev.n - lev.n // 2
            xe = np.zeros((n_o + 1, *x.shape[1:]))
            xe[:n_e] = x
            xo = ro - _mm(lev.d_inv, _mm(lev.lo, xe[:n_o]) + _mm(_t(lev.lr), xe[1:]))
            full = np.empty((lev.n, *x.shape[1:]))
            full[0::2], full[1::2] = x, xo
            x = full
        return np.asarray(x[:, :, 0] if vec else x, dtype=np.float64)

    def quadratic(self, c: FloatArray) -> FloatArray:
        """``c^T T^-1 c`` (r, r) for ``c`` (n, b, r), by the reduction's forward half only: each
        level's odd blocks add ``c_o^T D_o^-1 c_o`` and pass ``c_e - T_eo D_o^-1 c_o`` on."""
        x = np.asarray(c, dtype=np.float64)
        if x.ndim != 3 or x.shape[:2] != (self.n, self.b):
            raise ValueError(f"c must be ({self.n}, {self.b}, r), got {x.shape}")
        r = x.shape[2]
        acc = np.zeros((r, r))
        for lev in self._levels:
            n_o, n_e = lev.n // 2, lev.n - lev.n // 2
            co = x[1::2]
            ro = _mm(lev.d_inv, co)
            acc += co.reshape(-1, r).T @ ro.reshape(-1, r)
            re = np.zeros((n_o + 1, self.b, r))
            re[:n_e] = x[0::2]
            re[:n_o] -= _mm(_t(lev.lo), ro)
            re[1:] -= _mm(lev.lr, ro)
            x = re[:n_e]
        acc += x[0].T @ self._top_inv[0] @ x[0]
        return np.asarray(0.5 * (acc + acc.T), dtype=np.float64)

    def inverse_blocks(self) -> tuple[FloatArray, FloatArray]:
        """Blocks of ``T^-1``: the diagonal (n, b, b) and the sub-diagonal (n, b, b), ``[i] =
        T^-1[i, i - 1]`` (zero at 0)."""
        b = self.b
        s_d = self._top_inv[None] if self._top_inv.ndim == 2 else self._top_inv
        s_l = np.zeros_like(s_d)
        for lev in reversed(self._levels):
            n_o, n_e = lev.n // 2, lev.n - lev.n // 2
            # the even blocks' inverse (padded with a zero block past the end)
            ed = np.zeros((n_o + 1, b, b))
            ed[:n_e] = s_d
            el = np.zeros((n_o + 1, b, b))  # el[k] = T^-1[2k, 2k - 2]
            el[:n_e] = s_l
            left = -lev.d_inv @ (lev.lo @ ed[:n_o] + _t(lev.lr) @ el[1:])  # T^-1[2k+1, 2k]
            right = -lev.d_inv @ (lev.lo @ _t(el[1:]) + _t(lev.lr) @ ed[1:])  # [2k+1, 2k+2]
            mid = lev.d_inv - (left @ _t(lev.lo) + right @ lev.lr) @ lev.d_inv
            diag = np.empty((lev.n, b, b))
            diag[0::2], diag[1::2] = s_d, 0.5 * (mid + _t(mid))
            low = np.zeros((lev.n, b, b))
            low[1::2] = left
            low[2::2] = _t(right[: n_e - 1])
            s_d, s_l = diag, low
        return np.asarray(s_d, dtype=np.float64), np.asarray(s_l, dtype=np.float64)
