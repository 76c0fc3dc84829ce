"""Pose history, written in batches by a background task instead of one commit per fix."""

from __future__ import annotations

import asyncio
import logging
from typing import Any

from anyio import to_thread
from sqlalchemy import insert, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from app.db.models import Agent, PoseRecord

log = logging.getLogger(__name__)


class HistoryWriter:
    def __init__(
        self,
        session_factory: sessionmaker[Session],
        flush_s: float = 0.5,
        max_pending: int = 100_000,
    ) -> None:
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
            except Exception:  # keep the writer alive; the batch is retried next time
                log.exception("pose history flush failed")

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
                session.execute(insert(PoseRecord), batch)
                session.commit()
            except IntegrityError:
                # An agent was deleted since its fix was queued: keep the others.
                session.rollback()
                alive = set(session.scalars(select(Agent.id)))
                kept = [r for r in batch if r["agent_id"] in alive]
                if kept:
                    session.execute(insert(PoseRecord), kept)
                    session.commit()
