"""Lamps that never show a whole code period in one frame, followed over a moving camera's
frames (issue 19's "40-100 % of one period" cell, as sequences): what the lamp tracker makes
of their partial views, today's (each view decided alone; a view only the registry decides is
kept *tentative*) beside the accumulating one (``LampTracker(accumulate=True)``: the
per-candidate evidence of successive partial views combined, :mod:`app.positioning.decoding.
partial`), on the same frames in one run, frame after frame alternating (a shared machine).

Each drive is one camera and one lamp: the imaging settings drawn once from the randomised
domain (:func:`app.positioning.synth.domain.draw_imaging`, a narrow element of 5-8 rows as
``bench.domain``'s cells), the lamp showing 40-100 % of a code period (its diameter drifting
by up to 2 % a frame within that), sliding across the crop at 5-25 px a frame, a fresh,
unknown code phase in every frame, motion blur 0-6 px in any direction. The registry holds
100 UIDs; in one drive of ``--absent`` (default 4) the lamp is not among them (every firm
UID is then wrong: a lookalike firmed up). Every frame goes through what the service runs,
:func:`app.positioning.decoding.image.decode_image` with the drive's tracker.

Per lamp-frame: firm right, firm wrong, tentative (right / wrong), none; per drive: whether
the lamp was firm and right at its last frame (also by the lamp's extent), the frames it
took. CPU ms a frame (ROI + decoding + tracking, the crop holds one lamp).

    python -m bench.partial_views                    # 60 drives x 8 frames
    python -m bench.partial_views --drives 240 --frames 8
    python -m bench.partial_views --only accumulated --absent 1 --drives 300   # all missing
    python -m bench.partial_views --rule floor_check=0    # and a variant of the rule
"""

from __future__ import annotations

import argparse
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.positioning.decoding.image import RegistryLamp, decode_image
from app.positioning.decoding.partial import ViewRule
from app.positioning.decoding.tracking import LampTracker
from app.positioning.synth.domain import Blur, DomainRender, Range, domain_crop, draw_imaging

NARROW = Range(5.0, 8.0)
PERIODS = Range(0.4, 1.0)
PERIOD_TAU = 55.0
UNIT_US = 100.0


@dataclass
class Tally:
    lamp_frames: int = 0
    firm_right: int = 0
    firm_wrong: int = 0
    tentative_right: int = 0
    tentative_wrong: int = 0
    drives: int = 0
    drives_right: int = 0  # firm and right at the drive's last frame
    drives_wrong: int = 0  # a wrong firm UID in any frame
    absent_drives: int = 0
    absent_wrong: int = 0  # the unregistered lamp firmed up as a lookalike
    frames_to_firm: list[int] = field(default_factory=list)
    # registered drives by the lamp's extent (periods, first frame): (drives, right at the end)
    by_extent: dict[str, list[int]] = field(default_factory=dict)
    cpu_ms: list[float] = field(default_factory=list)
    decodes: int = 0


@dataclass
class Drive:
    uid: str
    registered: bool
    frames: list[DomainRender]
    periods: list[float]


def make_drive(seed: int, index: int, frames: int, registry: list[str], absent: bool) -> Drive:
    gen = np.random.default_rng([seed, 1919, index])
    if absent:
        inside = set(registry)
        uid = next(u for u in (f"{int(x):04d}" for x in gen.integers(0, 10000, 64))
                   if u not in inside)  # fmt: skip
    else:
        uid = registry[int(gen.integers(len(registry)))]
    draw = draw_imaging(gen, narrow_rows=NARROW)
    period_px = PERIOD_TAU * draw.narrow_rows
    periods = PERIODS.draw(gen)
    size = int(math.ceil(max(480.0, 1.3 * PERIODS.hi * period_px) / 2)) * 2
    speed = float(gen.uniform(5.0, 25.0))
    ang = float(gen.uniform(0.0, 2.0 * math.pi))
    vel = (speed * math.cos(ang), speed * math.sin(ang))
    room = 0.5 * size - 0.55 * periods * period_px
    start = (-vel[0] * frames / 2, -vel[1] * frames / 2)
    out: list[DomainRender] = []
    seen: list[float] = []
    for k in range(frames):
        if k:
            periods = float(np.clip(periods * (1.0 + gen.uniform(-0.02, 0.02)), 0.4, 1.0))
        off = tuple(float(np.clip(s + v * k, -room, room)) for s, v in zip(start, vel, strict=True))
        blur = Blur(
            motion_px=float(gen.uniform(0.0, 6.0)), to_stripes_deg=float(gen.uniform(0, 180))
        )
        render = domain_crop(
            uid, draw, blur=blur, size=size, diameter_px=periods * period_px, unit_us=UNIT_US,
            offset_px=(off[0], off[1]), phase_us=float(gen.uniform(0.0, PERIOD_TAU * UNIT_US)),
            rng=gen,
        )  # fmt: skip
        out.append(render)
        seen.append(periods)
    return Drive(uid, not absent, out, seen)


