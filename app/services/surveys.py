"""Calibration surveys: collect a robot's samples, solve the lamp map, apply it atomically."""

from __future__ import annotations

import math
from collections.abc import Iterable
from datetime import UTC, datetime
from typing import Any

import numpy as np
from pydantic import ValidationError
from scipy.spatial import cKDTree
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.db.models import Lamp, Survey, SurveySampleRow
from app.positioning.calibration.align import align_to_anchors
from app.positioning.calibration.survey import (
    CalibrationConfig,
    Detection,
    SurveyResult,
    SurveySample,
    calibrate_survey,
)
from app.schemas.lamp import LampCreate
from app.schemas.survey import (
    ProposedLamp,
    SurveyApply,
    SurveyCreate,
    SurveyRead,
    SurveySampleIn,
    SurveySolve,
)
from app.services.agents import get_agent
from app.services.cameras import camera_from_spec
from app.services.errors import Conflict, Invalid, NotFound
from app.services.lamps import MIN_LAMP_SPACING_M, audit, ensure_floor, lamp_record

CONFIG_FIELDS = (
    "lamp_height_m",
    "center_radius_px",
    "refine_radius_px",
    "min_observations",
    "min_spacing_m",
    "min_frequency_spacing_hz",
)
# what a solve request may set besides (app.schemas.survey.SurveySolve): CalibrationConfig's
SOLVE_FIELDS = (
    *CONFIG_FIELDS,
    "frequency_bandwidth_hz",
    "pixel_sigma",
    "estimate_pixel_sigma",
    "default_pose_sigma",
    "tilt_sigma_deg",
    "pose_correlation_s",
    "pose_jitter_share",
    "pose_sync_s",
    "pose_model",
    "min_detect_ratio",
    "min_ray_spread_deg",
    "refine",
    "max_iterations",
)
FREQUENCY_MATCH = 0.05  # an FDMA lamp matches a registry lamp within 5 % of its frequency


def create_survey(session: Session, data: SurveyCreate, actor: str) -> Survey:
    agent = get_agent(session, data.agent_id)
    if agent.kind != "robot":
        raise Invalid(f"agent {agent.id} is a {agent.kind!r}; surveys are driven by robots")
    config = data.model_dump(include=set(CONFIG_FIELDS)) | {"camera": agent.camera}
    survey = Survey(agent_id=agent.id, floor=data.floor, config=config, created_by=actor)
    session.add(survey)
    session.commit()
    return survey


def get_survey(session: Session, survey_id: int) -> Survey:
    survey = session.get(Survey, survey_id)
    if survey is None:
        raise NotFound(f"survey {survey_id} not found")
    return survey


def list_surveys(session: Session) -> list[Survey]:
    return list(session.scalars(select(Survey).order_by(Survey.id.desc())))


def add_samples(session: Session, survey: Survey, samples: list[SurveySampleIn]) -> int:
    """Store samples (all or none); a solved survey goes back to open. Returns the total."""
    if survey.status == "applied":
        raise Conflict(f"survey {survey.id} was applied; open a new one")
    for i, sample in enumerate(samples):
        try:
            _to_sample(sample.model_dump())
        except ValueError as exc:
            raise Invalid(f"samples[{i}]: {exc}", index=i) from exc
    session.add_all(
        SurveySampleRow(
            survey_id=survey.id,
            ts=s.ts,
            pose=s.pose.model_dump(),
            detections=[d.model_dump() for d in s.detections],
        )
        for s in samples
    )
    if survey.status == "solved":
        survey.status, survey.result = "open", None
    session.commit()
    return sample_count(session, survey.id)


def sample_count(session: Session, survey_id: int) -> int:
    return (
        session.scalar(
            select(func.count(SurveySampleRow.id)).where(SurveySampleRow.survey_id == survey_id)
        )
        or 0
    )


def _to_sample(row: dict[str, Any]) -> SurveySample:
    pose = row["pose"]
    cov = np.array(pose["cov"], dtype=np.float64) if pose.get("cov") is not None else None
    return SurveySample(
        ts=float(row["ts"]),
        pose=(pose["x"], pose["y"], pose["z"], pose["yaw_deg"]),
        pose_cov=cov,
        pitch_deg=pose.get("pitch_deg", 0.0),
        roll_deg=pose.get("roll_deg", 0.0),
        detections=[
            Detection(d.get("uid"), d.get("frequency_hz"), d["u"], d["v"])
            for d in row["detections"]
        ],
    )


