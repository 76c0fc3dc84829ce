"""`vlp backup` / `vlp restore`: the hub's registry, credentials and records as one JSON file.

A backup holds lamps, floors with their plan images, agents, their tokens (SHA-256 hashes, so
agents keep working after a restore: the file is as sensitive as the database), zones,
rendezvous tasks and the whole audit log; with ``with_history`` also the pose history and the
cooperative events. Not included: surveys and their samples, idempotency keys. The file is
written atomically (a temp file in the same folder, fsynced, renamed) with mode 0600.

A restore validates every record first, with the API's own schemas and the tables' column
sizes (:mod:`app.schemas.backup`), and refuses a bad file naming each bad record, before it
writes anything; then it writes all of it in one transaction, or nothing:

- into an empty database: everything in the file, ids kept, the audit log as it was; then one
  ``restore`` audit row of its own (counted apart from the file's);
- ``replace=True`` over a database that holds data: agents that come back with the same id are
  updated in place (their pose history stays), the registry, tokens, zones and tasks become the
  file's; audit rows are never deleted (the file's that are missing are added); lamps the
  restore changes are audited as an import's. It refuses when that would destroy what the file
  cannot bring back -- pose history of agents not in the file, tasks not in it, surveys that
  would lose their agent -- unless ``discard_history=True``.
"""

from __future__ import annotations

import base64
import binascii
import contextlib
import os
import tempfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import orjson
from pydantic import BaseModel, ValidationError
from sqlalchemy import delete, func, insert, select, text
from sqlalchemy.orm import Session, undefer

from app import __version__
from app.db.models import (
    Agent,
    ApiToken,
    AuditEntry,
    EventRecord,
    Floor,
    Lamp,
    PoseRecord,
    Survey,
    Task,
    Zone,
)
from app.schemas.backup import (
    AgentRecord,
    AuditRecord,
    EventRecordIn,
    FloorRecord,
    PlanSize,
    PoseRecordIn,
    TaskRecord,
    TokenRecord,
    When,
    ZoneRecord,
)
from app.schemas.floor import PlanTransform
from app.services.errors import Conflict, Invalid, ServiceError
from app.services.floors import MAX_PLAN_BYTES
from app.services.images import read_header
from app.services.lamps import (
    CSV_COLUMNS,
    audit,
    ensure_floor,
    import_lamps,
    lamp_record,
    placement_errors,  # the import's own placement rule, for a file restored as it is
    validate_rows,
)

FORMAT = "vlp-hub-backup"
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
SECTIONS = ("lamps", "floors", "agents", "tokens", "zones", "tasks", "audit")
HISTORY_SECTIONS = ("poses", "events")
MAX_REPORTED_ERRORS = 50


def _iso(value: datetime | None) -> str | None:
    return value.isoformat() if value is not None else None


def _columns(row: Any, skip: Iterable[str] = ()) -> dict[str, Any]:
    """Every column of an ORM row as JSON values (datetimes as ISO 8601)."""
    out = {}
    for column in row.__table__.columns:
        if column.name in skip:
            continue
        value = getattr(row, column.key)
        out[column.name] = _iso(value) if isinstance(value, datetime) else value
    return out


# ------------------------------------------------------------------------------ backup


