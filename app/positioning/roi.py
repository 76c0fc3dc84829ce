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
        hist = np.bincount(sample.ravel(), minlength=256)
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


def _jittered(n: int, stride: int) -> NDArray[np.intp]:
    """About ``n / stride`` sample indices in [0, n - 2), not periodic (so stripes whose period
    divides the stride cannot alias): ``stride * i`` plus an equidistributed (golden ratio)
    offset in [0, stride)."""
    i = np.arange(max((n - 2) // stride, 1))
    off = np.floor(np.mod(i * 0.6180339887498949, 1.0) * stride).astype(np.intp)
    return np.asarray(np.clip(stride * i + off, 0, max(n - 2, 0)), dtype=np.intp)


def stripe_axis(
    image: ImageArray, threshold: float, stride: int = 9, max_points: int = 4000
) -> StripeAxis:
    """Which image axis the stripes run along: compare grey-level steps to the next row and to
    the next column at (up to ``max_points``) bright pixels of a non-periodic ``stride``
    sample."""
    img = np.asarray(image)
    h, w = img.shape[:2]
    rows = _jittered(h, stride)
    cols = _jittered(w, stride)
    base = img[np.ix_(rows, cols)]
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


def _groups(flags: NDArray[np.bool_], gap: int) -> list[tuple[int, int]]:
    """Half-open runs of True in ``flags`` (1-D), joining runs separated by <= ``gap`` False."""
    idx = np.flatnonzero(flags)
    if idx.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(idx) > gap + 1)
    starts = np.concatenate([[idx[0]], idx[breaks + 1]])
    ends = np.concatenate([idx[breaks], [idx[-1]]]) + 1
    return [(int(a), int(b)) for a, b in zip(starts, ends, strict=True)]


def _xy_cut(mask: NDArray[np.bool_], box: Box, ratio: float, depth: int = 0) -> list[Box]:
    """Split ``box`` of a sampled mask into lamp candidates (rows = across the stripes).

    ``ratio`` = column stride / row stride, to convert a width in column samples to rows.
    """
    r0, r1, c0, c1 = box
    sub = mask[r0:r1, c0:c1]
    out: list[Box] = []
    for ca, cb in _groups(np.asarray(sub.any(axis=0)), gap=1):
        # Across the stripes, dark stripes (a quiet is up to half a small lamp) leave gaps:
        # tolerate up to 0.8 of the lamp's width.
        width = cb - ca
        for ra, rb in _groups(
            np.asarray(sub[:, ca:cb].any(axis=1)), gap=max(2, int(0.8 * width * ratio))
        ):
            out.append((r0 + ra, r0 + rb, c0 + ca, c0 + cb))
    if (len(out) == 1 and out[0] == box) or depth >= 6:
        return out
    result: list[Box] = []
    for b in out:
        result.extend(_xy_cut(mask, b, ratio, depth + 1))
    return result


def _refine(img: NDArray[Any], thr: float, box_px: Box, step: int = 9) -> Box:
    """Exact half-open pixel box of the bright pixels from a sampled one: one full-resolution
    look at the box widened by ``step`` on every side (widened again, on a side whose outer
    line is still bright)."""
    h, w = img.shape
    r0, r1, c0, c1 = box_px
    pad = [max(int(step), 1)] * 4  # top, bottom, left, right
    for _ in range(8):
        ra, rb = max(r0 - pad[0], 0), min(r1 + pad[1], h)
        ca, cb = max(c0 - pad[2], 0), min(c1 + pad[3], w)
        bright = img[ra:rb, ca:cb] > thr
        rows: NDArray[np.bool_] = np.asarray(bright.any(axis=1))
        cols: NDArray[np.bool_] = np.asarray(bright.any(axis=0))
        if not rows.any():
            return r0, r1, c0, c1
        grow = False
        for i, (edge, limit) in enumerate(
            ((rows[0], ra > 0), (rows[-1], rb < h), (cols[0], ca > 0), (cols[-1], cb < w))
        ):
            if edge and limit:
                pad[i] *= 2
                grow = True
        if not grow:
            break
    nr0 = ra + int(np.argmax(rows))
    nr1 = rb - int(np.argmax(rows[::-1]))
    nc0 = ca + int(np.argmax(cols))
    nc1 = cb - int(np.argmax(cols[::-1]))
    return nr0, nr1, nc0, nc1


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
    """LampRegion (in original image coordinates) for a working-frame box."""
    h, w = img.shape
    r0, r1, c0, c1 = box
    pts = _edge_points(img, box, thr, bg, max_lines)
    ellipse: Ellipse | None = None
    if len(pts) >= 8:
        (ecx, ecy), (ew, eh), ang = cv2.fitEllipse(pts)
        if np.isfinite([ecx, ecy, ew, eh]).all() and min(ew, eh) > 1.0:
            ellipse = (float(ecx), float(ecy), ew / 2.0, eh / 2.0, float(np.radians(ang)))
            # Reject wild fits (e.g. from a one-sided arc): the centre must lie near the box.
            span = max(r1 - r0, c1 - c0)
            if not (c0 - span <= ecx <= c1 + span and r0 - span <= ecy <= r1 + span):
                ellipse = None
    cut = r0 == 0 or c0 == 0 or r1 == h or c1 == w
    if ellipse is not None:
        # The disc may reach the border through a dark stripe: use the fitted outline too.
        ca, sa = np.cos(ellipse[4]), np.sin(ellipse[4])
        ext_u = float(np.hypot(ellipse[2] * ca, ellipse[3] * sa))
        ext_v = float(np.hypot(ellipse[2] * sa, ellipse[3] * ca))
        cut = cut or bool(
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
            ellipse = (ellipse[1], ellipse[0], ellipse[2], ellipse[3], np.pi / 2.0 - ellipse[4])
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
        n_edge_points=len(pts),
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


def detect_regions(
    image: ImageArray,
    *,
    stride: int = 9,
    threshold: float | None = None,
    stripes_along: StripeAxis | None = None,
    min_diameter_px: float = 16.0,
    min_bright_px: int = 2,
    threshold_fraction: float = 0.3,
    edge_lines: int | None = 48,
) -> list[LampRegion]:
    """Sampling-based lamp detection; returns regions sorted by (v, u) of their centres.

    ``image`` (H, W) (or (H, W, 3) BGR). ``threshold`` / ``stripes_along`` default to
    :func:`image_levels` and :func:`stripe_axis`. Candidates with fewer than ``min_bright_px``
    bright samples are noise. The disc centre is fitted to the outline points of at most
    ``edge_lines`` bright lines per lamp (None: every line).
    """
    image = _grey(image)
    bg, _, thr_auto = image_levels(image, stride, threshold_fraction=threshold_fraction)
    thr = thr_auto if threshold is None else float(threshold)
    if thr > 255 and np.asarray(image).dtype == np.uint8:
        return []
    axis = stripes_along or stripe_axis(image, thr, stride)
    img = _working(image, axis)
    s_c = max(stride, 1)  # along the stripes
    s_r = max(stride // 3, 1)  # across the stripes
    mask = img[::s_r, ::s_c] > thr
    boxes = _xy_cut(mask, (0, mask.shape[0], 0, mask.shape[1]), s_c / s_r)
    regions: list[LampRegion] = []
    seen: list[Box] = []
    for r0, r1, c0, c1 in boxes:
        if int(mask[r0:r1, c0:c1].sum()) < min_bright_px:
            continue
        px = _refine(
            img, thr, (r0 * s_r, (r1 - 1) * s_r + 1, c0 * s_c, (c1 - 1) * s_c + 1), s_c
        )
        if px in seen:
            continue
        seen.append(px)
        regions.append(_measure(img, px, thr, bg, axis, min_diameter_px, edge_lines))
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