def solver_config(config: dict[str, Any]) -> CalibrationConfig:
    """The pipeline's settings from a survey's stored ``config`` (a missing or null field: the
    solver's default). Raises ``Invalid`` when they do not make a valid configuration."""
    kwargs: dict[str, Any] = {k: config[k] for k in SOLVE_FIELDS if config.get(k) is not None}
    if "default_pose_sigma" in kwargs:
        kwargs["default_pose_sigma"] = tuple(float(v) for v in kwargs["default_pose_sigma"])
    cfg = CalibrationConfig(**kwargs)
    try:
        cfg.validate()
    except ValueError as exc:
        raise Invalid(f"survey cannot be solved: {exc}") from exc
    return cfg


def solve_survey(session: Session, survey: Survey, settings: SurveySolve | None = None) -> Survey:
    """Run the pipeline over every stored sample and keep the proposed map. ``settings``: the
    solve request's fields, stored in the survey's config once the solve succeeds (left out:
    the survey's own; null: the solver's default)."""
    if survey.status == "applied":
        raise Conflict(f"survey {survey.id} was already applied")
    cfg = dict(survey.config)
    if settings is not None:
        cfg |= settings.model_dump(mode="json", exclude_unset=True)
    config = solver_config(cfg)
    rows = session.scalars(
        select(SurveySampleRow)
        .where(SurveySampleRow.survey_id == survey.id)
        .order_by(SurveySampleRow.ts, SurveySampleRow.id)
    )
    samples = [_to_sample({"ts": r.ts, "pose": r.pose, "detections": r.detections}) for r in rows]
    if not samples:
        raise Invalid("the survey has no samples yet")
    try:
        result = calibrate_survey(samples, camera_from_spec(cfg["camera"]), config)
    except ValueError as exc:
        raise Invalid(f"survey cannot be solved: {exc}") from exc
    survey.config = cfg
    survey.result = _result_json(result)
    survey.status, survey.solved_at = "solved", datetime.now(UTC)
    session.commit()
    return survey


def _key(uid: str | None, frequency_hz: float | None) -> str:
    return uid if uid is not None else f"f{round(frequency_hz or 0.0)}"


def _result_json(result: SurveyResult) -> dict[str, Any]:
    stats = {
        k: (v if not (isinstance(v, float) and not math.isfinite(v)) else None)
        for k, v in result.stats.__dict__.items()
    }
    return {
        "lamps": [
            {
                "key": _key(lp.uid, lp.frequency_hz),
                "uid": lp.uid,
                "frequency_hz": lp.frequency_hz,
                "x": float(lp.position[0]),
                "y": float(lp.position[1]),
                "z": float(lp.position[2]),
                "observations": lp.observations,
                "spread_m": float(lp.spread_m),
                "sigma_m": [math.sqrt(max(0.0, float(lp.cov[i, i]))) for i in range(3)],
                "cov": [[float(v) for v in row] for row in lp.cov],
                "views": lp.views,
                "height_from": lp.height_from,
            }
            for lp in result.lamps
        ],
        "dropped": [{"identity": d.identity, "reason": d.reason} for d in result.dropped],
        "stats": stats,
        "warnings": list(result.warnings),
    }


