"""Linear algebra on the tiny matrices of the per-fix path (2 x 2 to 9 x 9).

``numpy.linalg`` spends a few microseconds per call on dispatch, type checks and error-state
handling, which for a 6 x 6 solve is most of its cost; OpenCV's routines do the same work
in about a third of the time. Every pose solve and every tracker update calls these a dozen
times, so they are worth their own functions. Results match ``numpy.linalg`` to rounding;
where OpenCV reports a (near-)singular matrix, numpy decides, so edge cases behave as before.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def solve(a: FloatArray, b: FloatArray) -> FloatArray:
    """``x`` with ``a @ x = b`` for a square ``a`` (n, n) and ``b`` (n,); float64.

    Raises ``numpy.linalg.LinAlgError`` for a singular ``a``, like ``numpy.linalg.solve``.
    """
    ok, x = cv2.solve(a, b.reshape(-1, 1), flags=cv2.DECOMP_LU)
    if not ok:
        return np.asarray(np.linalg.solve(a, b), dtype=np.float64)
    return np.asarray(x, dtype=np.float64).reshape(-1)


def inv(a: FloatArray) -> FloatArray:
    """Inverse of a square ``a``; raises ``numpy.linalg.LinAlgError`` when singular."""
    ok, out = cv2.invert(a, flags=cv2.DECOMP_LU)
    if not ok:
        return np.asarray(np.linalg.inv(a), dtype=np.float64)
    return np.asarray(out, dtype=np.float64)


def eigh(a: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Eigenvalues (ascending) and eigenvectors (columns) of a symmetric ``a``, like
    ``numpy.linalg.eigh``."""
    ok, vals, vecs = cv2.eigen(a)
    if not ok:
        w, v = np.linalg.eigh(a)
        return np.asarray(w, dtype=np.float64), np.asarray(v, dtype=np.float64)
    # OpenCV: descending values, vectors as rows.
    w = np.asarray(vals, dtype=np.float64).reshape(-1)[::-1]
    return w, np.asarray(vecs, dtype=np.float64)[::-1].T
