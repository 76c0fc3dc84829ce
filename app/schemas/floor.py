"""Floor plans: an image and its image-to-metre transform.

Transform: the pixel ``origin_px`` (u, v) of the world origin and the scale ``px_per_m``; image
u grows east (+x) and v grows south (-y), as a plan drawn north-up.
"""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, Field

from app.schemas.common import INPUT, Finite, Pixel


class PlanTransform(BaseModel):
    model_config = INPUT

    origin_px: list[Pixel] = Field(
        min_length=2, max_length=2, description="(u, v) pixel of world (0, 0)"
    )
    px_per_m: Finite = Field(gt=0, le=100_000)


class PlanTransformUpdate(BaseModel):
    model_config = INPUT

    origin_px: list[Pixel] | None = Field(default=None, min_length=2, max_length=2)
    px_per_m: Finite | None = Field(default=None, gt=0, le=100_000)


class PlanRead(BaseModel):
    origin_px: list[float]
    px_per_m: float
    width_px: int
    height_px: int
    bounds_m: list[float] = Field(description="[x_min, y_min, x_max, y_max] the image covers")
    media_type: str
    updated_at: datetime | None


def plan_bounds(origin: list[float], px_per_m: float, width: int, height: int) -> list[float]:
    u0, v0 = origin
    return [-u0 / px_per_m, (v0 - height) / px_per_m, (width - u0) / px_per_m, v0 / px_per_m]
