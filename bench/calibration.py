"""Lamp-map calibration benchmark: four simulated sites, the survey pipeline with its defaults
(no hand-set parameter: no lamp height, no spacing, no pixel noise given).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python -m bench.calibration [--quick] [--runs 3] [--seed 0]
        [--only SITE[/ROUTE] ...]

Run ``r`` of route ``ri`` of site ``si`` draws its survey from ``default_rng([seed, si, ri, r])``:
every run of every row its own stream, so ``--seed 1`` (or any other) gives surveys that share
nothing with ``--seed 0`` (held-out seeds).

Sites, all seen by an RPi-like 3280 x 2464 camera (:func:`app.positioning.synth.survey.rpi_camera`):

- *bed*: the test bed of *Real-time VLP on a Raspberry Pi* (docs/references.md): 9 ITF lamps
  0.62 m apart at 2.04 m; the robot camera 15 cm up stops under each lamp for 8 frames; pose
  noise 2 cm and 1 deg (slowly varying drift), pixel noise 0.5 px.
- *fdma*: the site of *Calibrating a VLP system with a mobile robot*: 4 FDMA lamps (1.57, 2.03,
  2.87, 4.92 kHz) about 1.4 m apart at 1.5 m, camera at 0.2 m, stop-and-go and zig-zag routes.
- *warehouse*: 40 ITF lamps (8 x 5, 2.5 m apart) at 4 m, camera at 0.5 m, stop-and-go.
- *mixed*: 4 x 3 lamps 1.5 m apart at 3 m, the corners FDMA, the rest ITF; camera at 0.3 m.
- *bed-odometry*, *mixed-odometry*: the bed and the mixed site's stop-and-go route surveyed
  by a robot with dead reckoning only (odometry, no external reference: its pose error a
  random walk, 1 cm per sqrt(m) travelled and 0.5 deg per sqrt(m) in heading, the growing
  covariance reported as an odometry node propagates it). Not sites of the issue: their rows
  are not judged by its goals.

Noise elsewhere as :class:`app.positioning.synth.survey.SurveyNoise` (3 % missed, 2 % wrong
identity, 1 % spurious blobs per frame, 100 Hz FDMA frequency noise; blur and pose/image sync
error while moving).

Metrics per row (pooled over runs): lamps right (every true lamp found, none invented), the
paper's frame-free pairwise horizontal distance error ``|d_true_ij - d_est_ij|`` (mean, p80,
max), FDMA frequency error, height error (mean and max of ``|z_est - z_true|`` over lamps,
and the share within 2 cm), sigma consistency (the fraction of lamps within 2 sigma: horizontal
error <= 2 ``spread_m`` and height error <= 2 sigma_z, in the robot's map frame; a Gaussian error
with exactly the reported covariance passes this joint test 91-94 % of the time, not 100 %: the
horizontal radius holds 95-98 %, the height 95 %; and the mean Mahalanobis distance
``e^T C^-1 e`` of the 3-D errors, 3 when the covariance is right, larger when too small) and
solve time. Lamps of one survey share its pose drift, so their errors are correlated: the
sigma figures need many runs before a row's 2 % means anything: the table gives the share
``+-`` its standard error over surveys (the survey, not the lamp, is the independent unit; on the
bed it is still about 4 % with 30 runs). A timing row solves the first 500 samples of the
warehouse survey. The full mode (no ``--quick``) also closes the loop: camera positioning with
the calibrated map vs the true map. On a shared machine run it with ``OPENBLAS_NUM_THREADS=1``:
BLAS threads contending for busy cores make small solves 50x slower.

``--baseline REF`` solves every survey a second time with the refinement
(``app/positioning/calibration/bundle.py``) as it was at git ``REF``, the rest of the pipeline as
it is now, and prints the two side by side: same surveys, same process, so the accuracy and the
solve-time ratio compare like with like.
"""

from __future__ import annotations

import argparse
import inspect
import math
import platform
import subprocess
import sys
import time
import types
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import MISSING, dataclass, field, fields
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np