def make_backup(session: Session, *, with_history: bool = False) -> dict[str, Any]:
    floors = []
    for floor in session.scalars(
        select(Floor).options(undefer(Floor.plan_image)).order_by(Floor.name)
    ):
        floors.append(
            {
                "name": floor.name,
                "plan_transform": floor.plan_transform,
                "plan_media_type": floor.plan_media_type,
                "plan_image": base64.b64encode(floor.plan_image).decode()
                if floor.plan_image
                else None,
                "plan_updated_at": _iso(floor.plan_updated_at),
                "created_at": _iso(floor.created_at),
            }
        )
    lamps = [
        lamp_record(lp) | {"created_at": _iso(lp.created_at), "updated_at": _iso(lp.updated_at)}
        for lp in session.scalars(select(Lamp).order_by(Lamp.uid))
    ]
    data: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "app_version": __version__,
        "created_at": datetime.now(UTC).isoformat(),
        "contents": [*SECTIONS, *(HISTORY_SECTIONS if with_history else ())],
        "lamps": lamps,
        "floors": floors,
        "agents": [_columns(a) for a in session.scalars(select(Agent).order_by(Agent.id))],
        "tokens": [_columns(t) for t in session.scalars(select(ApiToken).order_by(ApiToken.id))],
        "zones": [_columns(z) for z in session.scalars(select(Zone).order_by(Zone.id))],
        "tasks": [_columns(t) for t in session.scalars(select(Task).order_by(Task.id))],
        "audit": [_columns(a) for a in session.scalars(select(AuditEntry).order_by(AuditEntry.id))],
    }
    if with_history:
        data["poses"] = [
            _columns(p, skip=("id",))
            for p in session.scalars(select(PoseRecord).order_by(PoseRecord.id))
        ]
        data["events"] = [
            _columns(e, skip=("id",))
            for e in session.scalars(select(EventRecord).order_by(EventRecord.id))
        ]
    return data


def write_backup(path: Path, data: dict[str, Any]) -> int:
    """Write ``data`` to ``path`` atomically with mode 0600 (the file holds token hashes): a
    temp file in the same folder, fsynced, renamed over ``path``. Returns the bytes written."""
    body = orjson.dumps(data)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o600)  # mkstemp makes it 0600 already; whatever the umask, say so
        with os.fdopen(fd, "wb") as f:
            f.write(body)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)  # never a half-written backup under the final name
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):  # the rename survives a power cut once the folder is synced
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    return len(body)


# ------------------------------------------------------------------------------ validation


@dataclass
class _Parsed:
    """A backup's records, every one validated."""

    version: int
    created_at: str
    lamps: list[dict[str, Any]] = field(default_factory=list)  # import rows (CSV columns)
    lamp_models: list[Any] = field(default_factory=list)  # the same, as LampCreate
    lamp_times: dict[str, tuple[datetime | None, datetime | None]] = field(default_factory=dict)
    floors: list[tuple[FloorRecord, bytes | None]] = field(default_factory=list)
    agents: list[AgentRecord] = field(default_factory=list)
    tokens: list[TokenRecord] = field(default_factory=list)
    zones: list[ZoneRecord] = field(default_factory=list)
    tasks: list[TaskRecord] | None = None  # None: the file holds no tasks (format 1)
    audit: list[AuditRecord] = field(default_factory=list)
    poses: list[PoseRecordIn] | None = None
    events: list[EventRecordIn] | None = None


class _Errors:
    def __init__(self) -> None:
        self.items: list[dict[str, str]] = []

    def add(self, record: str, error: str) -> None:
        self.items.append({"record": record, "error": error})

    def check(self) -> None:
        if self.items:
            shown = "; ".join(f"{e['record']}: {e['error']}" for e in self.items[:5])
            more = f" (and {len(self.items) - 5} more)" if len(self.items) > 5 else ""
            raise Invalid(
                f"backup refused, nothing was changed: {len(self.items)} invalid record(s): "
                f"{shown}{more}",
                errors=self.items[:MAX_REPORTED_ERRORS],
            )


def _first_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    where = ".".join(str(p) for p in err["loc"])
    return f"{where}: {err['msg']}" if where else err["msg"]


def _label(section: str, i: int, record: Any, key: str | None) -> str:
    if key and isinstance(record, dict) and record.get(key) is not None:
        return f"{section}[{i}] ({key} {str(record[key])[:80]!r})"
    return f"{section}[{i}]"


def _records(
    data: dict[str, Any],
    section: str,
    model: type[BaseModel],
    errors: _Errors,
    key: str | None = None,
) -> list[Any]:
    raw = data.get(section, [])
    if not isinstance(raw, list):
        errors.add(section, "must be a list of records")
        return []
    out = []
    for i, record in enumerate(raw):
        if not isinstance(record, dict):
            errors.add(_label(section, i, record, None), "must be an object")
            continue
        try:
            out.append(model.model_validate(record))
        except ValidationError as exc:
            errors.add(_label(section, i, record, key), _first_error(exc))
    return out


