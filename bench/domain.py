"""Decoding and positioning over the imaging domain (issue 19): the Goals table, cell by cell.

Every image's camera is drawn at random from :mod:`app.positioning.synth.domain` (noise,
ambient, OFF level, falloff, vignetting, brightness, exposure, tone curve, JPEG, Bayer sensors,
lens distortion, stripe orientation, readout direction); each cell fixes only what it is about.

Crops (one lamp each, 800 x 800 or larger, a narrow element of 5-8 rows: background D's
scale):

- the Goals cells: clear; diagonal motion 15 / 50 / 100 px; perpendicular motion 50 px;
  defocus radius 16 px; lamps showing 1-1.5 code periods; 40-100 % of one period; JPEG 60
  with read noise 1-3 % and 30-60 px of motion at 30-90 deg to the stripes. Elsewhere the lamp
  shows 1.6-2.4 periods (diameter 440-760 px);
- the blur sweeps for the plots (diagonal, perpendicular, defocus);
- the rows-per-tau sweep: 2, 3, 4, 6, 8, 10, 12 rows per tau, clear and diagonal 50 px, a lamp
  of 550-650 px (so 0.8-5.9 periods).

Each crop goes through what the service runs, :func:`~app.positioning.decoding.image.
decode_image` (lamp detection, then its default chain): ``blind`` (no registry) and
``registry`` (100 UIDs, the true one among them), with the true row time and exposure; and
``open set`` (the same registry without the true UID: every UID returned is wrong). Success =
the true UID among those returned; wrong = any other UID returned. ``ms`` = the CPU time of
the whole call (ROI + decode) per crop, one lamp (CPU time: the machine may be shared; the
wall-clock median is in the worst-cells table). zxing-cpp (ITF) and ZBar (I25) read the
same image as ``bench.decode`` gives it them (:func:`bench.decode.peer_input`: bars turned
vertical using the true stripe orientation, inverted; ZBar's binarised).

Full frames (1600 x 1200, background A's 3 x 3 bed from a random pose: :func:`~app.
positioning.synth.domain.bed_frame`, 2-4 rows per tau at tau 50 us, motion blur 0-10 px in
any direction) go through :func:`~app.positioning.pose.locate.locate_image` with gravity, as
``vlp locate`` does: lamp detection rate of whole and cut lamps, centre error against the
truth for the centres ``center_reliable`` vouches for (whole lamps, and cut ones), ROI and
decode ms per frame, position error, and how often the horizontal error is within 3 x the
reported ``accuracy_m``.

Prints a markdown table per part, the worst cells (not only the mean), and writes
``<out>/domain.md`` with plots ``<out>/domain_<sweep>.png`` (success vs blur length per
decoder, and vs rows per tau).

Run: ``.venv/bin/python -m bench.domain [--quick] [--n N] [--frames F] [--seed S]
[--out var/bench] [--no-peers] [--dump-failures]``
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from app.positioning.decoding.image import DecodedLamp, FrameDecode, RegistryLamp, decode_image
from app.positioning.decoding.roi import detect_regions
from app.positioning.geometry import gravity_in_camera
from app.positioning.pose.locate import MapLamp, locate_image
from app.positioning.synth.domain import (
    BED_DIAMETER_M,
    NO_BLUR,
    Blur,
    DomainRender,
    Range,
    bed_frame,
    domain_crop,
    draw_imaging,
    outline_centre,
)
from app.positioning.synth.render import RenderLamp
from bench.decode import peer_input, plot, zbar_reader, zxing_reader

NARROW = Range(5.0, 8.0)  # background D's scale: a narrow element of 5-8 rows
PERIODS = Range(1.6, 2.4)  # the lamp's extent across the stripes, in code periods (55 tau)
PERIOD_TAU = 55.0
DIAMETER_MAX = 760.0
UNIT_US = 100.0


@dataclass(frozen=True)
class Cell:
    """One condition: ``blur`` (None: drawn by ``random_blur``), the lamp's extent in code
    periods (or ``diameter_px`` fixed), imaging fields fixed for the cell, goals (%)."""

    name: str
    blur: Blur | None = NO_BLUR
    periods: Range | None = PERIODS
    diameter_px: Range | None = None
    narrow: Range | float = NARROW
    fixed: dict[str, object] = field(default_factory=dict)
    goal_blind: float | None = None
    goal_registry: float | None = None
    group: str = "goals"
    x: float = 0.0  # the sweep's abscissa (blur length, rows per tau)

    def blur_for(self, gen: np.random.Generator) -> Blur:
        if self.blur is not None:
            return self.blur
        return Blur(motion_px=float(gen.uniform(30, 60)), to_stripes_deg=float(gen.uniform(30, 90)))


JPEG_NOISY = {
    "jpeg_quality": 60,
    "read_noise": Range(0.01, 0.03, log=True),
    "full_well_e": Range(2000.0, 6000.0, log=True),
}

GOAL_CELLS = [
    Cell("clear", NO_BLUR, goal_blind=100, goal_registry=100),
    Cell("diagonal 15 px", Blur.diagonal(15), goal_blind=99, goal_registry=100),
    Cell("diagonal 50 px", Blur.diagonal(50), goal_blind=90, goal_registry=99),
    Cell("diagonal 100 px", Blur.diagonal(100), goal_blind=60, goal_registry=95),
    Cell("perpendicular 50 px", Blur.perpendicular(50), goal_blind=85, goal_registry=99),
    Cell("defocus r 16 px", Blur.defocus(16), goal_blind=95, goal_registry=99),
    Cell("1-1.5 periods", NO_BLUR, periods=Range(1.0, 1.5), goal_blind=90, goal_registry=99),
    Cell("40-100 % of a period", NO_BLUR, periods=Range(0.4, 1.0), goal_registry=95),
    Cell("JPEG 60 + noise + 30-60 px", None, fixed=JPEG_NOISY, goal_blind=90, goal_registry=99),
]
GOAL_X = {
    "clear": 0.0,
    "diagonal 15 px": 15.0,
    "diagonal 50 px": 50.0,
    "diagonal 100 px": 100.0,
    "perpendicular 50 px": 50.0,
    "defocus r 16 px": 16.0,
}
SWEEPS: dict[str, tuple[Callable[[float], Blur], list[float], list[float]]] = {
    # sweep: (blur of length K, every K plotted, K already in the goal cells)
    "diagonal": (Blur.diagonal, [0, 15, 30, 50, 70, 100], [0, 15, 50, 100]),
    "perpendicular": (Blur.perpendicular, [0, 15, 50, 100], [0, 50]),
    "defocus": (Blur.defocus, [0, 4, 8, 16, 30], [0, 16]),
}
ROWS_SWEEP = [2.0, 3.0, 4.0, 6.0, 8.0, 10.0, 12.0]
ROWS_SWEEP_QUICK = [2.0, 6.0, 12.0]


def build_cells(quick: bool) -> list[Cell]:
    cells = list(GOAL_CELLS)
    for sweep, (make, ks, have) in SWEEPS.items():
        for k in ks:
            if k in have or (quick and k not in (30,)):
                continue
            cells.append(Cell(f"{sweep} {k:g} px", make(k), group=sweep, x=k))
    for rows in ROWS_SWEEP_QUICK if quick else ROWS_SWEEP:
        for name, blur in (("clear", NO_BLUR), ("diagonal 50 px", Blur.diagonal(50))):
            cells.append(
                Cell(
                    f"{rows:g} rows/tau, {name}",
                    blur,
                    periods=None,
                    diameter_px=Range(550, 650),
                    narrow=rows,
                    group=f"rows {name}",
                    x=rows,
                )
            )
    return cells


# ---- tallies -------------------------------------------------------------------------------


@dataclass
class Tally:
    ok: int = 0
    wrong: int = 0  # crops with a wrong firm UID
    tentative_wrong: int = 0  # crops whose only wrong UIDs were tentative (left to the pose)
    n: int = 0
    ms: list[float] = field(default_factory=list)  # CPU ms of each call
    wall_ms: list[float] = field(default_factory=list)

    def add(
        self,
        uids: Sequence[str],
        truth: str,
        ms: float | None = None,
        wall: float | None = None,
        tentative: Sequence[str] = (),
    ) -> None:
        """One crop: the UIDs it gave (``tentative``: those of them answered ambiguous, a
        partial view only the registry decides, left to the pose to confirm)."""
        self.n += 1
        self.ok += truth in uids
        firm_wrong = any(u != truth and u not in tentative for u in uids)
        self.wrong += firm_wrong
        self.tentative_wrong += not firm_wrong and any(u != truth for u in tentative)
        if ms is not None:
            self.ms.append(ms)
        if wall is not None:
            self.wall_ms.append(wall)

    @property
    def pct(self) -> float:
        return 100.0 * self.ok / self.n if self.n else float("nan")

    @property
    def wrong_pct(self) -> float:
        return 100.0 * self.wrong / self.n if self.n else float("nan")

    @property
    def tentative_wrong_pct(self) -> float:
        return 100.0 * self.tentative_wrong / self.n if self.n else float("nan")

    @property
    def median_ms(self) -> float:
        return float(np.median(self.ms)) if self.ms else float("nan")


@dataclass
class CellResult:
    cell: Cell
    tallies: dict[str, Tally]
    periods: list[float] = field(default_factory=list)
    failures: dict[str, list[dict[str, object]]] = field(default_factory=dict)


DECODERS = ("blind", "registry")


def crop_for(cell: Cell, gen: np.random.Generator, uid: str) -> tuple[DomainRender, float]:
    narrow: object = cell.narrow
    draw = draw_imaging(gen, narrow_rows=narrow, **cell.fixed)
    blur = cell.blur_for(gen)
    if cell.diameter_px is not None:
        diameter = cell.diameter_px.draw(gen)
    else:
        assert cell.periods is not None
        diameter = min(cell.periods.draw(gen) * PERIOD_TAU * draw.narrow_rows, DIAMETER_MAX)
    size = max(800, int(np.ceil(diameter * 1.25 / 2)) * 2)
    render = domain_crop(
        uid, draw, blur=blur, size=size, diameter_px=diameter, unit_us=UNIT_US, rng=gen
    )
    return render, diameter / (PERIOD_TAU * draw.narrow_rows)


def timed_decode(image: np.ndarray, **kw: object) -> tuple[FrameDecode, float]:
    """:func:`decode_image` and the CPU milliseconds it took (all threads of the process: the
    CNN's runtime may use several; on a shared machine CPU time is what repeats, wall time
    depends on the neighbours)."""
    c = time.process_time()
    res = decode_image(image, **kw)  # type: ignore[arg-type]
    return res, (time.process_time() - c) * 1e3


def _uids(res: FrameDecode) -> list[str]:
    return [d.uid for d in res.lamps if d.uid is not None]


def _tentative(res: FrameDecode) -> list[str]:
    return [d.uid for d in res.lamps if d.uid is not None and d.ambiguous]


def run_cell(
    cell: Cell,
    index: int,
    n: int,
    seed: int,
    registry: list[str],
    peers: dict[str, Callable[[np.ndarray], list[str]]],
    dump: Path | None,
) -> CellResult:
    names = [*DECODERS, "open set", *peers]
    result = CellResult(cell, {m: Tally() for m in names})
    reg_lamps = [RegistryLamp(u, unit_us=UNIT_US) for u in registry]
    for i in range(n):
        gen = np.random.default_rng([seed, index, i])
        uid = registry[int(gen.integers(len(registry)))]
        render, periods = crop_for(cell, gen, uid)
        result.periods.append(periods)
        img = render.image
        kw = {"row_time_us": render.row_time_us, "exposure_us": render.exposure_us}
        got: dict[str, list[str]] = {}
        blind, cpu = timed_decode(img, **kw)
        got["blind"] = _uids(blind)
        result.tallies["blind"].add(got["blind"], uid, cpu, blind.elapsed_ms, _tentative(blind))
        reg, cpu = timed_decode(img, registry=reg_lamps, **kw)
        got["registry"] = _uids(reg)
        result.tallies["registry"].add(got["registry"], uid, cpu, reg.elapsed_ms, _tentative(reg))
        missing = [r for r in reg_lamps if r.uid != uid]
        opened, cpu = timed_decode(img, registry=missing, **kw)
        result.tallies["open set"].add(
            _uids(opened), uid, cpu, opened.elapsed_ms, _tentative(opened)
        )
        for name, peer in peers.items():
            t, c = time.perf_counter(), time.process_time()
            texts = peer(peer_input(img, render.draw.rotate90, binarise=name == "zbar"))
            wall, cpu = (time.perf_counter() - t) * 1e3, (time.process_time() - c) * 1e3
            got[name] = texts[:1]
            result.tallies[name].add(got[name], uid, cpu, wall)
        for name in DECODERS:
            if uid in got[name] and not any(u != uid for u in got[name]):
                continue
            fails = result.failures.setdefault(name, [])
            if len(fails) < 3:
                info = {
                    "crop": i,
                    "uid": uid,
                    "got": got[name],
                    "draw": render.draw.label(),
                    "blur": render.blur.label(),
                    "periods": round(periods, 2),
                }
                fails.append(info)
                if dump is not None:
                    stem = f"{index:02d}_{i:04d}_{name}"
                    cv2.imwrite(str(dump / f"{stem}.png"), img)
                    (dump / f"{stem}.json").write_text(
                        json.dumps(
                            {
                                **info,
                                "cell": cell.name,
                                "seed": [seed, index, i],
                                "draw_fields": repr(render.draw),
                            },
                            indent=1,
                        )
                    )
    return result


# ---- full frames ---------------------------------------------------------------------------


@dataclass
class FrameStats:
    frames: int = 0
    whole: int = 0
    whole_found: int = 0
    cut: int = 0
    cut_found: int = 0
    # centre errors (px) against the projected disc centre (what the solver assumes) and, in
    # *_fit, against the centre of the projected outline's ellipse (what a detector can see)
    whole_err: list[float] = field(default_factory=list)
    whole_err_fit: list[float] = field(default_factory=list)
    cut_reliable_err: list[float] = field(default_factory=list)
    cut_reliable_err_fit: list[float] = field(default_factory=list)
    cut_unreliable: int = 0
    false_detections: int = 0
    whole_decoded: int = 0
    wrong_uids: int = 0
    tentative_right: int = 0  # partial views the registry answered flagged ambiguous
    tentative_wrong: int = 0
    roi_ms: list[float] = field(default_factory=list)  # detect_regions, best of 3, wall
    roi_cpu_ms: list[float] = field(default_factory=list)  # the same, CPU
    decode_ms: list[float] = field(default_factory=list)  # locate_image, CPU
    decode_wall_ms: list[float] = field(default_factory=list)
    ms_per_lamp: list[float] = field(default_factory=list)  # locate CPU / lamps detected
    decode_ms_6_9: list[float] = field(default_factory=list)
    decode_warm_ms: list[float] = field(default_factory=list)  # the same, tables warm
    decode_warm_ms_6_9: list[float] = field(default_factory=list)
    locate_ms: list[float] = field(default_factory=list)
    positioned: int = 0
    err_m: list[float] = field(default_factory=list)
    err_h_m: list[float] = field(default_factory=list)
    acc_m: list[float] = field(default_factory=list)
    lamps_used: list[int] = field(default_factory=list)
    in_view: list[int] = field(default_factory=list)
    worst: list[tuple[float, str]] = field(default_factory=list)


def run_frames(frames: int, seed: int) -> FrameStats:
    st = FrameStats()
    for f in range(frames):
        gen = np.random.default_rng([seed, 1000, f])
        draw = draw_imaging(gen, narrow_rows=Range(2.0, 4.0))
        k = float(gen.uniform(0.0, 10.0))
        blur = Blur(motion_px=k, to_stripes_deg=float(gen.uniform(0, 180)))
        bf = bed_frame(draw, gen, blur=blur)
        r = bf.render
        maps = [
            MapLamp(u, tuple(map(float, p)), unit_us=50.0)  # type: ignore[arg-type]
            for u, p in zip(bf.uids, bf.positions, strict=True)
        ]
        c = time.process_time()
        res = locate_image(r.image, r.camera, maps, gravity_cam=gravity_in_camera(r.pose.r_wc))
        cpu = (time.process_time() - c) * 1e3
        # Again, the decoder's tables for this camera (exposure, row time) built: a camera
        # keeps its settings from frame to frame, the bench draws new ones for each.
        c = time.process_time()
        locate_image(r.image, r.camera, maps, gravity_cam=gravity_in_camera(r.pose.r_wc))
        st.decode_warm_ms.append((time.process_time() - c) * 1e3)
        st.frames += 1
        dec = res.decoded
        walls, cpus = [], []
        for _ in range(3):  # the ROI detector alone, best of 3 (the machine is shared)
            t_w, t_c = time.perf_counter(), time.process_time()
            detect_regions(r.image)
            walls.append((time.perf_counter() - t_w) * 1e3)
            cpus.append((time.process_time() - t_c) * 1e3)
        st.roi_ms.append(min(walls))
        st.roi_cpu_ms.append(min(cpus))
        st.decode_ms.append(cpu)
        st.decode_wall_ms.append(dec.elapsed_ms)
        st.locate_ms.append(res.elapsed_ms)
        if dec.lamps:
            st.ms_per_lamp.append(cpu / len(dec.lamps))
        vis = [t for t in r.truths if t.visible and t.visible_fraction > 0.02]
        st.in_view.append(len(vis))
        if 6 <= len(vis) <= 9:
            st.decode_ms_6_9.append(cpu)
            st.decode_warm_ms_6_9.append(st.decode_warm_ms[-1])
        matched: dict[int, list[tuple[DecodedLamp, float]]] = {}
        for d in dec.lamps:
            best, best_d = None, np.inf
            for t in vis:
                x, y, w, h = t.bbox
                m = 0.25 * t.diameter_px
                u, v = d.center
                if x - m <= u <= x + w + m and y - m <= v <= y + h + m:
                    dist = float(np.hypot(u - t.center_uv[0], v - t.center_uv[1]))
                    if dist < best_d:
                        best, best_d = t, dist
            if best is not None:
                matched.setdefault(best.index, []).append((d, best_d))
            else:
                st.false_detections += 1
            if d.uid is not None and (best is None or d.uid != best.uid):
                # a tentative identity is no claim: the pose confirms it or leaves it out
                if d.ambiguous:
                    st.tentative_wrong += 1
                else:
                    st.wrong_uids += 1
            elif d.uid is not None and d.ambiguous:
                st.tentative_right += 1
        for t in vis:
            hits = matched.get(t.index, [])
            if t.cut_by_border:
                st.cut += 1
                st.cut_found += bool(hits)
            else:
                st.whole += 1
                st.whole_found += bool(hits)
                st.whole_decoded += any(d.uid == t.uid for d, _ in hits)
            if hits:
                lamp = RenderLamp(t.uid, bf.positions[t.index], diameter_m=BED_DIAMETER_M)
                fit = outline_centre(r.camera, r.pose, lamp)
            for d, dist in hits:
                dist_fit = float(np.hypot(d.center[0] - fit[0], d.center[1] - fit[1]))
                if not d.center_reliable:
                    st.cut_unreliable += 1
                elif t.cut_by_border:
                    st.cut_reliable_err.append(dist)
                    st.cut_reliable_err_fit.append(dist_fit)
                else:
                    st.whole_err.append(dist)
                    st.whole_err_fit.append(dist_fit)
        sol = res.solution
        if sol.ok and sol.position is not None:
            st.positioned += 1
            e = float(np.linalg.norm(sol.position - r.pose.position))
            eh = float(np.linalg.norm(sol.position[:2] - r.pose.position[:2]))
            st.err_m.append(e)
            st.err_h_m.append(eh)
            st.acc_m.append(float(sol.accuracy_m))
            st.lamps_used.append(int(sol.lamps_used))
            st.worst.append(
                (
                    e,
                    f"frame {f}: {e * 100:.1f} cm (accuracy {sol.accuracy_m * 100:.1f}"
                    f" cm, {sol.lamps_used} lamps, {draw.label()})",
                )
            )
    return st


# ---- report --------------------------------------------------------------------------------


def _pct(t: Tally) -> str:
    return f"{t.pct:.0f} ({t.wrong_pct:.1f})" if t.n else "-"


def _verdict(value: float, goal: float | None) -> str:
    if goal is None:
        return "report"
    return "PASS" if value >= goal else "FAIL"


def _goal(goal: float | None, none: str) -> str:
    return none if goal is None else f">= {goal:g}"


def _ms(values: Sequence[float], q: float = 50) -> str:
    return f"{np.percentile(values, q):.2f}" if len(values) else "-"


def report(
    results: list[CellResult],
    frames: FrameStats | None,
    peers: Sequence[str],
    args: argparse.Namespace,
    n: int,
    wall_s: float,
) -> list[str]:
    lines: list[str] = []
    emit = lines.append
    names = [*DECODERS, *peers]
    emit(
        f"# Domain benchmark (seed {args.seed}, {n} crops per cell, "
        f"{'quick' if args.quick else 'full'}; issue 19)"
    )
    emit("")
    emit(
        "Every crop's camera drawn from `app.positioning.synth.domain`; success % (wrong-UID %) "
        "per cell (firm wrong UIDs; a tentative identity, a partial view answered ambiguous for "
        "the pose to confirm, is not counted wrong); `open set` = firm wrong-UID % with the true "
        "UID left out of the registry, tentative wrong ones in brackets; ms = "
        "median CPU ms of `decode_image` (ROI + decode) per crop."
    )
    groups: dict[str, list[CellResult]] = {}
    for r in results:
        groups.setdefault(r.cell.group, []).append(r)
    for group, rs in groups.items():
        emit("")
        emit(f"## {group}")
        emit(
            "| cell | n | periods | " + " | ".join(names) + " | open set wrong % (tentative) "
            "| blind CPU ms | registry CPU ms | goal blind / registry | |"
        )
        emit("|---|---|---|" + "---|" * len(names) + "---|---|---|---|---|")
        for r in rs:
            t = r.tallies
            gb, gr = r.cell.goal_blind, r.cell.goal_registry
            goal = verdict = ""
            if group == "goals":
                goal = f"{_goal(gb, 'report')} / {_goal(gr, '-')}"
                verdict = f"{_verdict(t['blind'].pct, gb)} / {_verdict(t['registry'].pct, gr)}"
            emit(
                f"| {r.cell.name} | {t['blind'].n} | {np.mean(r.periods):.2f} | "
                + " | ".join(_pct(t[m]) for m in names)
                + f" | {t['open set'].wrong_pct:.1f} ({t['open set'].tentative_wrong_pct:.1f})"
                f" | {t['blind'].median_ms:.1f} | "
                f"{t['registry'].median_ms:.1f} | {goal} | {verdict} |"
            )

    if results:
        _report_cells(emit, results, peers)
    if frames is not None and frames.frames:
        _report_frames(emit, frames)
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    emit("")
    emit(
        f"peers: {', '.join(peers) or 'none'}; load average at the end {load[0]:.2f} / "
        f"{load[1]:.2f} / {load[2]:.2f} on {os.cpu_count()} CPUs; wall time {wall_s:.0f} s, "
        f"CPU time {time.process_time():.0f} s"
    )
    return lines


def _report_cells(
    emit: Callable[[str], None], results: list[CellResult], peers: Sequence[str]
) -> None:
    names = [*DECODERS, *peers]
    emit("")
    emit("## Worst cells")
    emit("| what | cell | value | goal |")
    emit("|---|---|---|---|")
    for name in names:
        worst = min(results, key=lambda r: r.tallies[name].pct)
        emit(f"| lowest success, {name} | {worst.cell.name} | {worst.tallies[name].pct:.1f} % | |")
    for name in (*DECODERS, "open set"):
        worst = max(results, key=lambda r: r.tallies[name].wrong_pct)
        tot_w = sum(r.tallies[name].wrong for r in results)
        tot_t = sum(r.tallies[name].tentative_wrong for r in results)
        tot_n = sum(r.tallies[name].n for r in results)
        w_pct = worst.tallies[name].wrong_pct
        emit(
            f"| most wrong UIDs, {name} | {worst.cell.name} | {w_pct:.2f} % "
            f"(all cells {tot_w}/{tot_n}; tentative wrong, left to the pose: {tot_t}) "
            "| < 0.1 % |"
        )
    for name in (*DECODERS, *peers):
        worst = max(results, key=lambda r: r.tallies[name].median_ms)
        all_ms = [m for r in results for m in r.tallies[name].ms]
        all_wall = [m for r in results for m in r.tallies[name].wall_ms]
        emit(
            f"| slowest median CPU ms per crop, {name} | {worst.cell.name} | "
            f"{worst.tallies[name].median_ms:.1f} ms (all cells median {_ms(all_ms)}, p90 "
            f"{_ms(all_ms, 90)}; wall median {_ms(all_wall)}) | "
            + ("median <= 2, worst cell <= 5 |" if name in DECODERS else "|")
        )
    goal_rows = [r for r in results if r.cell.group == "goals"]
    fails = []
    for r in goal_rows:
        for name, target in (("blind", r.cell.goal_blind), ("registry", r.cell.goal_registry)):
            if target is not None and r.tallies[name].pct < target:
                fails.append(f"{r.cell.name} {name} {r.tallies[name].pct:.0f} % < {target:g} %")
    emit("")
    n_goals = sum(
        (r.cell.goal_blind is not None) + (r.cell.goal_registry is not None) for r in goal_rows
    )
    emit(
        f"Goal cells failed: {len(fails)} of {n_goals}" + (": " + "; ".join(fails) if fails else "")
    )
    below = []
    for r in results:
        best_peer = max((r.tallies[p].pct for p in peers), default=0.0)
        if best_peer > 0:
            for name in DECODERS:
                if r.tallies[name].pct < best_peer:
                    below.append(
                        f"{r.cell.name} {name} {r.tallies[name].pct:.0f} % < peer {best_peer:.0f} %"
                    )
    emit(
        f"Cells where we read less than zxing-cpp / ZBar: {len(below)}"
        + (": " + "; ".join(below) if below else "")
    )
    worst_cell = min(goal_rows or results, key=lambda r: min(r.tallies[m].pct for m in DECODERS))
    for name in DECODERS:
        for fail in worst_cell.failures.get(name, [])[:2]:
            emit(f"- e.g. {worst_cell.cell.name}, {name}: {fail}")


def _report_frames(emit: Callable[[str], None], st: FrameStats) -> None:
    emit("")
    emit(
        f"## Full frames ({st.frames} frames 1600 x 1200, bed of background A, locate with gravity)"
    )
    emit("| metric | value | goal | |")
    emit("|---|---|---|---|")
    emit(
        f"| lamps in view (median, min-max) | {np.median(st.in_view):.0f} "
        f"({min(st.in_view)}-{max(st.in_view)}) | | |"
    )
    wf = 100 * st.whole_found / max(st.whole, 1)
    emit(f"| whole lamps detected | {wf:.1f} % of {st.whole} | | |")
    emit(f"| cut lamps detected | {100 * st.cut_found / max(st.cut, 1):.1f} % of {st.cut} | | |")
    emit(
        f"| whole lamps decoded (registry) | {100 * st.whole_decoded / max(st.whole, 1):.1f} % "
        "| | |"
    )
    emit(
        f"| wrong UIDs on lamps (registry) | {st.wrong_uids} | 0 | "
        f"{'PASS' if st.wrong_uids == 0 else 'FAIL'} |"
    )
    emit(
        f"| tentative identities (partial views, left to the pose): right / wrong | "
        f"{st.tentative_right} / {st.tentative_wrong} | | |"
    )
    for label, errs in (
        ("whole, vs projected centre", st.whole_err),
        ("whole, vs outline ellipse", st.whole_err_fit),
        ("cut + center_reliable, vs projected centre", st.cut_reliable_err),
        ("cut + center_reliable, vs outline ellipse", st.cut_reliable_err_fit),
    ):
        if errs:
            e = np.array(errs)
            emit(
                f"| centre error, {label}: median / p95 / max | {np.median(e):.2f} / "
                f"{np.percentile(e, 95):.2f} / {e.max():.2f} px (n {e.size}; > 1 px: "
                f"{100 * np.mean(e > 1):.1f} %, > 3 px: {100 * np.mean(e > 3):.1f} %) | "
                f"< 1 px | {'PASS' if e.max() < 1 else 'FAIL'} |"
            )
        else:
            emit(f"| centre error, {label} | - | | |")
    emit(f"| detections not center_reliable | {st.cut_unreliable} | | |")
    emit(f"| detections matching no lamp | {st.false_detections} | 0 | |")
    emit(
        f"| ROI per frame, best of 3 (median / p90; CPU median) | {_ms(st.roi_ms)} / "
        f"{_ms(st.roi_ms, 90)} ms; {_ms(st.roi_cpu_ms)} ms | "
        f"<= 1 ms | {'PASS' if np.median(st.roi_ms) <= 1 else 'FAIL'} |"
    )
    emit(
        f"| locate_image CPU per frame (median / p90; wall median) | {_ms(st.decode_ms)} / "
        f"{_ms(st.decode_ms, 90)} ms; {_ms(st.decode_wall_ms)} ms | | |"
    )
    emit(f"| locate_image CPU per detected lamp (median) | {_ms(st.ms_per_lamp)} ms | | |")
    emit(
        f"| locate_image CPU per frame, the camera's tables warm (median / p90) | "
        f"{_ms(st.decode_warm_ms)} / {_ms(st.decode_warm_ms, 90)} ms | | |"
    )
    if st.decode_ms_6_9:
        m69 = float(np.median(st.decode_ms_6_9))
        w69 = float(np.median(st.decode_warm_ms_6_9))
        emit(
            f"| locate_image CPU, frames with 6-9 lamps (median, n {len(st.decode_ms_6_9)}): "
            f"cold / the camera's tables warm | {m69:.1f} / {w69:.1f} ms | <= 15 ms | "
            f"{'PASS' if w69 <= 15 else 'FAIL'} |"
        )
    emit(
        f"| locate per frame, wall (median / max) | {_ms(st.locate_ms)} / "
        f"{max(st.locate_ms):.1f} ms | | |"
    )
    emit(f"| frames positioned | {100 * st.positioned / st.frames:.1f} % | | |")
    if st.err_m:
        e = np.array(st.err_m) * 100
        eh = np.array(st.err_h_m)
        acc = np.array(st.acc_m)
        within = 100 * float(np.mean(eh <= 3 * acc))
        emit(
            f"| position error mean / median | {e.mean():.2f} / {np.median(e):.2f} cm | "
            f"mean <= 1 cm | {'PASS' if e.mean() <= 1 else 'FAIL'} |"
        )
        emit(
            f"| position error max | {e.max():.2f} cm | <= 3 cm | "
            f"{'PASS' if e.max() <= 3 else 'FAIL'} |"
        )
        emit(
            f"| horizontal error <= 3 x accuracy_m | {within:.1f} % | >= 99 % | "
            f"{'PASS' if within >= 99 else 'FAIL'} |"
        )
        emit(f"| reported accuracy_m median | {100 * np.median(acc):.2f} cm | | |")
        emit(f"| lamps used (median) | {np.median(st.lamps_used):.0f} | | |")
        for _, text in sorted(st.worst, reverse=True)[:3]:
            emit(f"| worst: | {text} | | |")


def plots(results: list[CellResult], peers: Sequence[str], out: Path, n: int) -> list[Path]:
    names = [*DECODERS, *peers]
    written = []
    by_name = {r.cell.name: r for r in results}
    for sweep, (_, ks, _) in SWEEPS.items():
        pts: list[tuple[float, CellResult]] = []
        for k in ks:
            goal_name = (
                "clear"
                if k == 0
                else next(
                    (g for g, x in GOAL_X.items() if x == k and g.startswith(sweep[:5])), None
                )
            )
            r = by_name.get(goal_name or "") or by_name.get(f"{sweep} {k:g} px")
            if r is not None:
                pts.append((k, r))
        if len(pts) < 2:
            continue
        path = out / f"domain_{sweep}.png"
        plot(
            path,
            f"{sweep} blur over the domain: % right vs K (~{n} per point)",
            [k for k, _ in pts],
            {m: [r.tallies[m].pct for _, r in pts] for m in names},
        )
        written.append(path)
    for blur in ("clear", "diagonal 50 px"):
        rs = [r for r in results if r.cell.group == f"rows {blur}"]
        if len(rs) >= 2:
            path = out / f"domain_rows_{blur.split()[0]}.png"
            plot(
                path,
                f"rows per tau ({blur}): % right vs rows per tau",
                [r.cell.x for r in rs],
                {m: [r.tallies[m].pct for r in rs] for m in names},
                xlabel="rows per tau",
            )
            written.append(path)
    return written


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few cells and crops (about a minute)")
    ap.add_argument("--n", type=int, default=None, help="crops per cell (quick 4, full 25)")
    ap.add_argument("--frames", type=int, default=None, help="full frames (quick 4, full 30)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="var/bench")
    ap.add_argument("--no-peers", action="store_true")
    ap.add_argument("--cells", default=None, help="only cells whose name contains this")
    ap.add_argument(
        "--dump-failures",
        action="store_true",
        help="write failing crops (PNG + JSON, 3 per cell and decoder) under "
        "<out>/domain_failures/",
    )
    args = ap.parse_args(argv)
    n = args.n if args.n is not None else (4 if args.quick else 25)
    n_frames = args.frames if args.frames is not None else (4 if args.quick else 30)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    dump = None
    if args.dump_failures:
        dump = out / "domain_failures"
        dump.mkdir(exist_ok=True)
    t0 = time.perf_counter()
    rng = np.random.default_rng(args.seed)
    registry = sorted(f"{int(x):04d}" for x in rng.choice(10000, 100, replace=False))
    peers: dict[str, Callable[[np.ndarray], list[str]]] = {}
    if not args.no_peers:
        for name, make in (("zxing", zxing_reader), ("zbar", zbar_reader)):
            fn = make()
            if fn is not None:
                peers[name] = fn
    cells = build_cells(args.quick)
    if args.cells:
        cells = [c for c in cells if args.cells in c.name]
        if not cells and n_frames <= 0:
            known = ", ".join(c.name for c in build_cells(args.quick))
            ap.error(f"--cells {args.cells!r}: no cell's name contains it (cells: {known})")
    # warm-up (model sessions, templates) outside the timings
    warm = domain_crop(registry[0], draw_imaging(0, narrow_rows=6.0), rng=0)
    decode_image(
        warm.image, row_time_us=warm.row_time_us, registry=[RegistryLamp(u) for u in registry]
    )
    decode_image(warm.image, row_time_us=warm.row_time_us)
    results = []
    for i, cell in enumerate(cells):
        results.append(run_cell(cell, i, n, args.seed, registry, peers, dump))
        r = results[-1]
        print(
            f"  {cell.name}: blind {r.tallies['blind'].pct:.0f} %, registry "
            f"{r.tallies['registry'].pct:.0f} % ({time.perf_counter() - t0:.0f} s)",
            flush=True,
        )
    frames = run_frames(n_frames, args.seed) if n_frames > 0 else None
    lines = report(results, frames, list(peers), args, n, time.perf_counter() - t0)
    for path in plots(results, list(peers), out, n):
        lines.append(f"plot: {path}")
    print("\n".join(lines))
    (out / "domain.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
