"""The omlox hub's own tables (revision 0008): what VLP Hub's model has no place for.

- ``omlox_providers``: the binding of an external location provider (UWB tag, BLE beacon, ...)
  to the agent it locates, learnt from the locations posted (so that after a restart a
  provider's later locations still find their trackable without naming it);
- ``omlox_fence_rules``: the omlox rules of a fence (a coordinator safety zone, ``zones``):
  ``timeout`` and ``exit_delay`` and ``tolerance_timeout`` in ms, ``exit_tolerance`` and
  ``extrusion`` in metres, each NULL for the definition's default; and the fence's id where
  its creator chose it;
- ``omlox_fence_events``: every ``region_entry`` / ``region_exit`` judged with those rules (the
  history, and the state "inside now" after a restart);
- ``omlox_zone_georef``: a floor's ``ground_control_points`` (pairs of [longitude, latitude]
  WGS84 and [x, y] local metres) when the floor is georeferenced.

Rows go with their agent, zone or floor (``ON DELETE CASCADE``).
"""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import JSON, Float, ForeignKey, Index, Integer, String
from sqlalchemy.orm import Mapped, mapped_column

from app.db.models import Base, UTCDateTime, utcnow


class OmloxProvider(Base):
    __tablename__ = "omlox_providers"

    id: Mapped[str] = mapped_column(String(200), primary_key=True)
    type: Mapped[str] = mapped_column(String(16))
    agent_id: Mapped[int] = mapped_column(ForeignKey("agents.id", ondelete="CASCADE"), index=True)
    name: Mapped[str | None] = mapped_column(String(100), nullable=True)
    #: When the provider last became its agent's current one (the latest per agent is current).
    bound_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class OmloxFenceRules(Base):
    __tablename__ = "omlox_fence_rules"
    __table_args__ = (Index("ix_omlox_fence_rules_fence_id", "fence_id", unique=True),)

    zone_id: Mapped[int] = mapped_column(
        ForeignKey("zones.id", ondelete="CASCADE"), primary_key=True
    )
    timeout_ms: Mapped[float | None] = mapped_column(Float, nullable=True)
    exit_tolerance_m: Mapped[float | None] = mapped_column(Float, nullable=True)
    tolerance_timeout_ms: Mapped[float | None] = mapped_column(Float, nullable=True)
    exit_delay_ms: Mapped[float | None] = mapped_column(Float, nullable=True)
    extrusion_m: Mapped[float | None] = mapped_column(Float, nullable=True)
    foreign_id: Mapped[str | None] = mapped_column(String(200), nullable=True)
    #: The fence's id when its creator gave one (``POST /fences``); else it is derived from
    #: the zone's (revision 0009).
    fence_id: Mapped[str | None] = mapped_column(String(36), nullable=True)


class OmloxFenceEvent(Base):
    __tablename__ = "omlox_fence_events"
    __table_args__ = (Index("ix_omlox_fence_events_zone_agent", "zone_id", "agent_id", "id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    #: The omlox event id (UUID v5 of fence, agent, entry time and type: every replica judges
    #: the same event with the same id, stored once).
    event_id: Mapped[str] = mapped_column(String(36), unique=True)
    zone_id: Mapped[int] = mapped_column(ForeignKey("zones.id", ondelete="CASCADE"))
    agent_id: Mapped[int] = mapped_column(ForeignKey("agents.id", ondelete="CASCADE"), index=True)
    event_type: Mapped[str] = mapped_column(String(16))
    entry_time: Mapped[datetime] = mapped_column(UTCDateTime)
    exit_time: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    provider_id: Mapped[str | None] = mapped_column(String(200), nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class OmloxZoneGeoref(Base):
    __tablename__ = "omlox_zone_georef"

    floor: Mapped[str] = mapped_column(
        ForeignKey("floors.name", onupdate="CASCADE", ondelete="CASCADE"), primary_key=True
    )
    ground_control_points: Mapped[list[list[float]]] = mapped_column(JSON)
    measurement_timestamp: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


#: The tables of this module (for tests and the revision).
TABLES = ("omlox_providers", "omlox_fence_rules", "omlox_fence_events", "omlox_zone_georef")