def _unique(items: Iterable[tuple[str, Any]], section: str, what: str, errors: _Errors) -> None:
    seen: set[Any] = set()
    for label, value in items:
        if value in seen:
            errors.add(label, f"duplicate {what} {value!r} in {section}")
        seen.add(value)


def _parse_lamps(data: dict[str, Any], parsed: _Parsed, errors: _Errors) -> None:
    raw = data.get("lamps", [])
    if not isinstance(raw, list) or not all(isinstance(r, dict) for r in raw):
        errors.add("lamps", "must be a list of lamp objects")
        return
    rows = []
    for i, record in enumerate(raw):
        row = {k: record.get(k) for k in CSV_COLUMNS if record.get(k) is not None}
        rows.append(row)
        extra = set(record) - set(CSV_COLUMNS) - {"created_at", "updated_at"}
        if extra:
            errors.add(_label("lamps", i, record, "uid"), f"unknown fields {sorted(extra)}")
        try:
            times = _LampTimes.model_validate(
                {k: record[k] for k in ("created_at", "updated_at") if record.get(k)}
            )
        except ValidationError as exc:
            errors.add(_label("lamps", i, record, "uid"), _first_error(exc))
            continue
        parsed.lamp_times[str(record.get("uid"))] = (times.created_at, times.updated_at)
    # the import's own checks: LampCreate (uid, floor name, bounds), duplicates, placement
    lamps, lamp_errors = validate_rows(rows)
    if not lamp_errors:
        rows_of = {str(r.get("uid")): i for i, r in enumerate(rows, start=1)}
        lamp_errors = placement_errors(lamps, rows_of, [])
    for e in lamp_errors:
        at = e.row - 1
        errors.add(_label("lamps", at, raw[at], "uid") if at >= 0 else "lamps", e.error)
    parsed.lamps, parsed.lamp_models = rows, lamps


class _LampTimes(BaseModel):
    created_at: When | None = None
    updated_at: When | None = None


def _parse_floors(data: dict[str, Any], parsed: _Parsed, errors: _Errors) -> None:
    raw = data.get("floors", [])
    for i, rec in enumerate(_records(data, "floors", FloorRecord, errors, "name")):
        label = _label("floors", i, raw[i] if isinstance(raw, list) else None, "name")
        image = None
        try:
            if rec.plan_transform is not None:
                t = dict(rec.plan_transform)
                PlanSize.model_validate({k: t.pop(k, None) for k in ("width_px", "height_px")})
                PlanTransform.model_validate(t)
            if rec.plan_image is not None:
                image = base64.b64decode(rec.plan_image, validate=True)
                if len(image) > MAX_PLAN_BYTES:
                    raise ValueError(f"plan image over {MAX_PLAN_BYTES} bytes")
                header = read_header(image)
                if rec.plan_media_type != f"image/{'png' if header.format == 'png' else 'jpeg'}":
                    raise ValueError(f"plan_media_type {rec.plan_media_type!r} is not the image's")
        except ValidationError as exc:
            errors.add(label, f"plan_transform: {_first_error(exc)}")
            continue
        except (ValueError, binascii.Error, ServiceError) as exc:
            errors.add(label, f"plan: {getattr(exc, 'message', exc)}")
            continue
        parsed.floors.append((rec, image))
    _unique(
        ((f"floors[{i}]", f.name) for i, (f, _) in enumerate(parsed.floors)),
        "floors",
        "name",
        errors,
    )


def _parse(data: Any) -> _Parsed:
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise Invalid(f"not a {FORMAT} file")
    version = data.get("format_version")
    if version not in READABLE_VERSIONS:
        raise Invalid(
            f"{FORMAT} format_version {version!r} is not one this version reads "
            f"({', '.join(map(str, READABLE_VERSIONS))})"
        )
    errors = _Errors()
    parsed = _Parsed(version=version, created_at=str(data.get("created_at") or "?")[:64])
    _parse_lamps(data, parsed, errors)
    _parse_floors(data, parsed, errors)
    parsed.agents = _records(data, "agents", AgentRecord, errors, "name")
    parsed.tokens = _records(data, "tokens", TokenRecord, errors, "prefix")
    parsed.zones = _records(data, "zones", ZoneRecord, errors, "name")
    if "tasks" in data or version >= 2:
        parsed.tasks = _records(data, "tasks", TaskRecord, errors, "id")
    parsed.audit = _records(data, "audit", AuditRecord, errors, "action")
    if "poses" in data:
        parsed.poses = _records(data, "poses", PoseRecordIn, errors, "agent_id")
    if "events" in data:
        parsed.events = _records(data, "events", EventRecordIn, errors, "kind")
    _check_references(parsed, errors)
    errors.check()
    return parsed


