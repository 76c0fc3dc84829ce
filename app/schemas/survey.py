"""Survey (lamp-map calibration) schemas. Metres, degrees, pixels, Hz."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, Field, model_validator

from app.schemas.common import FLOOR_PATTERN, INPUT, LAMP_UID_PATTERN, Finite, Id

# A detection's uid is what the registry may store as a lamp uid.
DETECTION_UID_PATTERN = LAMP_UID_PATTERN


class SurveyCreate(BaseModel):
    model_config = INPUT

    agent_id: Id
    floor: str = Field(default="0", pattern=FLOOR_PATTERN)
    lamp_height_m: Finite | None = Field(
        default=None, gt=-100, lt=100, description="Known lamp height; estimated when null"
    )
    center_radius_px: Finite | None = Field(
        default=None,
        gt=0,
        le=20000,
        description="Only detections this close to the centre for the first guess; null: all",
    )
    refine_radius_px: Finite | None = Field(default=None, gt=0, le=20000)
    min_observations: int = Field(default=2, ge=1, le=10000)
    min_spacing_m: Finite | None = Field(
        default=None,
        gt=0,
        le=100,
        description="FDMA spatial filter spacing; null: half the lamps' nearest-neighbour "
        "distance in the data",
    )
    min_frequency_spacing_hz: Finite = Field(default=100.0, ge=0, le=1e5)


# Settings of the solve (app.positioning.calibration.survey.CalibrationConfig), all optional: a
# field left out keeps the survey's setting (its creation's, or an earlier solve's), null
# puts back the solver's default. Bounds: what a survey can physically need, no more.
SigmaM = Annotated[float, Field(ge=0, le=10, allow_inf_nan=False)]
SigmaDeg = Annotated[float, Field(ge=0, le=90, allow_inf_nan=False)]


class SurveySolve(BaseModel):
    """Optional body of ``POST /surveys/{id}/solve``: the solver's settings (docs/api.md,
    docs/calibration.md). The fields given are stored in the survey's ``config``."""

    model_config = INPUT

    lamp_height_m: Finite | None = Field(
        default=None, gt=-100, lt=100, description="Known lamp height; null: estimated"
    )
    center_radius_px: Finite | None = Field(default=None, gt=0, le=20000)
    refine_radius_px: Finite | None = Field(default=None, gt=0, le=20000)
    min_observations: int | None = Field(default=None, ge=1, le=10000)
    min_spacing_m: Finite | None = Field(default=None, gt=0, le=100)
    min_frequency_spacing_hz: Finite | None = Field(default=None, ge=0, le=1e5)
    frequency_bandwidth_hz: Finite | None = Field(
        default=None, gt=0, le=1e4, description="FDMA frequency clustering kernel (60 Hz)"
    )
    pixel_sigma: Finite | None = Field(
        default=None, gt=0, le=100, description="Pixel noise to start from, px (1.0)"
    )
    estimate_pixel_sigma: bool | None = Field(
        default=None, description="Re-estimate the pixel noise from the residuals (true)"
    )
    default_pose_sigma: tuple[SigmaM, SigmaM, SigmaM, SigmaDeg] | None = Field(
        default=None,
        description="1-sigma of (x, y, z in m, yaw in deg) of poses without cov "
        "([0.02, 0.02, 0.01, 1.0])",
    )
    tilt_sigma_deg: Finite | None = Field(
        default=None, ge=0, le=20, description="Unreported camera pitch/roll noise, deg (0.2)"
    )
    pose_correlation_s: Finite | None = Field(
        default=None,
        gt=0,
        le=1e6,
        description="Correlation time of the robot's pose drift, s (10)",
    )
    pose_jitter_share: Finite | None = Field(
        default=None,
        gt=0,
        le=1,
        description="Per-frame pose jitter as a share of the reported pose covariance (0.1)",
    )
    pose_sync_s: Finite | None = Field(
        default=None,
        ge=0,
        le=1,
        description="1-sigma mismatch between a frame's time and its pose's, s (0.03)",
    )
    pose_model: Literal["auto", "gauss_markov", "random_walk"] | None = Field(
        default=None,
        description="How the reported poses err: 'gauss_markov' (a SLAM's bounded drift), "
        "'random_walk' (dead reckoning), 'auto' (default: the random walk where the reported "
        "pose covariance grows as dead reckoning's does)",
    )
    min_detect_ratio: Finite | None = Field(
        default=None,
        ge=0,
        le=1,
        description="A lamp must be detected in this share of the frames with it in view (0.25)",
    )
    min_ray_spread_deg: Finite | None = Field(
        default=None, gt=0, le=90, description="Least ray spread for a lamp's parallax, deg (3)"
    )
    refine: bool | None = Field(default=None, description="Joint refinement of lamps and poses")
    max_iterations: int | None = Field(default=None, ge=1, le=200)


