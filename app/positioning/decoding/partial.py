"""Partial views of one lamp accumulated over frames: the registry's evidence of each view,
combined, decides what no single view can.

A lamp that never shows a whole code period in one frame (small, far, cut by the border) is
seen again frame after frame as the camera moves, each view covering another part of the code
at an unknown phase (frame timestamps cannot relate the phases). Each view's evidence
(:class:`PartialView`, made by :meth:`app.positioning.decoding.registry.RegistryDecoder.
partial_view`) is, for every registry candidate, its best normalised correlation ``rho`` with
the view at the candidate's own best phase (and the view's best blur kernels, both reading
directions), and the same for the UIDs *outside* the registry that fit the view best (the
open set: the ``n`` best of those its outsider search scored, and ``floor``, the rho that
every outsider it did not keep stays below).

:func:`combine_views` sums each UID's log residual ``log(1 - rho^2)`` over the views (the
views' residual ratios multiply; one view gives the single-view rule's ratio) and applies the
decision rule to the sums: the best candidate ``c1`` must beat the best other candidate by
``min_ratio`` and every outsider by ``open_ratio`` (an outsider a view did not keep counts
there with that view's ``floor``: an upper bound of its fit, so the check errs towards
refusing), fit each view with ``rho >= min_rho``, from at least ``min_views`` views. Phases
are free per view and per UID (nothing relates them), so a UID whose code matches each view
somewhere counts as fitting: this costs decisions, never adds one.

Pure numpy; the tracker (:mod:`app.positioning.decoding.tracking`) keeps at most
``max_views`` views a lamp.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True, eq=False)
class PartialView:
    """The registry's evidence of one partial view of a lamp (module doc).

    ``cands`` the registry's UIDs (sorted), ``rho`` (U,) each one's best fit; ``out_uids``
    (M,) UIDs outside the registry (indices, best first) with their fit ``out_rho`` (M,);
    ``floor`` the fit every other outsider stays below (1.0: unknown); ``seen_tau`` the tau
    the view spans; ``best`` its best candidate's index in ``cands``, ``reversed_`` read
    backwards, ``tau_lines`` the narrow element in lines."""

    cands: tuple[str, ...]
    rho: NDArray[np.float32]
    out_uids: NDArray[np.int16]
    out_rho: NDArray[np.float32]
    floor: float
    seen_tau: float
    best: int
    reversed_: bool
    tau_lines: float
    #: the fit (M,) of any UIDs (indices) to this view at its best kernel, both directions
    #: (the decoder's scoring bound to the view), for :func:`combine_views` to score the
    #: outsiders that other views kept
    rescore: Callable[[NDArray[np.int64]], NDArray[np.float64]] | None = None
    #: the UIDs (indices) whose code matches a UID's over the tau this view sees, at that
    #: UID's best phase here (:func:`app.positioning.decoding.registry.partial_lookalikes`;
    #: None: the view sees no whole tau)
    lookalikes: Callable[[int], NDArray[np.intp] | None] | None = None


@dataclass(frozen=True)
class ViewRule:
    """The decision rule on combined views (module doc)."""

    min_ratio: float = 2.0
    open_ratio: float = 1.5
    min_rho: float = 0.5
    min_views: int = 2
    max_views: int = 6
    pool_new: int = 64  # outsiders a view adds to the lamp's pool (its best)
    pool_max: int = 128
    floor_check: bool = True  # an outsider in no pool counts as fitting like the last one in
    lookalikes_max: int = 256  # outsiders matching the best candidate over every view


@dataclass(frozen=True)
class ViewsDecision:
    """:func:`combine_views`'s outcome: ``uid`` the firm identity (None: not decided),
    ``best_uid`` the best candidate, its residual ratios over the best other candidate
    (``ratio``) and the best outsider (``open_ratio``), ``views`` combined, and
    ``confidence`` (``log(ratio) / log(4)``, clipped to [0, 1], 0 when not decided)."""

    uid: str | None
    best_uid: str | None
    ratio: float
    open_ratio: float
    views: int
    confidence: float = 0.0
    reasons: tuple[str, ...] = field(default=())


_EPS = 1e-6


def _log_residual(rho: NDArray[np.float32] | NDArray[np.float64] | float) -> NDArray[np.float64]:
    r = np.clip(np.asarray(rho, dtype=np.float64), 0.0, 1.0)
    return np.asarray(np.log(np.maximum(1.0 - r * r, _EPS)), dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Views:
    """A lamp's partial views (at most ``rule.max_views``, the latest) and its pool of
    outsiders: the UIDs outside the registry that fit its views best (at most
    ``rule.pool_max``), each scored exactly on every view (``pool_rho`` (P, V)). A view's
    outsider search orders the 10,000 UIDs by a phase-free measure that is no bound for a
    partial view (a lamp missing from the registry fitted 4 of 8 views best and was not among
    the outsiders those scored), so an outsider one view keeps is scored on all of them."""

    views: tuple[PartialView, ...] = ()
    pool: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    pool_rho: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 0)))

    def add(self, view: PartialView, rule: ViewRule) -> Views:
        """These views with ``view`` (those of another registry dropped)."""
        keep = [i for i, v in enumerate(self.views) if v.cands == view.cands]
        keep = keep[-(rule.max_views - 1) :] if rule.max_views > 1 else []
        views = tuple(self.views[i] for i in keep)
        rho = self.pool_rho[:, keep] if self.pool.size else np.zeros((0, len(keep)))
        pool = self.pool
        col = _fit(view, pool)
        new = view.out_uids[: rule.pool_new].astype(np.int64)
        new = new[~np.isin(new, pool)]
        rows = np.zeros((new.size, len(views) + 1))
        if new.size:
            for j, v in enumerate(views):
                rows[:, j] = _fit(v, new)
            rows[:, -1] = _fit(view, new)
        pool = np.concatenate([pool, new])
        rho = np.vstack([np.column_stack([rho, col]), rows]) if pool.size else np.zeros((0, 1))
        if pool.size > rule.pool_max:
            best = np.argsort(_log_residual(rho).sum(axis=1))[: rule.pool_max]
            pool, rho = pool[best], rho[best]
        return Views((*views, view), pool, rho)


def _fit(view: PartialView, uids: NDArray[np.int64]) -> NDArray[np.float64]:
    if uids.size == 0:
        return np.zeros(0)
    if view.rescore is None:  # no scoring bound to the view: its floor (or what it kept)
        out = np.full(uids.size, view.floor, dtype=np.float64)
        pos = {int(u): float(r) for u, r in zip(view.out_uids, view.out_rho, strict=True)}
        return np.array([pos.get(int(u), f) for u, f in zip(uids, out, strict=True)])
    return np.asarray(view.rescore(uids), dtype=np.float64)


def _lookalikes_of_all(
    views: Sequence[PartialView], uid: int, cands: tuple[str, ...], rule: ViewRule
) -> NDArray[np.int64] | None:
    """The UIDs outside ``cands`` that match ``uid``'s code over every view (their
    intersection); None if more than ``rule.lookalikes_max`` (or a view sees no whole tau)."""
    inter: NDArray[np.int64] | None = None
    for v in views:
        if v.lookalikes is None:
            continue
        got = v.lookalikes(uid)
        if got is None:
            return None
        g = np.asarray(got, dtype=np.int64)
        inter = g if inter is None else np.intersect1d(inter, g, assume_unique=True)
        if inter.size == 0:
            return inter
    if inter is None:
        return np.zeros(0, dtype=np.int64)
    inside = np.fromiter((int(c) for c in cands), dtype=np.int64, count=len(cands))
    out = np.setdiff1d(inter, np.append(inside, uid), assume_unique=False)
    return out if out.size <= rule.lookalikes_max else None


def combine_views(
    views: Sequence[PartialView] | Views, rule: ViewRule = ViewRule()
) -> ViewsDecision:
    """The decision on the views (module doc) of one lamp; views of another registry than the
    last one's are left out. Given a plain sequence, its pool of outsiders is built here."""
    if not isinstance(views, Views):
        acc = Views()
        for v in views:
            acc = acc.add(v, rule)
        views = acc
    if not views.views:
        return ViewsDecision(None, None, 0.0, 0.0, 0, reasons=("no views",))
    vs = views.views
    cands = vs[-1].cands
    n = len(vs)
    if not cands:
        return ViewsDecision(None, None, 0.0, 0.0, 0, reasons=("no views",))
    res = np.zeros(len(cands))
    for v in vs:
        res += _log_residual(v.rho)
    order = np.argsort(res)
    c1 = int(order[0])
    second = float(res[order[1]]) if order.size > 1 else 0.0
    ratio = math.exp(min(second - float(res[c1]), 50.0))
    # an outsider in no view's ``pool_new`` best: as if it fitted each view like its
    # ``pool_new``-th best outsider
    floors = []
    for v in vs:
        k = min(rule.pool_new, v.out_rho.size) - 1
        floors.append(float(v.out_rho[k]) if k >= 0 and v.out_rho.size >= rule.pool_new
                      else (v.floor if k < 0 else float(v.out_rho[k])))  # fmt: skip
    best_out = float(_log_residual(np.array(floors)).sum()) if rule.floor_check else math.inf
    if views.pool.size:
        best_out = min(best_out, float(_log_residual(views.pool_rho).sum(axis=1).min()))
    open_ratio = math.exp(min(best_out - float(res[c1]), 50.0))
    reasons: list[str] = []
    if ratio >= rule.min_ratio and open_ratio >= rule.open_ratio and n >= rule.min_views:
        # the outsiders whose code matches the best candidate's over what every view sees
        # (at its phase there): none of the views can tell them from it, whatever the pool
        # and the floors say (a lamp missing from the registry is one of them)
        same = _lookalikes_of_all(vs, int(cands[c1]), cands, rule)
        if same is None:
            reasons.append("lookalikes over every view: too many")
        elif same.size:
            fits = np.zeros(same.size)
            for v in vs:
                fits += _log_residual(_fit(v, same))
            best_out = min(best_out, float(fits.min()))
            open_ratio = math.exp(min(best_out - float(res[c1]), 50.0))
    if n < rule.min_views:
        reasons.append(f"{n} view(s) < {rule.min_views}")
    if ratio < rule.min_ratio:
        reasons.append(f"ratio {ratio:.2f} < {rule.min_ratio}")
    if open_ratio < rule.open_ratio:
        reasons.append(f"open ratio {open_ratio:.2f} < {rule.open_ratio}")
    low = min(float(v.rho[c1]) for v in vs)
    if low < rule.min_rho:
        reasons.append(f"rho {low:.2f} < {rule.min_rho}")
    ok = not reasons
    conf = min(max(math.log(max(ratio, 1e-12)) / math.log(4.0), 0.0), 1.0) if ok else 0.0
    return ViewsDecision(
        cands[c1] if ok else None, cands[c1], ratio, open_ratio, n, conf, tuple(reasons)
    )