def _check_references(p: _Parsed, errors: _Errors) -> None:
    """Ids unique within the file, and every reference to a record the file holds."""
    agents = {a.id for a in p.agents}
    tokens = {t.id for t in p.tokens}
    _unique(((f"agents[{i}]", a.id) for i, a in enumerate(p.agents)), "agents", "id", errors)
    _unique(((f"tokens[{i}]", t.id) for i, t in enumerate(p.tokens)), "tokens", "id", errors)
    _unique(
        ((f"tokens[{i}]", t.token_hash) for i, t in enumerate(p.tokens)),
        "tokens",
        "token_hash",
        errors,
    )
    _unique(((f"zones[{i}]", z.name) for i, z in enumerate(p.zones)), "zones", "name", errors)
    _unique(((f"tasks[{i}]", t.id) for i, t in enumerate(p.tasks or [])), "tasks", "id", errors)
    token_columns = {c.name for c in ApiToken.__table__.columns}
    for i, t in enumerate(p.tokens):
        if t.agent_id is not None and t.agent_id not in agents:
            errors.add(f"tokens[{i}]", f"agent_id {t.agent_id} is not an agent of the backup")
        for name, value in (t.model_extra or {}).items():
            if name not in token_columns:
                errors.add(f"tokens[{i}]", f"unknown field {name!r}")
            elif value is not None and (not isinstance(value, int) or value not in tokens):
                errors.add(f"tokens[{i}]", f"{name} {value!r} is not a token of the backup")
    for i, task in enumerate(p.tasks or []):
        for name in ("robot_id", "target_id"):
            if getattr(task, name) not in agents:
                errors.add(f"tasks[{i}]", f"{name} {getattr(task, name)} is not in the backup")
    for i, pose in enumerate(p.poses or []):
        if pose.agent_id not in agents:
            errors.add(f"poses[{i}]", f"agent_id {pose.agent_id} is not an agent of the backup")


# ------------------------------------------------------------------------------ restore


def _count(session: Session, column: Any, *where: Any) -> int:
    return int(session.scalar(select(func.count(column)).where(*where)) or 0)


def _losses(session: Session, p: _Parsed) -> list[str]:
    """What a replacing restore would destroy that the file cannot bring back."""
    agents = [a.id for a in p.agents]
    out = []
    gone = select(Agent.id).where(Agent.id.not_in(agents))
    poses = _count(session, PoseRecord.id, PoseRecord.agent_id.in_(gone))
    if poses:
        ids = sorted(
            session.scalars(
                select(PoseRecord.agent_id).where(PoseRecord.agent_id.in_(gone)).distinct()
            )
        )
        out.append(f"{_n(poses, 'pose')} of agents {_ids(ids)} (not in the backup)")
    task_ids = [t.id for t in p.tasks or []]
    tasks = sorted(session.scalars(select(Task.id).where(Task.id.not_in(task_ids))))
    if tasks:
        out.append(f"{_n(len(tasks), 'task')} {_ids(tasks)} (not in the backup)")
    surveys = _count(session, Survey.id, Survey.agent_id.in_(gone))
    if surveys:
        out.append(f"the agent of {_n(surveys, 'survey')} (the agents are not in the backup)")
    return out


def _n(count: int, what: str) -> str:
    return f"{count} {what}{'' if count == 1 else 's'}"


def _ids(ids: list[int], at_most: int = 10) -> str:
    shown = ", ".join(map(str, ids[:at_most]))
    return shown + (f" and {len(ids) - at_most} more" if len(ids) > at_most else "")