class SurveyPose(BaseModel):
    model_config = INPUT

    x: Finite
    y: Finite
    z: Finite = Field(description="Camera height in the map frame")
    yaw_deg: Finite
    pitch_deg: Finite = 0.0
    roll_deg: Finite = 0.0
    cov: list[list[Finite]] | None = Field(default=None, description="4x4 over (x, y, z, yaw_deg)")

    @model_validator(mode="after")
    def _cov_shape(self) -> SurveyPose:
        if self.cov is not None and (len(self.cov) != 4 or any(len(r) != 4 for r in self.cov)):
            raise ValueError("cov must be a 4x4 matrix over (x, y, z, yaw_deg)")
        return self


class SurveyDetection(BaseModel):
    model_config = INPUT

    uid: str | None = Field(
        default=None,
        min_length=1,
        max_length=32,
        pattern=DETECTION_UID_PATTERN,
        description="Decoded lamp uid: letters, digits, '_' and '-' (as the lamp registry's)",
    )
    frequency_hz: Finite | None = Field(default=None, gt=0, le=1e6)
    u: Finite
    v: Finite

    @model_validator(mode="after")
    def _identity(self) -> SurveyDetection:
        if self.uid is None and self.frequency_hz is None:
            raise ValueError("a detection needs a uid or a frequency_hz")
        return self


class SurveySampleIn(BaseModel):
    model_config = INPUT

    ts: Finite = Field(ge=0)
    pose: SurveyPose
    detections: list[SurveyDetection] = Field(max_length=512)


class SurveySamplesIn(BaseModel):
    model_config = INPUT

    samples: list[SurveySampleIn] = Field(min_length=1, max_length=5000)


class ProposedLamp(BaseModel):
    key: str
    uid: str | None
    frequency_hz: float | None
    x: float
    y: float
    z: float
    observations: int
    spread_m: float
    sigma_m: list[float] | None = Field(
        default=None, description="1-sigma of (x, y, z), m (from cov)"
    )
    cov: list[list[float]] | None = Field(default=None, description="3x3 covariance, m^2")
    views: int | None = Field(default=None, description="Distinct camera places that saw it")
    height_from: str | None = Field(
        default=None, description="'parallax', 'given' or 'others' (not determined)"
    )
    registry_uid: str | None = None
    registry_delta_m: float | None = None


class SurveyRead(BaseModel):
    id: int
    agent_id: int | None
    status: Literal["open", "solved", "applied"]
    floor: str
    config: dict[str, Any]
    samples: int
    created_at: datetime
    created_by: str
    solved_at: datetime | None
    applied_at: datetime | None
    applied_by: str | None
    lamps: list[ProposedLamp] | None = None
    dropped: list[dict[str, str]] | None = None
    stats: dict[str, Any] | None = None
    warnings: list[str] | None = None
    alignment: dict[str, Any] | None = None


class SurveyApply(BaseModel):
    model_config = INPUT

    anchors: list[str] | None = Field(
        default=None,
        description="UIDs of >= 2 registry lamps whose known positions fix the "
        "site frame (least-squares similarity); none: the robot's map frame is the site frame",
    )
    accept: list[str] | None = Field(
        default=None, description="Keys of proposed lamps to write; default all"
    )
    with_scale: bool = True


class AppliedLamp(BaseModel):
    uid: str
    action: Literal["created", "updated"]
    moved_m: float | None = Field(default=None, description="How far an existing lamp moved")


class Alignment(BaseModel):
    """The similarity from the survey's frame into the site's (anchors given)."""

    scale: float
    yaw_deg: float
    translation: list[float] = Field(description="(x, y, z), m")
    rms_m: float
    mode: str
    residuals_m: dict[str, float] = Field(description="Per anchor uid, m")


class SurveyApplyOut(BaseModel):
    applied: list[AppliedLamp]
    alignment: Alignment | None
    survey: SurveyRead