from app.positioning.calibration import survey as survey_module
from app.positioning.calibration.align import pairwise_distance_errors
from app.positioning.calibration.bundle import BundleResult
from app.positioning.calibration.survey import (
    CalibrationConfig,
    SurveyResult,
    calibrate_survey,
)
from app.positioning.camera import CameraModel
from app.positioning.geometry import Pose, gravity_in_camera
from app.positioning.pose.solve import solve_pose
from app.positioning.synth import survey as ss

REPO = Path(__file__).resolve().parents[1]

PAPER = {"mean_cm": 6.0, "p80_cm": 10.0, "freq_hz": 124.5}
GOALS = {"bed": 1.0, "warehouse": 1.0, "fdma": 2.0, "mixed": 2.0}  # pairwise mean, cm
P80_GOAL_CM = 2.0  # bed and warehouse
HEIGHT_GOAL_CM = 2.0
CONSISTENT_GOAL = 0.9
SECONDS_500_GOAL = 2.0
#: The dead-reckoned rows' odometry: 1 cm per sqrt(m) travelled, heading 0.5 deg per sqrt(m)
#: (SurveyNoise's defaults for the rest); not sites of the issue, so not judged by its goals.
ODOMETRY_M_PER_SQRT_M = 0.01


@dataclass(frozen=True)
class Scene:
    name: str
    lamps: list[ss.SimLamp]
    camera_height_m: float
    bounds: tuple[float, float, float, float]
    routes: dict[str, Callable[[], ss.Route]]
    noise: ss.SurveyNoise = field(default_factory=ss.SurveyNoise)


def scenes() -> list[Scene]:
    bed = ss.rpi_bed_lamps()
    stops = np.array([lamp.position[:2] for lamp in bed])
    fdma_b = (-0.3, -0.3, 1.85, 1.8)
    wh_b = (-0.5, -0.5, 18.0, 10.5)
    mix_b = (-0.5, -0.5, 5.0, 3.5)
    return [
        Scene(
            "bed",
            bed,
            0.15,
            (-0.9, -0.9, 0.9, 0.9),
            {"stops x8": lambda: ss.stops_route(stops, frames_per_stop=8)},
            ss.SurveyNoise(pose_sigma_m=0.02, yaw_sigma_deg=1.0, pixel_sigma=0.5),
        ),
        Scene(
            "fdma",
            ss.paper_fdma_lamps(),
            0.2,
            fdma_b,
            {
                "stop_and_go": lambda: ss.stop_and_go_route(fdma_b, 0.2, 0.1),
                "zigzag": lambda: ss.zigzag_route(fdma_b, 0.2, speed_mps=0.3),
            },
        ),
        Scene(
            "warehouse",
            ss.warehouse_itf_lamps(),
            0.5,
            wh_b,
            {"stop_and_go": lambda: ss.stop_and_go_route(wh_b, 0.5, 0.25)},
        ),
        Scene(
            "mixed",
            ss.mixed_site_lamps(),
            0.3,
            mix_b,
            {
                "stop_and_go": lambda: ss.stop_and_go_route(mix_b, 0.4, 0.2),
                "zigzag": lambda: ss.zigzag_route(mix_b, 0.4, speed_mps=0.3),
            },
        ),
        # dead reckoning (after the four sites: their surveys keep their random streams)
        Scene(
            "bed-odometry",
            bed,
            0.15,
            (-0.9, -0.9, 0.9, 0.9),
            {"stops x8": lambda: ss.stops_route(stops, frames_per_stop=8)},
            ss.SurveyNoise(pixel_sigma=0.5, odometry_m_per_sqrt_m=ODOMETRY_M_PER_SQRT_M),
        ),
        Scene(
            "mixed-odometry",
            ss.mixed_site_lamps(),
            0.3,
            mix_b,
            {"stop_and_go": lambda: ss.stop_and_go_route(mix_b, 0.4, 0.2)},
            ss.SurveyNoise(odometry_m_per_sqrt_m=ODOMETRY_M_PER_SQRT_M),
        ),
    ]


