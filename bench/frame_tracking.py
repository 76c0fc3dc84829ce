"""Whole frames of a moving camera, decoded frame by frame with and without lamp tracking
(``LampTracker``, as ``POST /agents/{id}/frames`` and ``vlp agent`` run it): CPU per frame,
position error, lamps identified and wrong identities.

Each drive is one camera (its imaging settings drawn once from the randomised domain, as a
real camera keeps them) over seed A's 3 x 3 bed: 10 Hz frames, the robot at 0.3 m/s turning
2 degrees a frame, its camera's tilt wandering 0.3 degrees a frame (up to 3), motion blur up
to 6 px, gravity given. All three (every frame decoded; tracked as the service ran it;
tracked with partial views accumulated, ``LampTracker(accumulate=True)``, as it runs it now)
see the same frames, in one run, frame after frame alternating (the machine is shared).

    python -m bench.frame_tracking            # 12 drives x 20 frames
    python -m bench.frame_tracking --drives 4 --frames 10
"""

from __future__ import annotations

import argparse
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.positioning.camera import CameraModel
from app.positioning.decoding.tracking import LampTracker
from app.positioning.geometry import Pose, gravity_in_camera
from app.positioning.pose.locate import MapLamp, locate_image
from app.positioning.synth.domain import (
    BED_DIAMETER_M,
    BED_LAMP_Z_M,
    BED_SPACING_M,
    Blur,
    Range,
    domain_frame,
    draw_imaging,
)
from app.positioning.synth.render import RenderLamp
from bench.decode import plot

UNIT_US = 50.0


@dataclass
class Tally:
    cpu_ms: list[float] = field(default_factory=list)
    err_cm: list[float] = field(default_factory=list)
    frames: int = 0
    positioned: int = 0
    wrong: int = 0
    firm: int = 0  # lamps identified firmly and right (not tentative)
    tentative: int = 0
    decodes: int = 0


def _drive(seed: int, frames: int) -> tuple[list[MapLamp], list[tuple[object, Pose]]]:
    gen = np.random.default_rng([seed, 77])
    draw = draw_imaging(gen, narrow_rows=Range(2.0, 4.0))
    f = float(gen.uniform(1000.0, 1400.0))
    cam = CameraModel(width=1600, height=1200, fx=f, fy=f, cx=799.5, cy=599.5)
    uids = [f"{int(x):04d}" for x in gen.choice(10000, 9, replace=False)]
    positions = [((i - 1) * BED_SPACING_M, (j - 1) * BED_SPACING_M, BED_LAMP_Z_M)
                 for i in range(3) for j in range(3)]  # fmt: skip
    lamps = [RenderLamp(u, p, diameter_m=BED_DIAMETER_M, unit_us=UNIT_US)
             for u, p in zip(uids, positions, strict=True)]  # fmt: skip
    maps = [MapLamp(u, p, unit_us=UNIT_US) for u, p in zip(uids, positions, strict=True)]
    x, y = float(gen.uniform(-0.6, 0.0)), float(gen.uniform(-0.6, 0.6))
    yaw = float(gen.uniform(-180, 180))
    heading = float(gen.uniform(-30, 30))  # of travel, degrees from +x
    z = float(gen.uniform(0.1, 0.6))
    out = []
    pitch = roll = 0.0
    for k in range(frames):
        # the camera's tilt wanders (a robot on a floor: a few tenths of a degree a frame)
        pitch = float(np.clip(pitch + gen.normal(0.0, 0.3), -3.0, 3.0))
        roll = float(np.clip(roll + gen.normal(0.0, 0.3), -3.0, 3.0))
        d = 0.03 * k  # 0.3 m/s at 10 Hz
        pose = Pose.from_ypr(
            x + d * math.cos(math.radians(heading)),
            y + d * math.sin(math.radians(heading)),
            z,
            yaw_deg=yaw + 2.0 * k,
            pitch_deg=pitch,
            roll_deg=roll,
        )
        blur = Blur(
            motion_px=float(gen.uniform(0.0, 6.0)), to_stripes_deg=float(gen.uniform(0, 180))
        )
        render = domain_frame(cam, pose, lamps, draw, blur=blur, unit_us=UNIT_US, rng=gen)
        out.append((render, pose))
    return maps, out


