"""Lamp region (ROI) detection in rolling-shutter images (background A and D).

Two detectors share one measurement step:

- :func:`detect_regions` (fast, sampling-based): threshold from a sparse sample of the image;
  scan sampled lines for ones that hold bright pixels (``stride`` along the stripes, a finer
  ``stride // 3`` across them so narrow stripes are not skipped), group neighbouring bright
  lines (with a gap tolerance across the stripes, where dark stripes interrupt a lamp), split
  every candidate recursively in 2-D (an XY cut), then refine each edge one pixel at a time at
  full resolution.
- :func:`detect_regions_reference`: full-resolution threshold + connected components, with the
  stripe pieces of one lamp merged across the dark stripes. Slower; the ground for comparison.

The centre comes from the lamp's *disc*, not its stripes: in every bright line the two ends of
the bright run are points of the disc outline (found at sub-pixel precision where the profile
crosses half the local level); an ellipse fitted to these points gives the centre, even where
dark stripes hide the disc's top or bottom.

Conventions:

- Images are ``(H, W)`` uint8 (or float) arrays indexed ``[row, col]`` = ``[v, u]``; pixel
  coordinates ``(u, v)`` with the origin at the centre of the top-left pixel; a bbox is
  ``(x, y, w, h)`` in whole pixels (first column, first row, width, height).
- ``stripes_along == "rows"``: the stripes are parallel to the image rows (the sensor lines are
  rows, the code runs down the columns, along v); ``"cols"``: parallel to the columns (a
  portrait image), the code runs along u. Internally, "cols" images are transposed so every
  step is written for row stripes.
- ``ellipse`` is ``(cu, cv, a, b, theta_rad)`` in pixels: centre, semi-axes, and the rotation
  of the ``a`` axis from +u towards +v.
- No timing here (see :mod:`app.positioning.decode`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

ImageArray = NDArray[np.uint8] | NDArray[np.floating]
Ellipse = tuple[float, float, float, float, float]
StripeAxis = Literal["rows", "cols"]
Box = tuple[int, int, int, int]  # (r0, r1, c0, c1), half-open, in the working frame


@dataclass(frozen=True)
class LampRegion:
    """One detected lamp.

    ``bbox`` ``(x, y, w, h)`` bright pixels' extent; ``center`` ``(u, v)`` sub-pixel disc centre;
    ``ellipse`` the fitted disc outline (see module conventions; ``None`` if the fit failed and
    the centre is the bbox centre); ``cut_by_border`` the bright area touches the image border;
    ``too_small`` the disc is smaller than the detector's ``min_diameter_px``; ``threshold`` and
    ``background`` the grey levels used.
    """

    bbox: tuple[int, int, int, int]
    center: tuple[float, float]
    cut_by_border: bool
    too_small: bool
    stripes_along: StripeAxis
    ellipse: Ellipse | None
    threshold: float
    background: float
    n_edge_points: int = 0

    @property
    def diameter_px(self) -> float:
        if self.ellipse is not None:
            return 2.0 * max(self.ellipse[2], self.ellipse[3])
        return float(max(self.bbox[2], self.bbox[3]))


def ellipse_chord(ellipse: Ellipse, line: float, along: StripeAxis) -> tuple[float, float] | None:
    """Ends of the chord of ``ellipse`` on image row ``v = line`` (``along="rows"``) or column
    ``u = line`` (``"cols"``): ``(lo, hi)`` in u (resp. v), or ``None`` if it misses."""
    cu, cv, a, b, th = ellipse
    if along == "cols":  # swap the roles of u and v: mirror across the diagonal
        cu, cv, th = cv, cu, np.pi / 2.0 - th
    d = line - cv
    c, s = np.cos(th), np.sin(th)
    qa = c * c / (a * a) + s * s / (b * b)
    qb = 2.0 * d * c * s * (1.0 / (a * a) - 1.0 / (b * b))
    qc = d * d * (s * s / (a * a) + c * c / (b * b)) - 1.0
    disc = qb * qb - 4.0 * qa * qc
    if disc < 0:
        return None
    r = float(np.sqrt(disc))
    return float(cu + (-qb - r) / (2 * qa)), float(cu + (-qb + r) / (2 * qa))


def image_levels(
    image: ImageArray,
    stride: int = 9,
    min_contrast: float = 30.0,
    threshold_fraction: float = 0.3,
) -> tuple[float, float, float]:
    """(background, peak, threshold) grey levels from a ``stride`` sample of the image.

    Background = 10th percentile of the samples (a lamp may fill most of a crop, so not the
    median); noise from the spread of the dark tail ((p10 - p1) / 1.05, Gaussian); peak =
    maximum of the samples (of the full image if fewer than 1000 samples: lamps may cover few
    pixels); threshold = background + max(threshold_fraction (peak - background), 12,
    8 noise). If the peak is less than ``min_contrast`` above the background there are no
    lamps: the threshold is set above the image maximum. uint8 images use a histogram (fast).
    """
    img = np.asarray(image)
    sample = img[::stride, ::stride]
    if sample.dtype == np.uint8:
        hist = np.asarray(
            cv2.calcHist([np.ascontiguousarray(sample)], [0], None, [256], [0, 256])
        ).ravel()
        cum = np.cumsum(hist)
        total = int(cum[-1])
        p1, p10 = (float(np.searchsorted(cum, q * total)) for q in (0.01, 0.10))
        peak = float(np.flatnonzero(hist)[-1])
    else:
        f = sample.astype(np.float32)
        p1, p10 = (float(v) for v in np.percentile(f, [1.0, 10.0]))
        peak = float(f.max())
    if sample.size < 1000:
        peak = float(img.max())
    bg = p10
    noise = (p10 - p1) / 1.05
    if peak - bg < min_contrast:
        return bg, peak, float(img.max()) + 1.0
    thr = bg + max(threshold_fraction * (peak - bg), 12.0, 8.0 * noise)
    return bg, peak, thr


@functools.lru_cache(maxsize=64)
def _jittered(n: int, stride: int) -> NDArray[np.intp]:
    """About ``n / stride`` sample indices in [0, n - 2), not periodic (so stripes whose period
    divides the stride cannot alias): ``stride * i`` plus an equidistributed (golden ratio)
    offset in [0, stride). Cached (read-only)."""
    i = np.arange(max((n - 2) // stride, 1))
    off = np.floor(np.mod(i * 0.6180339887498949, 1.0) * stride).astype(np.intp)
    out = np.asarray(np.clip(stride * i + off, 0, max(n - 2, 0)), dtype=np.intp)
    out.setflags(write=False)
    return out


def stripe_axis(
    image: ImageArray, threshold: float, stride: int = 9, max_points: int = 800
) -> StripeAxis:
    """Which image axis the stripes run along: compare grey-level steps to the next row and to
    the next column at (up to ``max_points``) bright pixels of a non-periodic ``stride``
    sample."""
    img = np.asarray(image)
    h, w = img.shape[:2]
    if h < 2 or w < 2:  # no neighbour to compare with: a one-line image has no stripe axis
        return "rows" if w < 2 else "cols"
    rows = _jittered(h, stride)  # in [0, h - 2]: each point is compared with the next row
    cols = _jittered(w, stride)
    base = img[rows][:, cols]
    if base.dtype == np.uint8 and threshold < 255:
        nz = cv2.findNonZero((base > threshold).view(np.uint8))
        if nz is None:
            return "rows"
        nz = nz.reshape(-1, 2)
        ci, ri = nz[:, 0].astype(np.intp), nz[:, 1].astype(np.intp)
    else:
        ri, ci = np.nonzero(base > threshold)
    if ri.size == 0:
        return "rows"
    if ri.size > max_points:
        keep = np.linspace(0, ri.size - 1, max_points).astype(np.intp)
        ri, ci = ri[keep], ci[keep]
    r, c = rows[ri], cols[ci]
    v0 = img[r, c].astype(np.float32)
    dv = np.abs(img[r + 1, c].astype(np.float32) - v0)
    du = np.abs(img[r, c + 1].astype(np.float32) - v0)
    return "rows" if float(dv.sum()) >= float(du.sum()) else "cols"


def _edge_points(
    img: NDArray[Any], box: Box, thr: float, bg: float, max_lines: int | None = None
) -> NDArray[np.float32]:
    """Sub-pixel disc outline points (N, 2) as (col, row): both ends of each bright row's run.

    In each row whose maximum exceeds ``thr``, the run above half its level (between ``bg`` and
    the row maximum) is found, and its ends are interpolated linearly to the half-level
    crossing. Ends at the image border give no point. With ``max_lines``, only that many
    bright rows (spread evenly; bright = the box's central column above ``thr``) are used.
    """
    r0, r1, c0, c1 = box
    w = img.shape[1]
    lo, hi = max(c0 - 2, 0), min(c1 + 2, w)
    if max_lines is not None and r1 - r0 > max_lines:
        centre = img[r0:r1, (c0 + c1) // 2]
        bright = np.flatnonzero(centre > thr)
        if bright.size > max_lines:
            bright = bright[np.linspace(0, bright.size - 1, max_lines).astype(np.intp)]
        if bright.size < 4:
            bright = np.linspace(0, r1 - r0 - 1, min(max_lines, r1 - r0)).astype(np.intp)
        sel = r0 + bright
        block = np.asarray(img[sel, lo:hi], dtype=np.float32)
    else:
        sel = np.arange(r0, r1)
        block = np.asarray(img[r0:r1, lo:hi], dtype=np.float32)
    if block.shape[1] < 5:
        return np.zeros((0, 2), dtype=np.float32)
    level = block.max(axis=1)
    half = 0.5 * (bg + level)
    above = block > half[:, None]
    n = block.shape[1]
    i0 = np.argmax(above, axis=1)
    i1 = n - 1 - np.argmax(above[:, ::-1], axis=1)
    rows = np.arange(block.shape[0])
    ok = (level > thr) & (i1 - i0 >= 3)
    pts: list[NDArray[np.float32]] = []
    for idx, step, at_border in ((i0, -1, lo + i0 == 0), (i1, 1, lo + i1 == w - 1)):
        good = ok & ~at_border & (idx + step >= 0) & (idx + step < n)
        r = rows[good]
        j = idx[good]
        a = block[r, j]
        b = block[r, j + step]
        den = np.where(a - b > 1e-6, a - b, np.inf)
        frac = np.clip((a - half[good]) / den, 0.0, 1.0)
        u = lo + j + step * frac
        out = np.empty((r.size, 2), dtype=np.float32)
        out[:, 0] = u
        out[:, 1] = sel[r]
        pts.append(out)
    return np.concatenate(pts, axis=0)


def _measure(
    img: NDArray[Any],
    box: Box,
    thr: float,
    bg: float,
    axis: StripeAxis,
    min_diameter_px: float,
    max_lines: int | None = None,
) -> LampRegion:
    """LampRegion (in original image coordinates) for a working-frame box (OpenCV's ellipse
    fit to the outline points of :func:`_edge_points`)."""
    h, w = img.shape
    pts = _edge_points(img, box, thr, bg, max_lines)
    ellipse: Ellipse | None = None
    if len(pts) >= 8:
        (ecx, ecy), (ew, eh), ang = cv2.fitEllipse(pts)
        if np.isfinite([ecx, ecy, ew, eh]).all() and min(ew, eh) > 1.0:
            ellipse = (float(ecx), float(ecy), ew / 2.0, eh / 2.0, float(np.radians(ang)))
    return _region(box, ellipse, len(pts), h, w, thr, bg, axis, min_diameter_px)


def _region(
    box: Sequence[float],
    fit: Sequence[float] | None,
    n_points: int,
    h: int,
    w: int,
    thr: float,
    bg: float,
    axis: StripeAxis,
    min_diameter_px: float,
) -> LampRegion:
    """LampRegion (original image coordinates) from a working-frame box and fitted ellipse
    (``None``: the centre is the box centre); wild fits (centre far outside the box) are
    dropped; the cut flag uses the box and the fitted outline."""
    r0, r1, c0, c1 = (int(v) for v in box)
    ellipse: Ellipse | None = None
    if fit is not None:
        ecx, ecy, ea, eb, eth = (float(v) for v in fit)
        span = max(r1 - r0, c1 - c0)
        if (
            all(math.isfinite(v) for v in (ecx, ecy, ea, eb, eth))
            and min(ea, eb) > 0.5
            and c0 - span <= ecx <= c1 + span
            and r0 - span <= ecy <= r1 + span
        ):
            ellipse = (ecx, ecy, ea, eb, eth)
    cut = r0 == 0 or c0 == 0 or r1 == h or c1 == w
    if ellipse is not None:
        # The disc may reach the border through a dark stripe: use the fitted outline too.
        ca, sa = math.cos(ellipse[4]), math.sin(ellipse[4])
        ext_u = math.hypot(ellipse[2] * ca, ellipse[3] * sa)
        ext_v = math.hypot(ellipse[2] * sa, ellipse[3] * ca)
        cut = cut or (
            ellipse[0] - ext_u < -1.0
            or ellipse[1] - ext_v < -1.0
            or ellipse[0] + ext_u > w
            or ellipse[1] + ext_v > h
        )
        center = (ellipse[0], ellipse[1])
        diameter = 2.0 * max(ellipse[2], ellipse[3])
    else:
        center = ((c0 + c1 - 1) / 2.0, (r0 + r1 - 1) / 2.0)
        diameter = float(max(r1 - r0, c1 - c0))
    if axis == "cols":  # back from the transposed working frame
        bbox = (r0, c0, r1 - r0, c1 - c0)
        center = (center[1], center[0])
        if ellipse is not None:
            ellipse = (ellipse[1], ellipse[0], ellipse[2], ellipse[3], math.pi / 2.0 - ellipse[4])
    else:
        bbox = (c0, r0, c1 - c0, r1 - r0)
    return LampRegion(
        bbox=bbox,
        center=(float(center[0]), float(center[1])),
        cut_by_border=bool(cut),
        too_small=bool(diameter < min_diameter_px),
        stripes_along=axis,
        ellipse=ellipse,
        threshold=thr,
        background=bg,
        n_edge_points=n_points,
    )


def _grey(image: ImageArray) -> ImageArray:
    """(H, W) grey from (H, W) or (H, W, 3) BGR."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        grey: NDArray[np.uint8] = np.asarray(cv2.cvtColor(np.asarray(img, np.uint8), code))
        return grey
    return image


def _working(image: ImageArray, axis: StripeAxis) -> NDArray[Any]:
    """The image as a row-stripe view (a transpose for ``"cols"``, no copy)."""
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError("image must be (H, W) grey")
    return img.T if axis == "cols" else img


def _starts(sorted_keys: NDArray[np.int64]) -> NDArray[np.intp]:
    """Indices where a run of equal values starts in a sorted (n,) array (n >= 1)."""
    return np.concatenate([[0], np.flatnonzero(sorted_keys[1:] != sorted_keys[:-1]) + 1])


def _components(
    mask: NDArray[np.uint8], bridge: int = 2
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Stripe pieces of a sampled 0/255 mask, as one record per (piece, sampled line): the
    piece (0..n-1), the line, and the first and last bright sample on it (4 arrays (R,),
    sorted by piece, then line). Pieces are the 8-connected components of the mask dilated by
    ``bridge`` samples across the stripes (stripes separated by a narrow space are one piece:
    fewer pieces to merge). (``cv2.connectedComponents`` labels; everything else from the
    bright samples: OpenCV's stats and ``np.nonzero`` are several times slower on these small
    masks.)"""
    nz = cv2.findNonZero(mask)
    if nz is None:
        e = np.zeros(0, dtype=np.int64)
        return e, e, e, e
    nz = nz.reshape(-1, 2)
    grown = cv2.dilate(mask, np.ones((2 * bridge + 1, 1), np.uint8)) if bridge > 0 else mask
    _, labels = cv2.connectedComponents(grown, connectivity=8, ltype=cv2.CV_16U)
    xs = nz[:, 0].astype(np.int64)
    ys = nz[:, 1].astype(np.int64)
    n_rs = mask.shape[0]
    key = (labels[ys, xs].astype(np.int64) - 1) * n_rs + ys
    order = np.argsort(key, kind="stable")  # samples are row-major: columns stay sorted
    key, xs = key[order], xs[order]
    st = _starts(key)
    ends = np.concatenate([st[1:], [key.size]]) - 1
    rec = key[st]
    piece = rec // n_rs
    return piece, rec - piece * n_rs, xs[st], xs[ends]


def _merge_groups(boxes: NDArray[np.float64], min_gap: float) -> NDArray[np.intp]:
    """Group index (n,) of each stripe piece; ``boxes`` (n, 4) half-open pixel boxes
    (r0, r1, c0, c1), rows across the stripes.

    Two boxes join when they overlap along the stripes by >= 0.3 of the narrower one and the
    gap across the stripes is at most ``max(min_gap, 0.8 x`` the wider one's width) (dark
    stripes, the quiet up to half a small lamp, interrupt a lamp) -- the criterion of the
    reference detector's merge. It is applied to the pieces, then again to the merged boxes (a
    lamp's box grows), until nothing changes; every step is a vectorised pairwise test and a
    transitive closure by boolean matrix squaring (no per-piece Python loop)."""
    group = np.arange(boxes.shape[0], dtype=np.intp)
    b = boxes
    while b.shape[0] > 1:
        r0, r1, c0, c1 = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
        wid = c1 - c0
        ov = np.minimum.outer(c1, c1) - np.maximum.outer(c0, c0)
        gap = np.maximum.outer(r0, r0) - np.minimum.outer(r1, r1)
        adj = (ov >= 0.3 * np.minimum.outer(wid, wid)) & (
            gap <= np.maximum(0.8 * np.maximum.outer(wid, wid), min_gap)
        )
        a = adj.astype(np.float32)
        cnt = int(np.count_nonzero(adj))
        while True:  # transitive closure
            a = np.minimum(a @ a, 1.0)
            c = int(np.count_nonzero(a))
            if c == cnt:
                break
            cnt = c
        lab = np.argmax(a, axis=1)  # smallest member of each component
        uniq, inv = np.unique(lab, return_inverse=True)
        if uniq.size == b.shape[0]:
            break
        group = inv[group]
        order = np.argsort(inv, kind="stable")
        starts = _starts(inv[order])
        bo = b[order]
        b = np.stack(
            [
                np.minimum.reduceat(bo[:, 0], starts),
                np.maximum.reduceat(bo[:, 1], starts),
                np.minimum.reduceat(bo[:, 2], starts),
                np.maximum.reduceat(bo[:, 3], starts),
            ],
            axis=1,
        )
    return group


def _fit_ellipses(
    pts_u: NDArray[np.float64], pts_v: NDArray[np.float64], valid: NDArray[np.bool_]
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Batched algebraic ellipse fits to outline points ``(pts_u, pts_v)`` (G, N) where
    ``valid`` (G, N).

    Least squares for the conic ``A x^2 + B xy + C y^2 + D x + E y = 1`` in coordinates
    centred on each lamp's mean point (which lies inside the disc, so the constant term cannot
    vanish; OpenCV's ``fitEllipse`` uses the same normalisation, which is less biased on the
    partial arcs of a lamp whose top or bottom is dark than ``A + C = 1``); returns (G, 5)
    ``(cu, cv, a, b, theta)`` (see module conventions) and a mask of fits that are real
    ellipses from >= 8 points."""
    w = valid.astype(np.float64)
    cnt = w.sum(axis=1)
    safe = np.maximum(cnt, 1.0)[:, None]
    mu = (pts_u * w).sum(axis=1, keepdims=True) / safe
    mv = (pts_v * w).sum(axis=1, keepdims=True) / safe
    x = (pts_u - mu) * w
    y = (pts_v - mv) * w
    scale = np.sqrt((x * x + y * y).sum(axis=1, keepdims=True) / safe) + 1e-9
    x /= scale
    y /= scale
    design = np.stack([x * x, x * y, y * y, x, y], axis=2)
    dt = design.transpose(0, 2, 1)
    ata = dt @ design
    ata += 1e-9 * np.eye(5)
    p = np.linalg.solve(ata, dt @ w[..., None])[..., 0].T
    ca, cb, cc, cd, ce = p[0], p[1], p[2], p[3], p[4]
    det = 4.0 * ca * cc - cb * cb
    ok = (cnt >= 8) & (det > 1e-12)
    det = np.where(ok, det, 1.0)
    x0 = (cb * ce - 2.0 * cc * cd) / det
    y0 = (cb * cd - 2.0 * ca * ce) / det
    f0 = ca * x0 * x0 + cb * x0 * y0 + cc * y0 * y0 + cd * x0 + ce * y0 - 1.0
    mean_l = 0.5 * (ca + cc)
    half_diff = np.hypot(0.5 * (ca - cc), 0.5 * cb)
    lam_hi, lam_lo = mean_l + half_diff, mean_l - half_diff  # of [[A, B/2], [B/2, C]]
    ok &= (f0 < 0) & (lam_lo > 1e-12)
    neg = np.where(ok, -f0, 1.0)
    s = scale[:, 0]
    out = np.empty((pts_u.shape[0], 5))
    out[:, 0] = mu[:, 0] + x0 * s
    out[:, 1] = mv[:, 0] + y0 * s
    out[:, 2] = np.sqrt(neg / np.maximum(lam_hi, 1e-12)) * s  # along theta (larger eigenvalue)
    out[:, 3] = np.sqrt(neg / np.maximum(lam_lo, 1e-12)) * s
    out[:, 4] = 0.5 * np.arctan2(cb, ca - cc)
    return out, ok & np.isfinite(out).all(axis=1)


def detect_regions(
    image: ImageArray,
    *,
    stride: int = 9,
    threshold: float | None = None,
    stripes_along: StripeAxis | None = None,
    min_diameter_px: float = 16.0,
    min_bright_px: int = 2,
    threshold_fraction: float = 0.3,
    edge_lines: int = 16,
) -> list[LampRegion]:
    """Sampling-based lamp detection; returns regions sorted by (v, u) of their centres.

    ``image`` (H, W) (or (H, W, 3) BGR). ``threshold`` / ``stripes_along`` default to
    :func:`image_levels` and :func:`stripe_axis`. Groups with fewer than ``min_bright_px``
    bright samples are noise. The disc centre is fitted to the outline points of at most
    ``edge_lines`` bright sampled lines per lamp.

    Steps (rows = across the stripes, in the working frame): a sampled mask (every ``stride``
    column, every ``stride // 3`` row, so narrow stripes are not skipped); its 8-connected
    components are stripe pieces, merged into lamps by :func:`_merge_groups`; per lamp and
    bright sampled line, the first / last bright sample bound the chord's ends, which are found
    at full resolution in a short window there (the first pixel above the threshold for the
    bbox, the sub-pixel half-level crossing for the outline); the rows between the first (last)
    bright sampled line and the one before (after) it are checked at full resolution for the
    bbox; all ellipses are fitted at once (:func:`_fit_ellipses`). No per-lamp Python loop
    except building the results.
    """
    image = _grey(image)
    bg, _, thr_auto = image_levels(image, stride, threshold_fraction=threshold_fraction)
    thr = thr_auto if threshold is None else float(threshold)
    if thr > 255 and np.asarray(image).dtype == np.uint8:
        return []
    axis = stripes_along or stripe_axis(image, thr, stride)
    img = _working(image, axis)
    h, w = img.shape
    s_c = max(stride, 1)  # along the stripes
    s_r = max(stride // 3, 1)  # across the stripes
    sample = img[::s_r, ::s_c]
    if sample.dtype == np.uint8:
        mask = np.asarray(cv2.compare(sample, np.array([float(thr)]), cv2.CMP_GT), dtype=np.uint8)
    else:
        mask = np.ascontiguousarray(sample > thr).view(np.uint8)
    piece, line_row, cf, cl = _components(mask, bridge=3)
    if piece.size == 0:
        return []
    ps = _starts(piece)
    pe = np.concatenate([ps[1:], [piece.size]])
    boxes = np.empty((ps.size, 4))
    boxes[:, 0] = line_row[ps] * s_r
    boxes[:, 1] = (line_row[pe - 1] + 1) * s_r
    boxes[:, 2] = np.minimum.reduceat(cf, ps) * s_c
    boxes[:, 3] = (np.maximum.reduceat(cl, ps) + 1) * s_c
    n_samples = np.add.reduceat(cl - cf + 1, ps)  # an upper bound of the bright samples
    piece_group = _merge_groups(boxes, min_gap=2.0 * s_r)
    n_groups = int(piece_group.max()) + 1
    keep = np.bincount(piece_group, weights=n_samples, minlength=n_groups) >= max(min_bright_px, 1)
    if not keep.any():
        return []
    grp = (np.cumsum(keep) - 1)[piece_group[piece]]  # groups renumbered 0..G-1
    if not keep.all():
        sel = keep[piece_group[piece]]
        grp, line_row, cf, cl = grp[sel], line_row[sel], cf[sel], cl[sel]
    n_g = int(keep.sum())
    # Per (group, sampled line): first and last bright sample.
    n_rs = mask.shape[0]
    key = grp * n_rs + line_row
    if n_g < ps.size:  # pieces were merged: combine their records line by line
        order = np.argsort(key, kind="stable")
        key = key[order]
        st = _starts(key)
        cf = np.minimum.reduceat(cf[order], st)
        cl = np.maximum.reduceat(cl[order], st)
        key = key[st]
    line_grp = key // n_rs
    line_row = key - line_grp * n_rs
    per = np.bincount(line_grp, minlength=n_g)
    off = np.concatenate([[0], np.cumsum(per)[:-1]])
    # Up to ``edge_lines`` lines per group, spread evenly: (G, m).
    m = max(int(edge_lines), 4)
    k = np.arange(m)
    take = np.minimum(per, m)
    pick_ok = k[None, :] < take[:, None]
    idx = off[:, None] + ((k[None, :] + 0.5) * (per / take)[:, None]).astype(np.intp)
    idx = np.where(pick_ok, idx, off[:, None])
    rows = line_row[idx] * s_r
    lw = 2 * s_c + 2
    ar = np.arange(lw)
    cols = np.empty((n_g, m, 2, lw), dtype=np.intp)  # windows, from outside the disc inwards
    cols[:, :, 0] = (cf[idx] - 1)[..., None] * s_c + ar
    cols[:, :, 1] = (cl[idx] + 1)[..., None] * s_c - ar
    np.clip(cols, 0, w - 1, out=cols)
    vals = img[rows[..., None, None], cols]
    level = vals.max(axis=3).astype(np.float32)
    half = 0.5 * (np.float32(bg) + level)
    j = np.argmax(vals > half[..., None], axis=3)[..., None]
    jm = np.maximum(j - 1, 0)
    v1 = np.take_along_axis(vals, j, 3)[..., 0].astype(np.float32)
    v0 = np.take_along_axis(vals, jm, 3)[..., 0].astype(np.float32)
    u1 = np.take_along_axis(cols, j, 3)[..., 0]
    u0 = np.take_along_axis(cols, jm, 3)[..., 0]
    frac = np.clip((half - v0) / np.maximum(v1 - v0, np.float32(1e-6)), 0.0, 1.0)
    edge_u = u0 + (u1 - u0) * frac
    ok = pick_ok[..., None] & (j[..., 0] > 0) & (u1 != u0) & (level > thr)
    ell, ell_ok = _fit_ellipses(
        edge_u.reshape(n_g, 2 * m),
        np.repeat(rows, 2, axis=1).astype(np.float64),
        ok.reshape(n_g, 2 * m),
    )
    n_pts = ok.reshape(n_g, -1).sum(axis=1)
    # Bbox along the stripes: first / last pixel above the threshold in the windows.
    bright = vals > thr
    ub = np.take_along_axis(cols, np.argmax(bright, axis=3)[..., None], 3)[..., 0]
    has = bright.any(axis=3) & pick_ok[..., None]
    bc0 = np.where(has[..., 0], ub[..., 0], w).min(axis=1)
    bc1 = np.where(has[..., 1], ub[..., 1], -1).max(axis=1) + 1
    # Bbox across the stripes: the rows between the first (last) bright sampled line and the
    # sampled line before (after) it, over that line's chord.
    g_first, g_last = off, off + per - 1
    r_top, r_bot = line_row[g_first] * s_r, line_row[g_last] * s_r + 1
    if s_r > 1:
        gi = np.concatenate([g_first, g_last])
        dk = np.arange(1, s_r)
        rr = np.concatenate([r_top[:, None] - dk, r_bot[:, None] - 1 + dk])  # (2G, s_r - 1)
        span = int((cl[gi] - cf[gi]).max() + 2) * s_c + 1
        c_all = (cf[gi] - 1)[:, None] * s_c + np.arange(span)
        c_ok = c_all <= ((cl[gi] + 1) * s_c)[:, None]
        v = img[np.clip(rr, 0, h - 1)[:, :, None], np.clip(c_all, 0, w - 1)[:, None, :]]
        lit = ((v > thr) & c_ok[:, None, :]).any(axis=2) & (rr >= 0) & (rr < h)
        far = np.where(lit, dk, 0).max(axis=1)
        r_top = r_top - far[:n_g]
        r_bot = r_bot + far[n_g:]
    bad_c = bc0 >= bc1
    bc0 = np.where(bad_c, cf[g_first] * s_c, bc0)
    bc1 = np.where(bad_c, cl[g_first] * s_c + 1, bc1)
    return _regions(
        np.stack([r_top, r_bot, bc0, bc1], axis=1), ell, ell_ok, n_pts, h, w, thr, bg, axis,
        min_diameter_px,
    )  # fmt: skip


def _regions(
    boxes: NDArray[np.int64],
    ell: NDArray[np.float64],
    ell_ok: NDArray[np.bool_],
    n_pts: NDArray[np.int64],
    h: int,
    w: int,
    thr: float,
    bg: float,
    axis: StripeAxis,
    min_diameter_px: float,
) -> list[LampRegion]:
    """Vectorised :func:`_region` for G lamps: ``boxes`` (G, 4) working-frame (r0, r1, c0,
    c1), ellipses (G, 5) with their validity (G,), outline point counts (G,); sorted by
    (v, u) of the centres."""
    r0, r1, c0, c1 = (boxes[:, i].astype(np.float64) for i in range(4))
    cu, cv, ea, eb, th = (ell[:, i] for i in range(5))
    span = np.maximum(r1 - r0, c1 - c0)
    ok = (
        ell_ok
        & (np.minimum(ea, eb) > 0.5)
        & (cu >= c0 - span) & (cu <= c1 + span) & (cv >= r0 - span) & (cv <= r1 + span)
    )  # fmt: skip
    ca, sa = np.cos(th), np.sin(th)
    ext_u, ext_v = np.hypot(ea * ca, eb * sa), np.hypot(ea * sa, eb * ca)
    # A plausible disc: its extent along the stripes (well measured: the bright lines' ends)
    # matches the box's, and it is not much longer across them than along (a tilted disc's
    # image is a mild ellipse; dark stripes may hide its top or bottom, never widen it).
    half_w = 0.5 * (c1 - c0)
    ok &= (np.abs(ext_u - half_w) <= 0.25 * half_w + 2.0) & (ext_v <= 1.4 * half_w + 2.0)
    ok &= ext_v >= 0.55 * half_w - 2.0  # not a flat cap (e.g. the bright top of a cut lamp)
    cut = (r0 == 0) | (c0 == 0) | (r1 == h) | (c1 == w)
    # Without a plausible outline the disc may run out of the image across the stripes
    # through dark stripes: near that border, call it cut (its centre is unreliable).
    cut |= ~ok & ((r0 < c1 - c0) | (h - r1 < c1 - c0))
    cut |= ok & ((cu - ext_u < -1.0) | (cv - ext_v < -1.0) | (cu + ext_u > w) | (cv + ext_v > h))
    ccu = np.where(ok, cu, 0.5 * (c0 + c1 - 1))
    ccv = np.where(ok, cv, 0.5 * (r0 + r1 - 1))
    small = np.where(ok, 2.0 * np.maximum(ea, eb), span) < min_diameter_px
    if axis == "cols":  # back from the transposed working frame
        bb = np.stack([boxes[:, 0], boxes[:, 2], boxes[:, 1] - boxes[:, 0],
                       boxes[:, 3] - boxes[:, 2]], axis=1)  # fmt: skip
        centres = np.stack([ccv, ccu], axis=1)
        ells = np.stack([cv, cu, ea, eb, np.pi / 2.0 - th], axis=1)
    else:
        bb = np.stack([boxes[:, 2], boxes[:, 0], boxes[:, 3] - boxes[:, 2],
                       boxes[:, 1] - boxes[:, 0]], axis=1)  # fmt: skip
        centres = np.stack([ccu, ccv], axis=1)
        ells = ell
    bb_l, c_l, e_l = bb.astype(np.int64).tolist(), centres.tolist(), ells.tolist()
    ok_l, cut_l, small_l, n_l = ok.tolist(), cut.tolist(), small.tolist(), n_pts.tolist()
    regions = [
        LampRegion(
            bbox=(bb_l[g][0], bb_l[g][1], bb_l[g][2], bb_l[g][3]),
            center=(c_l[g][0], c_l[g][1]),
            cut_by_border=cut_l[g],
            too_small=small_l[g],
            stripes_along=axis,
            ellipse=(e_l[g][0], e_l[g][1], e_l[g][2], e_l[g][3], e_l[g][4]) if ok_l[g] else None,
            threshold=thr,
            background=bg,
            n_edge_points=n_l[g],
        )
        for g in range(len(bb_l))
    ]
    return sorted(regions, key=lambda r: (r.center[1], r.center[0]))


def _merge_boxes(boxes: Sequence[Box]) -> list[Box]:
    """Merge stripe pieces: boxes overlapping along the stripes (columns), close across."""
    cur = list(boxes)
    changed = True
    while changed:
        changed = False
        out: list[Box] = []
        while cur:
            a = cur.pop()
            merged = True
            while merged:
                merged = False
                for i, b in enumerate(cur):
                    ov = min(a[3], b[3]) - max(a[2], b[2])
                    small = min(a[3] - a[2], b[3] - b[2])
                    gap = max(a[0], b[0]) - min(a[1], b[1])
                    reach = max(2.0, 0.8 * max(a[3] - a[2], b[3] - b[2]))
                    if ov >= 0.3 * small and gap <= reach:
                        a = (min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3]))
                        cur.pop(i)
                        merged = changed = True
                        break
            out.append(a)
        cur = out
    return cur


def detect_regions_reference(
    image: ImageArray,
    *,
    threshold: float | None = None,
    stripes_along: StripeAxis | None = None,
    min_diameter_px: float = 16.0,
    min_area_px: int = 4,
    threshold_fraction: float = 0.3,
) -> list[LampRegion]:
    """Full-resolution detector: threshold, opening against speckle, connected components,
    stripe pieces merged across dark stripes. Same output as :func:`detect_regions`."""
    image = _grey(image)
    bg, _, thr_auto = image_levels(image, threshold_fraction=threshold_fraction)
    thr = thr_auto if threshold is None else float(threshold)
    axis = stripes_along or stripe_axis(image, thr)
    img = _working(image, axis)
    mask = (img > thr).astype(np.uint8)
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    boxes: list[Box] = []
    for i in range(1, n):
        x, y, w, h, area = (int(v) for v in stats[i])
        if area >= min_area_px:
            boxes.append((y, y + h, x, x + w))
    regions = [_measure(img, b, thr, bg, axis, min_diameter_px) for b in _merge_boxes(boxes)]
    return sorted(regions, key=lambda r: (r.center[1], r.center[0]))
