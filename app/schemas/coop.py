"""Zones, rendezvous tasks and events. Metres, seconds."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

from app.positioning.coop.proximity import circle_outline
from app.schemas.common import FLOOR_PATTERN, INPUT, Finite, Horizontal, Id

Vertex = Annotated[list[Horizontal], Field(min_length=2, max_length=2)]

#: Vertices of the outline drawn for a circular zone (``polygon`` of its ``ZoneRead``).
CIRCLE_OUTLINE_VERTICES = 64


class ZoneCreate(BaseModel):
    """A polygon (``polygon``, >= 3 vertices) or a circle (``center`` and ``radius_m``; stored,
    and in backups, as ``polygon`` [centre] with ``radius_m``)."""

    model_config = INPUT

    name: str = Field(min_length=1, max_length=100)
    floor: str = Field(pattern=FLOOR_PATTERN)
    polygon: list[Vertex] | None = Field(
        default=None,
        min_length=1,
        max_length=1000,
        description="[[x, y], ...] in metres, >= 3 vertices (a circle: omit it, or [centre])",
    )
    center: Vertex | None = Field(default=None, description="A circle's centre [x, y] (m)")
    radius_m: Finite | None = Field(default=None, gt=0, le=1000, description="A circle's radius")
    safety_distance_m: Finite = Field(gt=0, le=100)

    @model_validator(mode="after")
    def _one_shape(self) -> ZoneCreate:
        if self.radius_m is None:
            if self.center is not None:
                raise ValueError("a circle needs radius_m beside its center")
            if self.polygon is None or len(self.polygon) < 3:
                raise ValueError("polygon: needs >= 3 vertices (or center and radius_m)")
            return self
        if self.center is None:
            if self.polygon is None or len(self.polygon) != 1:
                raise ValueError("a circle: center [x, y] and radius_m (no polygon)")
            self.center = self.polygon[0]
        elif self.polygon is not None and self.polygon != [self.center]:
            raise ValueError("a circle: center and radius_m, not a polygon as well")
        self.polygon = [self.center]
        return self

    def columns(self) -> dict[str, Any]:
        """The ``zones`` row's columns."""
        return self.model_dump(exclude={"center"}, exclude_none=True)


class ZoneRead(BaseModel):
    """``polygon``: the vertices; of a circle, the outline drawn (``CIRCLE_OUTLINE_VERTICES``
    points on it), the zone itself being ``center`` and ``radius_m``."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    name: str
    floor: str
    polygon: list[list[float]]
    safety_distance_m: float
    center: list[float] | None = None
    radius_m: float | None = None

    @model_validator(mode="after")
    def _outline(self) -> ZoneRead:
        if self.radius_m is not None and len(self.polygon) == 1:
            self.center = self.polygon[0]
            ring = circle_outline(self.center, self.radius_m, CIRCLE_OUTLINE_VERTICES)
            self.polygon = [[round(x, 6), round(y, 6)] for x, y in ring.tolist()]
        return self


class TaskCreate(BaseModel):
    model_config = INPUT

    robot: Id = Field(description="Robot agent id")
    target_agent: Id = Field(description="Agent (person) to go to")
    arrive_tolerance_m: Finite = Field(default=0.5, gt=0, le=50)


class TaskRead(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    robot_id: int
    target_id: int
    status: str
    arrive_tolerance_m: float
    created_by: str
    created_at: datetime
    finished_at: datetime | None
    progress: dict[str, Any] | None = None


class EventRead(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    ts: datetime
    kind: str
    data: dict[str, Any]