class _RegistryIndex:
    """The registry lamps that proposed lamps can match, read once: by uid (any floor), else an
    FDMA lamp of the survey's floor within FREQUENCY_MATCH of the frequency (the closest)."""

    def __init__(self, session: Session, floor: str, lamps: Iterable[dict[str, Any]]) -> None:
        self.floor = floor
        uids = sorted({lp["uid"] for lp in lamps if lp["uid"] is not None})
        self.by_uid: dict[str, Lamp] = {}
        for start in range(0, len(uids), 500):  # bound the IN list
            chunk = uids[start : start + 500]
            self.by_uid.update(
                (lamp.uid, lamp)
                for lamp in session.scalars(select(Lamp).where(Lamp.uid.in_(chunk)))
            )
        self.fdma = list(
            session.scalars(select(Lamp).where(Lamp.frequency_hz.is_not(None), Lamp.floor == floor))
        )
        self._fdma_ids = {id(lamp) for lamp in self.fdma}
        self._freqs: np.ndarray | None = None

    def match(self, lamp: dict[str, Any]) -> Lamp | None:
        if lamp["uid"] is not None:
            return self.by_uid.get(lamp["uid"])
        if not self.fdma:
            return None
        if self._freqs is None:
            self._freqs = np.array([float(c.frequency_hz or 0.0) for c in self.fdma])
        freq = float(lamp["frequency_hz"])
        err = np.abs(self._freqs - freq) / freq
        best = int(np.argmin(err))
        return self.fdma[best] if err[best] <= FREQUENCY_MATCH else None

    def add(self, lamp: Lamp) -> None:
        """A lamp the apply created or moved onto the floor: later proposed lamps match it too,
        as a query of the session would."""
        self.by_uid[lamp.uid] = lamp
        if lamp.frequency_hz is not None and lamp.floor == self.floor:
            if id(lamp) not in self._fdma_ids:
                self._fdma_ids.add(id(lamp))
                self.fdma.append(lamp)
                self._freqs = None


def survey_read(session: Session, survey: Survey) -> SurveyRead:
    out = SurveyRead(
        id=survey.id,
        agent_id=survey.agent_id,
        status=survey.status,  # type: ignore[arg-type]
        floor=survey.floor,
        config={k: v for k, v in survey.config.items() if k != "camera"},
        samples=sample_count(session, survey.id),
        created_at=survey.created_at,
        created_by=survey.created_by,
        solved_at=survey.solved_at,
        applied_at=survey.applied_at,
        applied_by=survey.applied_by,
    )
    if survey.result is None:
        return out
    lamps = []
    registry = _RegistryIndex(session, survey.floor, survey.result["lamps"])
    for lamp in survey.result["lamps"]:
        match = registry.match(lamp)
        delta = (
            None
            if match is None
            else math.dist((lamp["x"], lamp["y"], lamp["z"]), (match.x, match.y, match.z))
        )
        lamps.append(
            ProposedLamp(**lamp, registry_uid=match.uid if match else None, registry_delta_m=delta)
        )
    out.lamps = lamps
    out.dropped = survey.result["dropped"]
    out.stats = survey.result["stats"]
    out.warnings = survey.result["warnings"]
    out.alignment = survey.result.get("alignment")
    return out


def apply_survey(session: Session, survey: Survey, body: SurveyApply, actor: str) -> dict[str, Any]:
    """Write the accepted lamps into the registry in one transaction, audited."""
    if survey.status != "solved" or survey.result is None:
        raise Conflict(f"survey {survey.id} is {survey.status}: solve it before applying")
    proposed = {lp["key"]: lp for lp in survey.result["lamps"]}
    keys = body.accept if body.accept is not None else list(proposed)
    unknown = [k for k in keys if k not in proposed]
    if unknown:
        raise Invalid(f"unknown proposed lamps {unknown}; known: {sorted(proposed)}")
    positions = {k: np.array([proposed[k][c] for c in "xyz"]) for k in keys}
    alignment = _align(session, proposed, body) if body.anchors else None
    if alignment is not None:
        positions = {k: alignment.apply(p.reshape(1, 3))[0] for k, p in positions.items()}
    written, invalid = [], []
    try:
        ensure_floor(session, survey.floor)
        registry = _RegistryIndex(session, survey.floor, (proposed[k] for k in keys))
        for key in keys:
            try:
                written.append(
                    _write_lamp(session, survey, registry, proposed[key], positions[key], actor)
                )
            except ValidationError as exc:
                invalid.append({"key": key, "error": _first_error(exc)})
        if invalid:
            raise Invalid(
                f"{len(invalid)} proposed lamps cannot be written to the registry "
                f"(first: {invalid[0]['key']!r}, {invalid[0]['error']}); reject them or fix "
                "the survey; nothing changed",
                lamps=invalid[:100],
            )
        session.flush()
        _check_spacing(session, survey.floor)
        survey.status, survey.applied_at, survey.applied_by = "applied", datetime.now(UTC), actor
        if alignment is not None:
            survey.result = survey.result | {"alignment": _alignment_json(alignment)}
        session.commit()
    except IntegrityError as exc:
        session.rollback()
        raise Conflict("applying the survey conflicts with the registry; nothing changed") from exc
    except BaseException:
        session.rollback()
        raise
    return {"applied": written, "alignment": _alignment_json(alignment) if alignment else None}