def _locate(render: object, maps: list[MapLamp], tracker: LampTracker | None, t: Tally) -> None:
    r = render  # a DomainRender
    c = time.process_time()
    res = locate_image(
        r.image,
        r.camera,
        maps,
        gravity_cam=gravity_in_camera(r.pose.r_wc),
        tracker=tracker,  # type: ignore[attr-defined]
    )
    t.cpu_ms.append((time.process_time() - c) * 1e3)
    t.frames += 1
    truths = {tr.uid: tr for tr in r.truths if tr.visible}  # type: ignore[attr-defined]
    for d in res.decoded.lamps:
        if d.uid is None or d.ambiguous:
            t.tentative += int(d.uid is not None)
            continue
        tr = truths.get(d.uid)
        if (
            tr is None
            or math.hypot(d.center[0] - tr.center_uv[0], d.center[1] - tr.center_uv[1])
            > 0.5 * tr.diameter_px
        ):
            t.wrong += 1
        else:
            t.firm += 1
    sol = res.solution
    if sol.ok and sol.position is not None:
        t.positioned += 1
        truth = r.pose.position  # type: ignore[attr-defined]
        t.err_cm.append(100 * float(np.linalg.norm(sol.position - truth)))


def _q(v: list[float], q: float) -> str:
    return f"{np.percentile(v, q):.1f}" if v else "-"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--drives", type=int, default=12)
    ap.add_argument("--frames", type=int, default=20, help="frames per drive (10 Hz)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("var/bench"))
    args = ap.parse_args(argv)
    if args.drives < 1 or args.frames < 2:
        ap.error("--drives >= 1 and --frames >= 2")
    plain, tracked, accum = Tally(), Tally(), Tally()
    t0 = time.perf_counter()
    for dr in range(args.drives):
        maps, frames = _drive(args.seed + dr, args.frames)
        tracker = LampTracker(decode_unreliable=False)  # as the service ran it
        # as it runs it now: partial views accumulated over frames
        acc_tracker = LampTracker(decode_unreliable=False, accumulate=True)
        # one warm-up decode of the drive's camera for both (its tables), outside the timings
        locate_image(frames[0][0].image, frames[0][0].camera, maps)  # type: ignore[attr-defined]
        for render, _pose in frames:
            _locate(render, maps, None, plain)
            _locate(render, maps, tracker, tracked)
            _locate(render, maps, acc_tracker, accum)
        tracked.decodes += tracker.decodes
        accum.decodes += acc_tracker.decodes
        print(f"  drive {dr + 1}/{args.drives} ({time.perf_counter() - t0:.0f} s)", flush=True)
    lines = [
        f"# Lamp tracking over whole frames ({args.drives} drives x {args.frames} frames, "
        f"seed {args.seed})",
        "",
        "| decoding | CPU ms / frame median | p90 | max | positioned | error cm mean | max | "
        "wrong identities | firm right / tentative (lamp-frames) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, t in (("every frame decoded", plain), ("tracked (LampTracker)", tracked),
                    ("tracked, partial views accumulated", accum)):  # fmt: skip
        e = t.err_cm
        lines.append(
            f"| {name} | {_q(t.cpu_ms, 50)} | {_q(t.cpu_ms, 90)} | {max(t.cpu_ms):.1f} | "
            f"{100 * t.positioned / t.frames:.1f} % | {np.mean(e) if e else float('nan'):.2f} | "
            f"{max(e) if e else float('nan'):.2f} | {t.wrong} | {t.firm} / {t.tentative} |"
        )
    lines.append("")
    lines.append(
        f"tracked: {tracked.decodes} decoder runs for {tracked.frames} frames (accumulating: "
        f"{accum.decodes}); ratio of median "
        f"CPU {np.median(tracked.cpu_ms) / np.median(plain.cpu_ms):.2f}; load "
        f"{', '.join(f'{v:.2f}' for v in os.getloadavg())}"
    )
    args.out.mkdir(parents=True, exist_ok=True)
    top = float(np.percentile(plain.cpu_ms + tracked.cpu_ms + accum.cpu_ms, 95))
    ks = [round(top * i / 20, 1) for i in range(21)]
    cdf = {
        name: [100.0 * float(np.mean(np.asarray(t.cpu_ms) <= k)) for k in ks]
        for name, t in (("every frame", plain), ("tracked", tracked), ("accumulating", accum))
    }
    plot_path = args.out / "frame_tracking_cpu.png"
    plot(plot_path, "frames decoded within a CPU time", ks, cdf, xlabel="CPU ms per frame",
         ylabel="% of frames")  # fmt: skip
    lines.append(f"plot: {plot_path}")
    (args.out / "frame_tracking.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