@dataclass
class Agg:
    pair_errs: list[float] = field(default_factory=list)
    count_ok: int = 0
    runs: int = 0
    freq_errs: list[float] = field(default_factory=list)
    height_errs: list[float] = field(default_factory=list)
    within: list[bool] = field(default_factory=list)
    mahal: list[float] = field(default_factory=list)
    survey_within: list[float] = field(default_factory=list)
    cpu: list[float] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    samples: list[int] = field(default_factory=list)
    counts: list[int] = field(default_factory=list)
    invented: int = 0
    missed: int = 0

    def row(self) -> dict[str, float]:
        e = np.asarray(self.pair_errs) * 100
        f = np.asarray(self.freq_errs)
        h = np.abs(np.asarray(self.height_errs)) * 100
        return {
            "mean_cm": float(e.mean()) if e.size else math.nan,
            "p80_cm": float(np.percentile(e, 80)) if e.size else math.nan,
            "max_cm": float(e.max()) if e.size else math.nan,
            "within10": float(np.mean(e <= 10.0)) if e.size else math.nan,
            "freq_hz": float(f.mean()) if f.size else math.nan,
            "freq_max_hz": float(f.max()) if f.size else math.nan,
            "height_cm": float(h.mean()) if h.size else math.nan,
            "height_max_cm": float(h.max()) if h.size else math.nan,
            "height_2cm": float(np.mean(h <= HEIGHT_GOAL_CM)) if h.size else math.nan,
            "mahal": float(np.mean(self.mahal)) if self.mahal else math.nan,
            "within2s": float(np.mean(self.within)) if self.within else math.nan,
            "within2s_se": (
                float(np.std(self.survey_within, ddof=1) / math.sqrt(len(self.survey_within)))
                if len(self.survey_within) > 1
                else math.nan
            ),
            "s_per_run": float(np.mean(self.seconds)) if self.seconds else math.nan,
            "s_max": float(np.max(self.seconds)) if self.seconds else math.nan,
            "cpu_per_run": float(np.mean(self.cpu)) if self.cpu else math.nan,
            "samples": float(np.mean(self.samples)) if self.samples else math.nan,
        }


def evaluate(result: SurveyResult, survey: ss.SimulatedSurvey, agg: Agg, seconds: float) -> None:
    truth = survey.lamps_map
    pairs = ss.match_lamps(result, truth)
    agg.runs += 1
    agg.seconds.append(seconds)
    agg.samples.append(len(survey.samples))
    agg.counts.append(len(result.lamps))
    agg.count_ok += int(len(result.lamps) == len(truth) and len(pairs) == len(truth))
    agg.invented += len(result.lamps) - len(pairs)
    agg.missed += len(truth) - len(pairs)
    if len(pairs) >= 2:
        t = np.array([truth[i].position for i, _ in pairs])
        e = np.array([result.lamps[j].position for _, j in pairs])
        agg.pair_errs += pairwise_distance_errors(t, e, dims=2).tolist()
    first = len(agg.within)
    for i, j in pairs:
        lamp = result.lamps[j]
        fe, ft = lamp.frequency_hz, truth[i].frequency_hz
        if fe is not None and ft is not None:
            agg.freq_errs.append(abs(fe - ft))
        err = lamp.position - truth[i].position
        agg.height_errs.append(float(err[2]))
        sz = math.sqrt(max(0.0, float(lamp.cov[2, 2])))
        agg.within.append(
            bool(math.hypot(err[0], err[1]) <= 2 * lamp.spread_m and abs(err[2]) <= 2 * sz)
        )
        try:
            agg.mahal.append(float(err @ np.linalg.solve(lamp.cov, err)))
        except np.linalg.LinAlgError:
            agg.mahal.append(math.inf)
    if len(agg.within) > first:
        agg.survey_within.append(float(np.mean(agg.within[first:])))