def _align(session: Session, proposed: dict[str, dict[str, Any]], body: SurveyApply) -> Any:
    anchors = body.anchors or []
    missing = [a for a in anchors if a not in proposed]
    if missing:
        raise Invalid(f"anchors {missing} are not in the proposed map")
    known = {}
    for uid in anchors:
        lamp = session.scalar(select(Lamp).where(Lamp.uid == uid))
        if lamp is None:
            raise Invalid(f"anchor {uid!r} is not in the registry")
        known[uid] = np.array([lamp.x, lamp.y, lamp.z])
    estimated = {uid: np.array([proposed[uid][c] for c in "xyz"]) for uid in anchors}
    try:
        return align_to_anchors(estimated, known, with_scale=body.with_scale)
    except ValueError as exc:
        raise Invalid(f"cannot align to the anchors: {exc}") from exc


def _alignment_json(sim: Any) -> dict[str, Any]:
    return {
        "scale": sim.scale,
        "yaw_deg": sim.yaw_deg,
        "translation": sim.translation.tolist(),
        "rms_m": sim.rms_m,
        "mode": sim.mode,
        "residuals_m": sim.residuals_m,
    }


def _write_lamp(
    session: Session,
    survey: Survey,
    registry: _RegistryIndex,
    lamp: dict[str, Any],
    pos: np.ndarray,
    actor: str,
) -> dict[str, Any]:
    """Create or move one lamp; the lamp it would become is validated as any registry write
    (LampCreate: uid pattern, bounds), a ValidationError if it is not a valid lamp."""
    current = registry.match(lamp)
    x, y, z = (float(c) for c in pos)
    if current is None:
        uid = lamp["uid"] or f"F{round(lamp['frequency_hz'])}"
        data = LampCreate(
            uid=uid, x=x, y=y, z=z, frequency_hz=lamp["frequency_hz"], floor=survey.floor
        )
        row = Lamp(**data.model_dump())
        session.add(row)
        registry.add(row)
        audit(session, actor, "survey.apply", uid, None, data.model_dump())
        return {"uid": uid, "action": "created"}
    before = lamp_record(current)
    after = LampCreate(**(before | {"x": x, "y": y, "z": z, "floor": survey.floor}))
    current.x, current.y, current.z, current.floor = after.x, after.y, after.z, after.floor
    registry.add(current)
    audit(session, actor, "survey.apply", current.uid, before, lamp_record(current))
    return {
        "uid": current.uid,
        "action": "updated",
        "moved_m": math.dist((before["x"], before["y"], before["z"]), (x, y, z)),
    }


def _first_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    where = ".".join(str(p) for p in err["loc"])
    return f"{where}: {err['msg']}" if where else str(err["msg"])


def _check_spacing(session: Session, floor: str) -> None:
    """Conflict if two lamps of the floor are closer than MIN_LAMP_SPACING_M (the closest pair
    is named). A k-d tree: O(n log n) time and O(n) memory (a distance matrix of the 6,009
    lamps of a floor took 2.2 GB)."""
    rows = session.execute(select(Lamp.uid, Lamp.x, Lamp.y, Lamp.z).where(Lamp.floor == floor))
    uids, pts = [], []
    for uid, x, y, z in rows:
        uids.append(uid)
        pts.append((x, y, z))
    if len(pts) < 2:
        return
    points = np.array(pts, dtype=np.float64)
    # k=2: the lamp itself and its nearest other lamp, in either order when both stand at the
    # same place; column 1 is the distance to the nearest other lamp either way.
    dist, idx = cKDTree(points).query(points, k=2)
    i = int(np.argmin(dist[:, 1]))
    j = int(idx[i, 1] if idx[i, 0] == i else idx[i, 0])
    d = float(dist[i, 1])
    if d < MIN_LAMP_SPACING_M:
        a, b = sorted((i, j))
        raise Conflict(
            f"lamps {uids[a]!r} and {uids[b]!r} would be {d * 100:.1f} cm apart; nothing changed"
        )