def run_frame(
    render: DomainRender,
    registry: list[RegistryLamp],
    tracker: LampTracker,
    drive: Drive,
    t: Tally,
    k: int,
    state: dict[str, object],
) -> None:
    c = time.process_time()
    res = decode_image(
        render.image, row_time_us=render.row_time_us, exposure_us=render.exposure_us,
        registry=registry, tracker=tracker,
    )  # fmt: skip
    t.cpu_ms.append((time.process_time() - c) * 1e3)
    truth = render.truths[0]
    t.lamp_frames += 1
    best = None
    for d in res.lamps:
        dist = math.hypot(d.center[0] - truth.center_uv[0], d.center[1] - truth.center_uv[1])
        if dist < 0.5 * truth.diameter_px and (best is None or dist < best[0]):
            best = (dist, d)
    lamp = best[1] if best is not None else None
    right = lamp is not None and lamp.uid == drive.uid and drive.registered
    firm = lamp is not None and lamp.uid is not None and not lamp.ambiguous
    if firm and right:
        t.firm_right += 1
        if "firm_at" not in state:
            state["firm_at"] = k + 1
    elif firm:
        t.firm_wrong += 1
        state["wrong"] = True
    elif lamp is not None and lamp.uid is not None:
        if right:
            t.tentative_right += 1
        else:
            t.tentative_wrong += 1
    # stray detections answered firm are wrong too
    for d in res.lamps:
        if d is not lamp and d.uid is not None and not d.ambiguous:
            t.firm_wrong += 1
            state["wrong"] = True
    state["last_right"] = firm and right


def close_drive(drive: Drive, t: Tally, state: dict[str, object], tracker: LampTracker) -> None:
    t.drives += 1
    t.decodes += tracker.decodes
    if not drive.registered:
        t.absent_drives += 1
        t.absent_wrong += int(bool(state.get("wrong")))
    t.drives_wrong += int(bool(state.get("wrong")))
    t.drives_right += int(bool(state.get("last_right")))
    if drive.registered:
        lo = min(int(drive.periods[0] * 5) * 20, 80)  # 40-59, 60-79, 80-100 %
        key = f"{lo}-{lo + 19 if lo < 80 else 100} %"
        cell = t.by_extent.setdefault(key, [0, 0])
        cell[0] += 1
        cell[1] += int(bool(state.get("last_right")))
    if "firm_at" in state:
        t.frames_to_firm.append(int(state["firm_at"]))  # type: ignore[call-overload]