def restore_backup(
    session: Session,
    data: dict[str, Any],
    *,
    replace: bool,
    actor: str,
    discard_history: bool = False,
) -> dict[str, Any]:
    """Restore ``data`` (a parsed backup file) in one transaction; what was restored, by kind.

    Every record is validated before anything is written (:class:`Invalid` naming the bad
    records); a database that holds lamps or agents needs ``replace``, and a replace that
    would destroy what the file cannot bring back needs ``discard_history`` (else
    :class:`Conflict` saying what)."""
    parsed = _parse(data)
    holds = _count(session, Lamp.id) + _count(session, Agent.id)
    if holds and not replace:
        raise Conflict(
            "the database already holds lamps or agents: use --replace to overwrite them"
        )
    losses = _losses(session, parsed) if holds else []
    if losses and not discard_history:
        raise Conflict(
            "restore --replace would discard what the backup does not hold: "
            + "; ".join(losses)
            + ". Nothing was changed. Back it up first (vlp backup --with-history), or pass "
            "--discard-history to discard it.",
            losses=losses,
        )
    try:
        counts = _write(session, parsed, actor, replaced=bool(holds))
        _reset_sequences(session)  # rows were written with their ids; new ones follow them
        counts["discarded"] = losses
        audit(
            session,
            actor,
            "restore",
            parsed.created_at,
            None,
            {k: v for k, v in counts.items() if k != "discarded"} | {"discarded": losses},
        )
        counts["audit_new"] = 1
        session.commit()
    except BaseException:
        session.rollback()
        raise
    return counts


def _write(session: Session, p: _Parsed, actor: str, *, replaced: bool) -> dict[str, Any]:
    # The file's audit log first: whatever this restore audits comes after it.
    audit_restored, audit_present = _merge_audit(session, p.audit)
    agent_ids = [a.id for a in p.agents]
    for rec, image in p.floors:
        ensure_floor(session, rec.name)
        row = session.scalar(select(Floor).where(Floor.name == rec.name))
        assert row is not None
        row.plan_transform = rec.plan_transform
        row.plan_media_type = rec.plan_media_type
        row.plan_image = image
        row.plan_updated_at = rec.plan_updated_at
        if rec.created_at is not None:
            row.created_at = rec.created_at
    lamps = _write_lamps(session, p, actor, replaced=replaced)
    # Agents: updated in place when they come back (their history stays), the others removed.
    session.execute(delete(ApiToken))
    session.execute(delete(Task))
    session.execute(delete(Agent).where(Agent.id.not_in(agent_ids)))
    existing = {a.id: a for a in session.scalars(select(Agent))}
    for rec in p.agents:
        fields = {
            "name": rec.name,
            "kind": rec.kind,
            "camera": rec.camera.model_dump(exclude_none=True),
            "height_m": rec.height_m,
            "floor": rec.floor,
        }
        if rec.created_at is not None:
            fields["created_at"] = rec.created_at
        if rec.floor:
            ensure_floor(session, rec.floor)
        agent = existing.get(rec.id)
        if agent is None:
            session.add(Agent(id=rec.id, **fields))
        else:
            for key, value in fields.items():
                setattr(agent, key, value)
    session.flush()
    _write_tokens(session, p.tokens)
    session.execute(delete(Zone))
    for z in p.zones:
        session.add(Zone(**z.columns()))
    for t in p.tasks or []:
        session.add(Task(**t.model_dump(exclude_none=True)))
    session.flush()
    counts: dict[str, Any] = {
        "lamps": lamps,
        "floors": len(p.floors),
        "agents": len(p.agents),
        "tokens": len(p.tokens),
        "zones": len(p.zones),
        "tasks": len(p.tasks or []),
        "poses_kept": _count(session, PoseRecord.id),
    }
    if p.poses is not None:
        counts["poses_restored"] = _merge(
            session,
            PoseRecord,
            [r.model_dump() for r in p.poses],
            lambda r: (r["agent_id"], _key_ts(r["ts"])),
            select(PoseRecord.agent_id, PoseRecord.ts),
        )
    if p.events is not None:
        counts["events_restored"] = _merge(
            session,
            EventRecord,
            [r.model_dump() for r in p.events],
            lambda r: (_key_ts(r["ts"]), r["kind"]),
            select(EventRecord.ts, EventRecord.kind),
        )
    counts["audit_restored"], counts["audit_present"] = audit_restored, audit_present
    return counts


