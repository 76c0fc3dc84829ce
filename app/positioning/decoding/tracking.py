"""Lamps followed from frame to frame of one camera, so that a lamp decoded once is not
decoded again in every frame.

Decoding is the costly part of a frame (ROI about 1 ms, the decoders 2-20 ms a lamp), and a
lamp's identity does not change between frames. Each lamp's next centre is predicted from its
own motion over the last frame (a new one's from the median motion of the others), so a robot
driving at 0.5 m/s keeps its lamps; a region within half its size of a prediction (and of a
size within half of it) keeps that lamp's identity and is decoded again only every
``reverify_frames`` frames. A lamp that fails to decode waits 1, 2, then at most
``max_retry_skip`` frames between tries (its profile seldom changes enough from one frame to
the next to decode then). With ``decode_unreliable`` False, a lamp whose centre is not
reliable (cut by the border) is not decoded at all, only followed. ``predict`` False and
``max_retry_skip`` 0 give the plain tracker (the last centre, every failure retried at once).

An FDMA lamp (identified by the frequency its decoder measured, no UID) is followed with its
decoder's answer the same way.

With ``accumulate``, a lamp seen only in partial views (less than a code period in any one
frame: the decoder answers at most a tentative identity, with the view's evidence,
``LampDecode.evidence``) is decoded again in each frame and its views' evidence combined
(:func:`app.positioning.decoding.partial.combine_views`, at most ``rule.max_views`` views a
lamp, the latest kept): once the combined evidence decides, the lamp's identity is firm
(``method`` ``views``) and it is followed as any identified lamp; until then it keeps the
tentative identity of its latest view (if that gave one). At most ``gather_per_frame``
tentative lamps are decoded again in one frame (the others keep their identity and wait: a
partial view costs the decoder 15-30 ms). A lamp whose ``rule.max_views`` views still do
not decide waits: until its re-verification if tentatively named, else as a failing one.
A re-verification's partial view is added to the lamp's views; the identity stays firm while
they still decide it.

A firm answer from a single partial view (the decoder's own partial-view decision) is taken
as that view's tentative identity: it becomes firm once the views decide it (on issue 19's
domain one lamp missing from the registry in 300 was firmed up as a lookalike by one view).

One lamp cannot be in two places: a tentative identity that another lamp of the same frame
holds firmly is not given (the server refuses an observation that names a lamp twice).

Pure: the caller passes the regions and a ``decode`` function for one region; frames are
taken in order (the caller keeps one tracker per camera and resets it when frames stop
following each other: a gap in time, another registry).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from app.positioning.decoding.base import LampDecode
from app.positioning.decoding.partial import PartialView, ViewRule, Views, combine_views
from app.positioning.decoding.roi import LampRegion, centre_reliable

#: Frames a lamp that keeps failing waits between tries, at most.
MAX_RETRY_SKIP = 3


@dataclass(frozen=True)
class TrackedLamp:
    """One region of a frame: ``uid`` (None: not identified), ``method`` (the decoder's name,
    ``tracked`` for an identity kept from an earlier frame, ``at-border`` for a lamp only
    followed, ``undecoded``, ``too-small``); ``decode`` the decoder's answer where one ran in
    this frame, else the one that gave the identity."""

    region: LampRegion
    uid: str | None
    method: str
    reliable: bool
    ambiguous: bool = False
    decode: LampDecode | None = None


@dataclass
class _Track:
    uid: str | None
    center: tuple[float, float]
    size: float
    age: int
    vel: tuple[float, float] | None = None
    fails: int = 0
    skip: int = 0
    ambiguous: bool = False
    decode: LampDecode | None = None
    views: Views | None = None

    @property
    def known(self) -> bool:
        """Identified: a UID, or an FDMA lamp's frequency."""
        return self.uid is not None or _is_fdma(self.decode)


def _is_fdma(res: LampDecode | None) -> bool:
    return res is not None and res.kind == "fdma" and res.frequency_hz is not None