def positioning(
    scene: Scene,
    camera: CameraModel,
    result: SurveyResult,
    survey: ss.SimulatedSurvey,
    rng: np.random.Generator,
    n: int = 300,
) -> dict[str, dict[str, float]]:
    """Camera positions at ``n`` random poses solved with the true and the calibrated map."""
    truth = survey.lamps_map
    pairs = dict(ss.match_lamps(result, truth))
    world = np.vstack([lamp.position for lamp in truth])
    est = np.vstack(
        [
            result.lamps[pairs[i]].position if i in pairs else world[i] * np.nan
            for i in range(len(truth))
        ]
    )
    xmin, ymin, xmax, ymax = scene.bounds
    errs: dict[str, list[float]] = {"true map": [], "calibrated map": []}
    tried = 0
    while tried < n:
        x, y = rng.uniform(xmin, xmax), rng.uniform(ymin, ymax)
        pose = Pose.from_ypr(
            x,
            y,
            scene.camera_height_m,
            rng.uniform(-180, 180),
            rng.normal(0, 1.0),
            rng.normal(0, 1.0),
        )
        uv, front = camera.project(world, pose)
        pc = pose.world_to_camera(world)
        vis = (
            front
            & camera.in_image(uv, 40.0)
            & (np.abs(pc[:, :2]).max(axis=1) < 0.8 * np.maximum(pc[:, 2], 1e-9))
        )
        if vis.sum() < 2:
            continue
        tried += 1
        px = uv[vis] + rng.normal(0, 1.0, (int(vis.sum()), 2))
        g = gravity_in_camera(pose.r_wc)
        for name, m in (("true map", world), ("calibrated map", est)):
            w = m[vis]
            ok = np.all(np.isfinite(w), axis=1)
            sol = solve_pose(w[ok], px[ok], camera, gravity_cam=g, pixel_sigma=1.0)
            err = (
                float(np.linalg.norm(sol.position[:2] - pose.position[:2]))
                if sol.ok and sol.position is not None
                else math.nan
            )
            errs[name].append(err)
    out = {}
    for name, e in errs.items():
        a = np.asarray(e)
        good = a[np.isfinite(a)] * 100
        out[name] = {
            "solved": float(np.isfinite(a).mean()),
            "mean_cm": float(good.mean()) if good.size else math.nan,
            "p80_cm": float(np.percentile(good, 80)) if good.size else math.nan,
        }
    return out


def draw(panels: list[tuple[str, list[ss.SimLamp], SurveyResult]], path: Path) -> None:
    """True (green) vs estimated (red) lamps; error vectors magnified 20x (yellow)."""
    tiles = []
    for title, truth, result in panels:
        w, h, pad = 900, 600, 60
        img = np.full((h, w, 3), 30, np.uint8)
        pts = np.vstack([lamp.position[:2] for lamp in truth])
        lo, hi = pts.min(axis=0) - 0.5, pts.max(axis=0) + 0.5
        s = min((w - 2 * pad) / (hi[0] - lo[0]), (h - 2 * pad) / (hi[1] - lo[1]))

        def px(p: np.ndarray) -> tuple[int, int]:
            q = (p[:2] - lo) * s  # noqa: B023
            return int(pad + q[0]), int(h - pad - q[1])  # noqa: B023

        pairs = ss.match_lamps(result, truth)
        for i, j in pairs:
            t, e = truth[i].position, result.lamps[j].position
            cv2.circle(img, px(t), 9, (80, 220, 80), 2, cv2.LINE_AA)
            cv2.arrowedLine(img, px(t), px(t + 20 * (e - t)), (0, 220, 255), 2, cv2.LINE_AA, 0, 0.2)
            cv2.drawMarker(img, px(t + (e - t)), (60, 60, 255), cv2.MARKER_CROSS, 12, 2)
            err = 100 * float(np.linalg.norm(e[:2] - t[:2]))
            cv2.putText(
                img,
                f"{err:.1f}",
                (px(t)[0] + 10, px(t)[1] - 10),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.4,
                (200, 200, 200),
                1,
                cv2.LINE_AA,
            )
        cv2.putText(
            img, title, (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA
        )
        cv2.putText(
            img,
            "green: true, red: estimated, yellow: error x20 (labels: cm)",
            (10, h - 15),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.45,
            (200, 200, 200),
            1,
            cv2.LINE_AA,
        )
        tiles.append(img)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.hstack(tiles))