def _pct(a: int, b: int) -> str:
    return f"{100.0 * a / b:.1f} %" if b else "-"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--drives", type=int, default=60)
    ap.add_argument("--frames", type=int, default=8, help="frames per drive")
    ap.add_argument("--absent", type=int, default=4, help="one drive in this many: the lamp "
                    "is not in the registry (0: never)")  # fmt: skip
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", choices=("today", "accumulated"), default=None)
    ap.add_argument("--rule", default="", help="also a variant of the views' decision rule: "
                    "ViewRule fields, e.g. floor_check=0,pool_new=128")  # fmt: skip
    ap.add_argument("--out", type=Path, default=Path("var/bench"))
    args = ap.parse_args(argv)
    if args.drives < 1 or args.frames < 1:
        ap.error("--drives >= 1 and --frames >= 1")
    gen = np.random.default_rng([args.seed, 19])
    registry = sorted(f"{int(x):04d}" for x in gen.choice(10000, 100, replace=False))
    reg_lamps = [RegistryLamp(u, unit_us=UNIT_US) for u in registry]
    modes: dict[str, dict[str, object]] = {"today": {}, "accumulated": {"accumulate": True}}
    if args.rule:  # a variant of the decision rule, e.g. "floor_check=0,pool_new=128"
        fields = {k: type(getattr(ViewRule(), k))(float(v)) for k, v in
                  (kv.split("=") for kv in args.rule.split(","))}  # fmt: skip
        modes[f"accumulated {args.rule}"] = {"accumulate": True, "rule": ViewRule(**fields)}
    if args.only:
        modes = {m: kw for m, kw in modes.items() if m.startswith(args.only)}
    tallies = {m: Tally() for m in modes}
    t0 = time.perf_counter()
    periods: list[float] = []
    for dr in range(args.drives):
        absent = args.absent > 0 and dr % args.absent == args.absent - 1
        drive = make_drive(args.seed, dr, args.frames, registry, absent)
        periods += drive.periods
        trackers = {m: LampTracker(**kw) for m, kw in modes.items()}  # type: ignore[arg-type]
        states: dict[str, dict[str, object]] = {m: {} for m in modes}
        if dr == 0:  # the decoders' one-time tables, outside the timings
            decode_image(drive.frames[0].image, row_time_us=drive.frames[0].row_time_us,
                         registry=reg_lamps, tracker=LampTracker(accumulate=True)
                         if "accumulated" in modes else None)  # fmt: skip
        for k, render in enumerate(drive.frames):
            for m in modes:
                run_frame(render, reg_lamps, trackers[m], drive, tallies[m], k, states[m])
        for m in modes:
            close_drive(drive, tallies[m], states[m], trackers[m])
        if (dr + 1) % 10 == 0 or dr + 1 == args.drives:
            print(f"  drive {dr + 1}/{args.drives} ({time.perf_counter() - t0:.0f} s)", flush=True)
    lines = [
        f"# Partial views over sequences ({args.drives} drives x {args.frames} frames, seed "
        f"{args.seed}; lamps showing {min(periods):.2f}-{max(periods):.2f} of a period, "
        f"1 drive in {args.absent} unregistered)",
        "",
        "| tracker | firm right (lamp-frames) | firm wrong | tentative right / wrong | "
        "drives right at the last frame (registered) | frames to firm median / p90 | "
        "unregistered lamp firmed up | CPU ms / frame median | p90 | max | decodes |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m, t in tallies.items():
        reg_drives = t.drives - t.absent_drives
        reg_frames = t.lamp_frames - t.absent_drives * args.frames
        ftf = t.frames_to_firm
        lines.append(
            f"| {m} | {_pct(t.firm_right, reg_frames)} | {t.firm_wrong} "
            f"({_pct(t.firm_wrong, t.lamp_frames)}) | {t.tentative_right} / "
            f"{t.tentative_wrong} | {_pct(t.drives_right, reg_drives)} ({t.drives_right}/"
            f"{reg_drives}) | {np.median(ftf) if ftf else float('nan'):.0f} / "
            f"{np.percentile(ftf, 90) if ftf else float('nan'):.0f} | {t.absent_wrong}/"
            f"{t.absent_drives} | {np.median(t.cpu_ms):.1f} | {np.percentile(t.cpu_ms, 90):.1f} | "
            f"{max(t.cpu_ms):.1f} | {t.decodes} |"
        )
    keys = sorted({k for t in tallies.values() for k in t.by_extent})
    lines += [
        "",
        "registered drives right at the last frame, by the lamp's extent (of a period):",
        "",
        "| tracker | " + " | ".join(keys) + " |",
        "|---" * (len(keys) + 1) + "|",
    ]
    for m, t in tallies.items():
        cells = [t.by_extent.get(k, [0, 0]) for k in keys]
        lines.append(f"| {m} | " + " | ".join(f"{_pct(c[1], c[0])} ({c[1]}/{c[0]})" for c in cells)
                     + " |")  # fmt: skip
    lines.append("")
    lines.append(f"load {', '.join(f'{v:.2f}' for v in os.getloadavg())}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "partial_views.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