class LampTracker:
    """See the module. ``decodes``: decoder runs so far (for benchmarks)."""

    def __init__(
        self,
        *,
        reverify_frames: int = 10,
        decode_unreliable: bool = True,
        predict: bool = True,
        max_retry_skip: int = MAX_RETRY_SKIP,
        accumulate: bool = False,
        rule: ViewRule | None = None,
        gather_per_frame: int = 1,
        cold_budget: int | None = None,
        firm_enough: int = 4,
    ) -> None:
        self.reverify_frames = reverify_frames
        self.cold_budget = cold_budget
        self.firm_enough = firm_enough
        self.accumulate = accumulate
        self.gather_per_frame = gather_per_frame
        self._may_gather: set[int] = set()
        self.rule = rule if rule is not None else ViewRule()
        self.decode_unreliable = decode_unreliable
        self.predict = predict
        self.max_retry_skip = max_retry_skip
        self.decodes = 0
        self._tracks: list[_Track] = []

    def reset(self) -> None:
        """Forget every lamp: the next frame is decoded afresh."""
        self._tracks = []

    def step(
        self,
        regions: Sequence[LampRegion],
        width: int,
        height: int,
        decode: Callable[[LampRegion], LampDecode | None],
        uids: frozenset[str] | None = None,
        gather: Callable[[LampRegion], LampDecode | None] | None = None,
    ) -> list[TrackedLamp]:
        """One frame (``width`` x ``height``): every region, identified from the tracks or by
        ``decode``; a decoded UID outside ``uids`` (where given) is not taken. ``gather``
        (with ``accumulate``): what a lamp gathering partial views is decoded with instead of
        ``decode``, the view's evidence alone (cheaper; it falls back to ``decode`` itself where
        the view is no longer partial)."""
        out: list[TrackedLamp] = []
        tracks: list[_Track] = []
        taken: set[int] = set()
        predicted = self._predicted()
        matched: list[tuple[LampRegion, bool, float, _Track | None]] = []
        for reg in regions:
            reliable = centre_reliable(reg, width, height)
            size = float(max(reg.bbox[2], reg.bbox[3]))
            match = None
            if not reg.too_small:
                match = self._match(reg.center, size, taken, predicted)
                if match is not None:
                    taken.add(id(match))
            matched.append((reg, reliable, size, match))
        self._may_gather = self._gatherers(matched)
        results: list[TrackedLamp | None] = [None] * len(matched)
        firm = cold = 0
        for k in self._decode_order(matched):
            reg, reliable, size, match = matched[k]
            if reg.too_small:
                results[k] = TrackedLamp(reg, None, "too-small", reliable)
                continue
            vel = None
            if match is not None:
                vel = (reg.center[0] - match.center[0], reg.center[1] - match.center[1])
            kept = self._kept(match, reg, size, vel, reliable, tracks)
            if (
                kept is None
                and (match is None or not match.known)
                and self._over_budget(firm, cold)
            ):  # enough lamps are firm: this one is decoded in a later frame
                tracks.append(_Track(None, reg.center, size, 0, vel, fails=match.fails if
                                     match is not None else 0, views=match.views if match
                                     is not None else None))  # fmt: skip
                kept = TrackedLamp(reg, None, "deferred", reliable)
            if kept is None:
                gathering = (
                    gather is not None
                    and self.accumulate
                    and match is not None
                    and match.views is not None
                    and (match.ambiguous or match.uid is None)
                )
                cold += match is None or not match.known
                dec = gather if gathering and gather is not None else decode
                kept = self._decoded(match, reg, size, vel, reliable, dec, uids, tracks)
            firm += kept.uid is not None and not kept.ambiguous and kept.reliable
            results[k] = kept
        out = [r for r in results if r is not None]
        self._tracks = tracks
        # one lamp cannot be in two places: a tentative identity that another lamp of the
        # frame holds firmly is not given (the lamp keeps it in its track, for its views)
        held = {t.uid for t in out if t.uid is not None and not t.ambiguous}
        return [
            replace(t, uid=None, ambiguous=False) if t.ambiguous and t.uid in held else t
            for t in out
        ]

    def _decode_order(
        self, matched: list[tuple[LampRegion, bool, float, _Track | None]]
    ) -> list[int]:
        """The order the frame's regions are taken in: with a ``cold_budget``, the lamps
        already known first, then the largest (whole, central lamps: the likeliest to decode
        firmly, so that the budget goes to the ones a pose rests on); else as given."""
        if self.cold_budget is None:
            return list(range(len(matched)))

        def rank(k: int) -> tuple[bool, float]:
            track = matched[k][3]
            return (track is None or not track.known, -matched[k][2])

        return sorted(range(len(matched)), key=rank)

    def _over_budget(self, firm: int, cold: int) -> bool:
        """Whether a lamp without identity waits for a later frame: once ``firm_enough`` lamps
        of this frame are firm (a pose of them), at most ``cold_budget`` such lamps are
        decoded a frame (a frame where many lamps come into view, the first one above all, is
        answered sooner; the rest follow one by one)."""
        return (
            self.cold_budget is not None and firm >= self.firm_enough and cold >= self.cold_budget
        )

    def _gatherers(self, matched: list[tuple[LampRegion, bool, float, _Track | None]]) -> set[int]:
        """The tracks (ids) that gather a partial view in this frame: of those that may (a
        tentative or unnamed lamp with views, not waiting), the ``gather_per_frame`` with the
        fewest views (a lamp that never decides does not hold the others back)."""
        if not self.accumulate:
            return set()
        ready: list[tuple[int, int, int]] = []
        for k, (_, reliable, _, m) in enumerate(matched):
            if m is None or m.skip != 0 or not (reliable or self.decode_unreliable):
                continue
            tentative = m.known and m.ambiguous and m.age < self.reverify_frames
            unnamed = not m.known and m.views is not None
            if tentative or unnamed:
                n = len(m.views.views) if m.views is not None else 0
                ready.append((n, k, id(m)))
        ready.sort()
        return {t for _, _, t in ready[: self.gather_per_frame]}

    def _kept(
        self,
        match: _Track | None,
        reg: LampRegion,
        size: float,
        vel: tuple[float, float] | None,
        reliable: bool,
        tracks: list[_Track],
    ) -> TrackedLamp | None:
        """The region answered without decoding it (its track's identity, a lamp at the
        border only followed, a failing one waiting), else None."""
        if match is not None and match.known and match.age < self.reverify_frames:
            if id(match) not in self._may_gather:  # (a lamp gathering views is decoded again)
                tracks.append(
                    _Track(match.uid, reg.center, size, match.age + 1, vel,
                           ambiguous=match.ambiguous, decode=match.decode, views=match.views,
                           skip=max(match.skip - 1, 0), fails=match.fails)
                )  # fmt: skip
                return TrackedLamp(reg, match.uid, "tracked", reliable, match.ambiguous,
                                   match.decode)  # fmt: skip
        if not reliable and not self.decode_unreliable:
            uid = match.uid if match is not None else None
            age = match.age + 1 if match is not None else 0
            amb = match.ambiguous if match is not None else False
            last = match.decode if match is not None else None
            tracks.append(_Track(uid, reg.center, size, age, vel, ambiguous=amb, decode=last))
            return TrackedLamp(reg, uid, "at-border", reliable, amb, last)
        if (
            self.accumulate
            and match is not None
            and not match.known
            and match.views is not None
            and match.skip == 0
        ):  # an unnamed lamp gathering views: within the frame's budget
            if id(match) not in self._may_gather:
                tracks.append(_Track(None, reg.center, size, 0, vel, fails=match.fails,
                                     views=match.views))  # fmt: skip
                return TrackedLamp(reg, None, "undecoded", reliable)
        if match is not None and not match.known and match.skip > 0:
            tracks.append(
                _Track(
                    None,
                    reg.center,
                    size,
                    0,
                    vel,
                    fails=match.fails,
                    skip=match.skip - 1,
                    views=match.views,
                )
            )
            return TrackedLamp(reg, None, "undecoded", reliable)
        return None

    def _decoded(
        self,
        match: _Track | None,
        reg: LampRegion,
        size: float,
        vel: tuple[float, float] | None,
        reliable: bool,
        decode: Callable[[LampRegion], LampDecode | None],
        uids: frozenset[str] | None,
        tracks: list[_Track],
    ) -> TrackedLamp:
        self.decodes += 1
        res = decode(reg)
        if self.accumulate:
            view = res.evidence if res is not None else None
            if res is not None and isinstance(view, PartialView):
                # (a firm answer from one partial view, too: its views must confirm it)
                return self._gathered(match, reg, size, vel, reliable, res, view, uids, tracks)
            if res is not None and res.uid is None and not _is_fdma(res):
                res = None  # (an answer without identity nor evidence)
        uid = None if res is None else (res.uid or None)
        if uid is not None and uids is not None and uid not in uids:
            uid = None
        amb = bool(res is not None and res.ambiguous)
        answer = res
        if uid is not None or _is_fdma(res):
            tracks.append(_Track(uid, reg.center, size, 0, vel, ambiguous=amb, decode=res))
        elif match is not None and match.known:
            # re-verification failed: keep the lamp one more frame
            uid, amb = match.uid, match.ambiguous
            fails = skip = 0
            if self.accumulate and amb:  # a tentative lamp's view said nothing: wait a little
                fails = match.fails + 1
                skip = min(fails, self.max_retry_skip)
            tracks.append(_Track(uid, reg.center, size, 0, vel, ambiguous=amb, decode=match.decode,
                                 views=match.views, fails=fails, skip=skip))  # fmt: skip
            answer = res if res is not None else match.decode
        else:
            fails = (match.fails if match is not None else 0) + 1
            skip = min(fails, self.max_retry_skip)
            views = match.views if match is not None else None
            tracks.append(_Track(None, reg.center, size, 0, vel, fails=fails, skip=skip,
                                 views=views))  # fmt: skip
        method = res.decoder if res is not None else "undecoded"
        return TrackedLamp(reg, uid, method, reliable, uid is not None and amb, answer)

    def _gathered(
        self,
        match: _Track | None,
        reg: LampRegion,
        size: float,
        vel: tuple[float, float] | None,
        reliable: bool,
        res: LampDecode,
        view: PartialView,
        uids: frozenset[str] | None,
        tracks: list[_Track],
    ) -> TrackedLamp:
        """A partial view's evidence added to its lamp's (``accumulate``), and the decision
        on them all."""
        if (
            match is not None
            and match.uid is not None
            and not match.ambiguous
            and match.views is None
            and view.cands[view.best] == match.uid
        ):  # a lamp identified from one whole view, re-verified by a partial one that agrees
            tracks.append(_Track(match.uid, reg.center, size, 0, vel, decode=match.decode,
                                 views=Views().add(view, self.rule)))  # fmt: skip
            return TrackedLamp(reg, match.uid, "tracked", reliable, False, match.decode)
        views = Views()
        if (
            match is not None
            and match.views is not None
            and (match.views.views or match.ambiguous or match.uid is None)
        ):
            views = match.views  # (a lamp identified firmly from one view starts afresh)
        views = views.add(view, self.rule)
        dec = combine_views(views, self.rule)
        uid = dec.uid if dec.uid is not None and (uids is None or dec.uid in uids) else None
        if uid is not None:
            firm = replace(res, uid=uid, ambiguous=False, confidence=dec.confidence,
                           decoder=f"{res.decoder}+views", evidence=None)  # fmt: skip
            tracks.append(_Track(uid, reg.center, size, 0, vel, decode=firm, views=views))
            return TrackedLamp(reg, uid, "views", reliable, False, firm)
        # not decided: the lamp keeps this view's tentative identity, if it gave one (the
        # combined best candidate is not one: a lamp missing from the registry would be named
        # as its lookalike more often), and tries again in the next frame until it holds
        # max_views
        best = res.uid
        if best is None and match is not None and match.ambiguous:
            best = match.uid  # (a view that names nothing keeps the lamp's tentative name)
        if best is not None and uids is not None and best not in uids:
            best = None
        fails = (match.fails if match is not None else 0) + 1
        skip = 0
        if len(views.views) >= self.rule.max_views:  # the views do not decide: wait, a named
            # lamp until its re-verification (as without accumulation), an unnamed one as a
            # failing lamp does
            skip = self.reverify_frames if best is not None else min(fails, self.max_retry_skip)
        tent = replace(res, uid=best, ambiguous=True, evidence=None)
        tracks.append(
            _Track(best, reg.center, size, 0, vel, fails=fails, skip=skip,
                   ambiguous=best is not None, decode=tent if best is not None else None,
                   views=views)
        )  # fmt: skip
        if best is None:
            return TrackedLamp(reg, None, res.decoder, reliable, False, None)
        return TrackedLamp(reg, best, res.decoder, reliable, True, tent)

    def _predicted(self) -> list[tuple[float, float]]:
        """Each track's expected centre in the next frame."""
        if not self.predict:
            return [t.center for t in self._tracks]
        vels = [t.vel for t in self._tracks if t.vel is not None]
        common = (
            (float(np.median([v[0] for v in vels])), float(np.median([v[1] for v in vels])))
            if vels
            else (0.0, 0.0)
        )
        out = []
        for t in self._tracks:
            du, dv = t.vel if t.vel is not None else common
            out.append((t.center[0] + du, t.center[1] + dv))
        return out

    def _match(
        self,
        center: tuple[float, float],
        size: float,
        taken: set[int],
        predicted: list[tuple[float, float]],
    ) -> _Track | None:
        best, best_d = None, 0.5 * size
        for tr, (pu, pv) in zip(self._tracks, predicted, strict=True):
            d = float(np.hypot(pu - center[0], pv - center[1]))
            if d < best_d and id(tr) not in taken and abs(tr.size - size) < 0.5 * size:
                best, best_d = tr, d
        return best