def baseline_bundle(ref: str) -> Callable[..., object]:
    """``adjust_bundle`` of ``app/positioning/calibration/bundle.py`` at git ``ref``, called with
    the keyword arguments it knows (a newer pipeline may pass more)."""
    src = subprocess.run(
        ["git", "-C", str(REPO), "show", f"{ref}:app/positioning/calibration/bundle.py"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    mod = types.ModuleType(f"bundle_at_{ref.replace('/', '_')}")
    sys.modules[mod.__name__] = mod  # dataclasses look their module up
    exec(compile(src, f"{ref}:app/positioning/calibration/bundle.py", "exec"), mod.__dict__)
    fn = mod.adjust_bundle
    known = set(inspect.signature(fn).parameters)
    # what today's result has and the old one may lack: their defaults
    later = {
        f.name: f.default_factory() if f.default is MISSING else f.default  # type: ignore[misc]
        for f in fields(BundleResult)
        if f.default is not MISSING or f.default_factory is not MISSING
    }

    def call(*args: object, **kwargs: object) -> object:
        res = fn(*args, **{k: v for k, v in kwargs.items() if k in known})
        return types.SimpleNamespace(**(later | vars(res)))

    return call


@contextmanager
def bundle_of(fn: Callable[..., object] | None) -> Iterator[None]:
    """Run the pipeline with ``fn`` as its refinement (None: its own)."""
    if fn is None:
        yield
        return
    own = survey_module.adjust_bundle
    survey_module.adjust_bundle = fn  # type: ignore[assignment]
    try:
        yield
    finally:
        survey_module.adjust_bundle = own


def _pair(a: dict[str, float], b: dict[str, float], key: str, scale: float, digits: int) -> str:
    return f"{fmt(scale * a[key], digits)} -> {fmt(scale * b[key], digits)}"


def compare_table(ref: str, rows: list[tuple[str, str, Agg]], base: list[Agg]) -> str:
    """The baseline (``ref``) and the working tree on the same surveys, row by row."""
    lines = [
        f"| site, route | surveys | lamps right | pairwise mean / p80 / max cm | height err "
        f"mean (max) cm | height <= 2 cm | within 2 sigma | cpu s/run (each: {ref} -> now) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (scene_name, kind, now), old in zip(rows, base, strict=True):
        a, b = old.row(), now.row()

        lines.append(
            f"| {scene_name}, {kind} | {now.runs} | {old.count_ok} -> {now.count_ok} | "
            f"{fmt(a['mean_cm'])} / {fmt(a['p80_cm'])} / {fmt(a['max_cm'])} -> "
            f"{fmt(b['mean_cm'])} / {fmt(b['p80_cm'])} / {fmt(b['max_cm'])} | "
            f"{fmt(a['height_cm'])} ({fmt(a['height_max_cm'])}) -> "
            f"{fmt(b['height_cm'])} ({fmt(b['height_max_cm'])}) | "
            f"{_pair(a, b, 'height_2cm', 100, 1)} % | {_pair(a, b, 'within2s', 100, 1)} % | "
            f"{_pair(a, b, 'cpu_per_run', 1, 3)} (x {b['cpu_per_run'] / a['cpu_per_run']:.2f}) |"
        )
    return "\n".join(lines)


def fmt(x: float, digits: int = 2) -> str:
    return "-" if not np.isfinite(x) else f"{x:.{digits}f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="1 run per row, no positioning loop")
    ap.add_argument("--out", type=Path, default=REPO / "var" / "bench")
    ap.add_argument(
        "--only",
        nargs="+",
        default=None,
        metavar="SITE[/ROUTE]",
        help="run these rows only (e.g. bed fdma/zigzag); the goals are then not judged",
    )
    ap.add_argument(
        "--baseline",
        metavar="GITREF",
        default=None,
        help="also solve every survey with bundle.py as of GITREF and compare (same surveys)",
    )
    args = ap.parse_args(argv)
    baseline = baseline_bundle(args.baseline) if args.baseline else None
    runs = 1 if args.quick else args.runs
    t_start = time.perf_counter()
    camera = ss.rpi_camera()
    config = CalibrationConfig()  # the defaults: nothing hand-set
    rows: list[tuple[str, str, Agg]] = []
    loop_rows: list[tuple[str, str, dict[str, float]]] = []
    panels: list[tuple[str, list[ss.SimLamp], SurveyResult]] = []
    rng_pos = np.random.default_rng(args.seed + 999)
    timing = Agg()
    base_rows: list[Agg] = []
    base_timing = Agg()
    for si, scene in enumerate(scenes()):
        for ri, (kind, make_route) in enumerate(scene.routes.items()):
            if args.only and not {scene.name, f"{scene.name}/{kind}"} & set(args.only):
                continue
            route = make_route()
            agg = Agg()
            base = Agg()
            for run in range(runs):
                survey = ss.simulate_survey(
                    scene.lamps,
                    camera,
                    route,
                    camera_height_m=scene.camera_height_m,
                    noise=scene.noise,
                    rng=np.random.default_rng([args.seed, si, ri, run]),
                )
                for fn, into, into_timing in ((None, agg, timing), (baseline, base, base_timing)):
                    if into is base and baseline is None:
                        continue
                    with bundle_of(fn):
                        t0, c0 = time.perf_counter(), time.process_time()
                        got = calibrate_survey(survey.samples, camera, config)
                        into.cpu.append(time.process_time() - c0)
                        evaluate(got, survey, into, time.perf_counter() - t0)
                        if fn is None:
                            res = got
                        if scene.name == "warehouse":
                            part = survey.samples[:500]
                            t0, c0 = time.perf_counter(), time.process_time()
                            calibrate_survey(part, camera, config)
                            into_timing.cpu.append(time.process_time() - c0)
                            into_timing.seconds.append(time.perf_counter() - t0)
                            into_timing.samples.append(len(part))
                if run == 0 and ri == 0:
                    panels.append((f"{scene.name}, {kind}, defaults", survey.lamps_map, res))
                    if not args.quick:
                        loop = positioning(scene, camera, res, survey, rng_pos)
                        loop_rows.append((scene.name, "true map", loop["true map"]))
                        loop_rows.append((scene.name, "calibrated", loop["calibrated map"]))
            rows.append((scene.name, kind, agg))
            base_rows.append(base)
    elapsed = time.perf_counter() - t_start

    head = (
        "| site | route | samples | lamps right | invented / missed | pairwise mean cm | p80 cm | "
        "max cm | <= 10 cm | freq err Hz (max) | height err cm (max) | height <= 2 cm | "
        "within 2 sigma | Mahalanobis (3) | s/run (cpu) |"
    )
    lines = [head, "|" + "---|" * 15]
    lines.append(
        f"| mobile-robot calibration paper (RPi) | - | - | - | - | {PAPER['mean_cm']:.0f} "
        f"(4 RPi) | > 80 % within {PAPER['p80_cm']:.0f} | 11 | > 80 % | "
        f"{PAPER['freq_hz']} (370) | - | - | - | - | - |"
    )
    worst = ("", math.inf)
    goal_ok = True
    for scene_name, kind, agg in rows:
        r = agg.row()
        if scene_name in GOALS:
            goal_ok &= agg.count_ok == agg.runs
            goal_ok &= r["mean_cm"] <= GOALS[scene_name]
            if scene_name in ("bed", "warehouse"):
                goal_ok &= r["p80_cm"] <= P80_GOAL_CM
            goal_ok &= r["height_max_cm"] <= HEIGHT_GOAL_CM
            goal_ok &= r["within2s"] >= CONSISTENT_GOAL
        if r["within2s"] < worst[1]:
            worst = (f"{scene_name} {kind}", r["within2s"])
        freq = (
            "-" if not np.isfinite(r["freq_hz"]) else f"{r['freq_hz']:.1f} ({r['freq_max_hz']:.0f})"
        )
        lines.append(
            f"| {scene_name} | {kind} | {r['samples']:.0f} | {agg.count_ok}/{agg.runs} | "
            f"{agg.invented} / {agg.missed} | {fmt(r['mean_cm'])} | {fmt(r['p80_cm'])} | "
            f"{fmt(r['max_cm'])} | {100 * r['within10']:.0f} % | {freq} | "
            f"{fmt(r['height_cm'])} ({fmt(r['height_max_cm'])}) | "
            f"{100 * r['height_2cm']:.0f} % | {100 * r['within2s']:.1f} % "
            f"+- {fmt(100 * r['within2s_se'], 1)} | "
            f"{fmt(r['mahal'])} | {r['s_per_run']:.2f} ({fmt(r['cpu_per_run'])}) |"
        )
    t500 = timing.row()
    goal_ok &= t500["s_max"] <= SECONDS_500_GOAL
    timing_line = (
        f"Solve time of a {t500['samples']:.0f}-sample survey (the warehouse's first 500 "
        f"samples): mean {t500['s_per_run']:.2f} s, max {t500['s_max']:.2f} s "
        f"(cpu {t500['cpu_per_run']:.2f} s)"
        if timing.seconds
        else "Solve time of a 500-sample survey: not run (the warehouse was left out)"
    )
    verdict = (
        "Goals (defaults only: every lamp, none invented; pairwise mean <= 1 cm on bed and "
        "warehouse, <= 2 cm on fdma and mixed; p80 <= 2 cm on bed and warehouse; height within "
        f"2 cm; >= 90 % within 2 sigma; <= 2 s for 500 samples; the dead-reckoned rows "
        f"not judged): "
        f"{'not judged (--only)' if args.only else 'MET' if goal_ok else 'NOT MET'}"
    )
    loop_lines = ["| site | map | solved | position mean cm | p80 cm |", "|---|---|---|---|---|"]
    for scene_name, name, m in loop_rows:
        loop_lines.append(
            f"| {scene_name} | {name} | {100 * m['solved']:.0f} % | {fmt(m['mean_cm'])} | "
            f"{fmt(m['p80_cm'])} |"
        )
    lines.append("")
    lines.append(f"Worst row within 2 sigma: {worst[0]}, {100 * worst[1]:.1f} %")
    table = "\n".join(lines)
    loop_table = "\n".join(loop_lines)
    print(table)
    print()
    print(timing_line)
    print(verdict)
    compare = ""
    if args.baseline:
        b500, n500 = base_timing.row(), timing.row()
        compare = compare_table(args.baseline, rows, base_rows)
        if base_timing.cpu:
            compare += (
                f"\n\n500-sample solve, cpu s (mean, max wall): {args.baseline} "
                f"{b500['cpu_per_run']:.3f} ({b500['s_max']:.2f}) -> now "
                f"{n500['cpu_per_run']:.3f} ({n500['s_max']:.2f}), "
                f"x {n500['cpu_per_run'] / b500['cpu_per_run']:.2f}"
            )
        print()
        print(f"Against {args.baseline} (bundle.py only), the same surveys:")
        print(compare)
    if loop_rows:
        print()
        print(loop_table)
    print(f"\n{runs} runs per row, seed {args.seed}, {elapsed:.1f} s total")

    args.out.mkdir(parents=True, exist_ok=True)
    png = args.out / "calibration.png"
    draw(panels, png)
    md = [
        "# Lamp-map calibration benchmark",
        "",
        f"{datetime.now(UTC).isoformat(timespec='seconds')}, {platform.platform()}, "
        f"python {platform.python_version()}; `python -m bench.calibration "
        f"{'--quick' if args.quick else f'--runs {runs}'} --seed {args.seed}` "
        f"({elapsed:.1f} s).",
        "",
        "Simulated surveys (app.positioning.synth.survey), RPi-like 3280 x 2464 camera, the "
        "pipeline with its defaults (CalibrationConfig()). Pairwise errors are horizontal, "
        "pooled over all runs of a row; height errors and 'within 2 sigma' per lamp, in the "
        "robot's map frame.",
        "",
        table,
        "",
        timing_line,
        "",
        verdict,
        "",
    ]
    if compare:
        md += [f"## Against {args.baseline} (bundle.py only), the same surveys", "", compare, ""]
    if loop_rows:
        md += [
            "## Closing the loop: positioning with the calibrated map",
            "",
            "solve_pose at 300 random camera poses (1 px noise, 1 deg tilt, exact gravity), same "
            "pixels for both maps; the map frame is the world frame in the simulation.",
            "",
            loop_table,
            "",
        ]
    md += [f"![true vs estimated lamps]({png.name})", ""]
    (args.out / "calibration.md").write_text("\n".join(md))
    print(f"wrote {args.out / 'calibration.md'} and {png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