def _write_lamps(session: Session, p: _Parsed, actor: str, *, replaced: bool) -> int:
    """The file's lamps. Over a registry that holds lamps, as an import with ``replace`` (its
    checks, each change audited); into an empty one, as they were (timestamps kept; their
    history is the file's audit log)."""
    if replaced and _count(session, Lamp.id):
        return import_lamps(session, p.lamps, replace=True, actor=actor, commit=False).total
    for lamp in p.lamp_models:  # validated and placed by _parse_lamps
        ensure_floor(session, lamp.floor)
        created, updated = p.lamp_times.get(lamp.uid, (None, None))
        times = {"created_at": created, "updated_at": updated}
        session.add(Lamp(**lamp.model_dump(), **{k: v for k, v in times.items() if v}))
    session.flush()
    return len(p.lamp_models)


def _write_tokens(session: Session, tokens: list[TokenRecord]) -> None:
    """Tokens with their ids; columns that point at other tokens set once all exist."""
    table = ApiToken.__table__
    self_refs = {
        c.name for c in table.columns if any(fk.column.table is table for fk in c.foreign_keys)
    }
    later: list[tuple[int, dict[str, Any]]] = []
    for t in tokens:
        row = t.model_dump()
        refs = {k: row.pop(k) for k in list(row) if k in self_refs and row[k] is not None}
        session.execute(insert(table).values(**{k: v for k, v in row.items() if v is not None}))
        if refs:
            later.append((t.id, refs))
    for token_id, refs in later:
        session.execute(table.update().where(table.c.id == token_id).values(**refs))


def _key_ts(ts: datetime) -> str:
    return ts.astimezone(UTC).isoformat()


def _merge(
    session: Session,
    model: Any,
    rows: list[dict[str, Any]],
    key: Callable[[dict[str, Any]], Any],
    present: Any,
) -> int:
    """Insert the rows not already present (by ``key``); how many were inserted."""
    if not rows:
        return 0
    have = {key(dict(r._mapping)) for r in session.execute(present)}
    new = [r for r in rows if key(r) not in have]
    for i in range(0, len(new), 1000):
        session.execute(insert(model.__table__), new[i : i + 1000])
    return len(new)


def _merge_audit(session: Session, entries: list[AuditRecord]) -> tuple[int, int]:
    """The file's audit rows: all of them, ids kept, into an empty log; else those missing
    (the same time, actor, action and target) appended. (restored, already present)."""
    if not entries:
        return 0, 0
    if not _count(session, AuditEntry.id):
        ids_free = len({e.id for e in entries if e.id is not None}) == len(entries)
        for e in entries:
            session.add(AuditEntry(**e.model_dump(exclude={"id"} if not ids_free else set())))
        session.flush()
        _reset_sequences(session, ("audit_log",))  # what this restore audits comes after
        return len(entries), 0
    have = {
        (_key_ts(ts), actor, action, target)
        for ts, actor, action, target in session.execute(
            select(AuditEntry.ts, AuditEntry.actor, AuditEntry.action, AuditEntry.target)
        )
    }
    added = 0
    for e in entries:
        if (_key_ts(e.ts), e.actor, e.action, e.target) in have:
            continue
        session.add(AuditEntry(**e.model_dump(exclude={"id"})))
        added += 1
    session.flush()
    return added, len(entries) - added


ID_TABLES = (
    "agents",
    "api_tokens",
    "zones",
    "tasks",
    "lamps",
    "floors",
    "audit_log",
    "poses",
    "events",
)


def _reset_sequences(session: Session, tables: Iterable[str] = ID_TABLES) -> None:
    """PostgreSQL: each table's id sequence past its largest id (rows inserted with their
    ids do not advance it). SQLite needs nothing."""
    if session.get_bind().dialect.name != "postgresql":
        return
    for table in tables:
        session.execute(
            text(
                f"SELECT setval(pg_get_serial_sequence('{table}', 'id'), "
                f"COALESCE((SELECT MAX(id) FROM {table}), 0) + 1, false)"
            )
        )
