"""Pose history, written in batches by a background task instead of one commit per fix."""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Any

import psycopg
from anyio import to_thread
from sqlalchemy import insert, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from app.db.models import Agent, PoseRecord
from app.services.history_query import purge_history
from app.services.idempotency import purge_idempotency_keys

log = logging.getLogger(__name__)


class HistoryWriter:
    def __init__(
        self,
        session_factory: sessionmaker[Session],
        flush_s: float = 0.5,
        max_pending: int = 100_000,
        retention_days: float = 0.0,
    ) -> None:
        self._retention_days = retention_days
        self._last_purge = 0.0
        self._factory = session_factory
        self._flush_s = flush_s
        self._max_pending = max_pending
        self._pending: list[dict[str, Any]] = []
        self._task: asyncio.Task[None] | None = None
        self.written = 0
        self.dropped = 0

    def add(self, record: dict[str, Any]) -> None:
        if len(self._pending) >= self._max_pending:
            self.dropped += 1  # bounded memory if the database stalls
            return
        self._pending.append(record)

    def start(self) -> None:
        self._task = asyncio.create_task(self._run(), name="history-writer")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
        await self.flush()

    async def _run(self) -> None:
        while True:
            await asyncio.sleep(self._flush_s)
            try:
                await self.flush()
                await self._purge_if_due()
            except Exception:  # keep the writer alive; the batch is retried next time
                log.exception("pose history flush failed")

    async def _purge_if_due(self, every_s: float = 3600.0) -> None:
        now = time.monotonic()
        if now - self._last_purge < every_s:
            return
        self._last_purge = now

        def purge() -> int:
            with self._factory() as session:
                return purge_history(session, self._retention_days)  # 0 days: keeps all

        removed = await to_thread.run_sync(purge)
        await to_thread.run_sync(purge_idempotency_keys, self._factory)
        if removed:
            log.info(
                "pose history: removed %d poses older than %g days", removed, self._retention_days
            )

    async def flush(self) -> None:
        if not self._pending:
            return
        batch, self._pending = self._pending, []
        try:
            await to_thread.run_sync(self._write, batch)
        except Exception:
            self._pending[:0] = batch
            raise
        self.written += len(batch)

    def _write(self, batch: list[dict[str, Any]]) -> None:
        with self._factory() as session:
            try:
                _insert(session, batch)
                session.commit()
            except (IntegrityError, psycopg.IntegrityError):
                # An agent was deleted since its fix was queued: keep the others.
                session.rollback()
                alive = set(session.scalars(select(Agent.id)))
                kept = [r for r in batch if r["agent_id"] in alive]
                if kept:
                    _insert(session, kept)
                    session.commit()


def _insert(session: Session, rows: list[dict[str, Any]]) -> None:
    """Insert pose records in the session's transaction: COPY on PostgreSQL (half the cost
    of a multi-row INSERT per row), a Core executemany elsewhere (the ORM's bulk path adds a
    third again). Every record has the same keys (``flows._fuse`` makes them)."""
    if session.get_bind().dialect.name != "postgresql":
        session.execute(insert(PoseRecord.__table__), rows)
        return
    columns = list(rows[0])
    raw = session.connection().connection.driver_connection
    sql = f"COPY {PoseRecord.__tablename__} ({', '.join(columns)}) FROM STDIN"
    with raw.cursor() as cur, cur.copy(sql) as copy:
        for row in rows:
            copy.write_row([row[c] for c in columns])
