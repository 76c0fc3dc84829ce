"""Floor plans: store the image (header-checked) and its image-to-metre transform."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session, undefer

from app.db.models import Floor
from app.schemas.floor import PlanTransform, PlanTransformUpdate
from app.services.errors import NotFound
from app.services.images import decode_checked, read_header
from app.services.lamps import audit, ensure_floor

MAX_PLAN_BYTES = 16 * 1024 * 1024
MAX_PLAN_PIXELS = 50_000_000


def get_floor(session: Session, name: str, with_image: bool = False) -> Floor:
    stmt = select(Floor).where(Floor.name == name)
    if with_image:
        stmt = stmt.options(undefer(Floor.plan_image))
    floor = session.scalar(stmt)
    if floor is None:
        raise NotFound(f"floor {name!r} not found")
    return floor


def set_plan(
    session: Session, name: str, image: bytes, transform: PlanTransform, actor: str
) -> Floor:
    decode_checked(image, max_bytes=MAX_PLAN_BYTES, max_pixels=MAX_PLAN_PIXELS)  # readable?
    header = read_header(image)
    ensure_floor(session, name)
    floor = get_floor(session, name)
    before = floor.plan_transform
    floor.plan_image = image
    floor.plan_media_type = "image/png" if header.format == "png" else "image/jpeg"
    floor.plan_transform = transform.model_dump() | {
        "width_px": header.width,
        "height_px": header.height,
    }
    floor.plan_updated_at = datetime.now(UTC)
    audit(session, actor, "floor.plan", name, before, floor.plan_transform)
    session.commit()
    return floor


def update_transform(session: Session, name: str, data: PlanTransformUpdate, actor: str) -> Floor:
    floor = get_floor(session, name)
    if not floor.plan_transform:
        raise NotFound(f"floor {name!r} has no plan yet: PUT one first")
    before: dict[str, Any] = dict(floor.plan_transform)
    floor.plan_transform = before | data.model_dump(exclude_unset=True, exclude_none=True)
    floor.plan_updated_at = datetime.now(UTC)
    audit(session, actor, "floor.plan", name, before, floor.plan_transform)
    session.commit()
    return floor


def delete_plan(session: Session, name: str, actor: str) -> None:
    floor = get_floor(session, name)
    if floor.plan_transform is None:
        raise NotFound(f"floor {name!r} has no plan")
    audit(session, actor, "floor.plan", name, floor.plan_transform, None)
    floor.plan_image = floor.plan_media_type = floor.plan_transform = None
    floor.plan_updated_at = datetime.now(UTC)
    session.commit()
