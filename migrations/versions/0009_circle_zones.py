"""circular zones (zones.radius_m), fence ids chosen by their creator

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-22 11:40:00

A zone with ``radius_m`` is the circle of that radius around its ``polygon``'s one point (an
omlox fence given as a point and a radius). ``omlox_fence_rules.fence_id``: the id a fence's
creator gave it (``POST /omlox/v2/fences``; unique). Downgrade keeps every circular zone as the
64-vertex polygon inscribed in its circle, then drops the column.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0009"
down_revision: str | None = "0008"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

OUTLINE_VERTICES = 64

zones = sa.table(
    "zones",
    sa.column("id", sa.Integer),
    sa.column("polygon", sa.JSON),
    sa.column("radius_m", sa.Float),
)


def upgrade() -> None:
    # Plain ALTER TABLE on both dialects: a batch copy of ``zones`` on SQLite would drop the
    # table, and with foreign keys on that deletes its fence rules and events (the cascade).
    op.add_column("zones", sa.Column("radius_m", sa.Float(), nullable=True))
    op.add_column("omlox_fence_rules", sa.Column("fence_id", sa.String(length=36), nullable=True))
    op.create_index("ix_omlox_fence_rules_fence_id", "omlox_fence_rules", ["fence_id"], unique=True)


def _outline(center: list[float], radius: float) -> list[list[float]]:
    cx, cy = float(center[0]), float(center[1])
    return [
        [
            cx + radius * math.cos(2 * math.pi * k / OUTLINE_VERTICES),
            cy + radius * math.sin(2 * math.pi * k / OUTLINE_VERTICES),
        ]
        for k in range(OUTLINE_VERTICES)
    ]


def downgrade() -> None:
    bind = op.get_bind()
    rows = bind.execute(
        sa.select(zones.c.id, zones.c.polygon, zones.c.radius_m).where(
            zones.c.radius_m.is_not(None)
        )
    ).all()
    for zone_id, polygon, radius in rows:
        bind.execute(
            zones.update().where(zones.c.id == zone_id).values(polygon=_outline(polygon[0], radius))
        )
    op.drop_index("ix_omlox_fence_rules_fence_id", table_name="omlox_fence_rules")
    op.execute("ALTER TABLE omlox_fence_rules DROP COLUMN fence_id")  # SQLite >= 3.35
    op.execute("ALTER TABLE zones DROP COLUMN radius_m")
