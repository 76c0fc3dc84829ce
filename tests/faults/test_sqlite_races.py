"""Check-then-insert races found by the concurrent-writer fault test, made deterministic."""

from __future__ import annotations

from typing import Any

import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.db.models import Floor, Site
from app.db.session import make_engine, make_session_factory
from app.services import lamps as service


def test_ensure_floor_survives_losing_the_race(
    db_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two first references to a floor: both read "no floor", the loser's insert fails the
    unique constraint. It must find the winner's floor, not fail the request (a 500)."""
    factory = make_session_factory(make_engine(db_url))
    with factory() as winner:
        service.ensure_floor(winner, "7")
        winner.commit()
    with factory() as loser:
        real_scalar = loser.scalar
        stale = {"floor": 1}

        def scalar(stmt: Any, *args: Any, **kwargs: Any) -> Any:
            if stale["floor"] and "FROM floors" in str(stmt):
                stale["floor"] -= 1
                return None  # what it read before the winner committed
            return real_scalar(stmt, *args, **kwargs)

        monkeypatch.setattr(loser, "scalar", scalar)
        service.ensure_floor(loser, "7")
        loser.commit()
    with factory() as check:
        assert check.scalar(select(func.count()).select_from(Floor)) == 1
        assert check.scalar(select(func.count()).select_from(Site)) == 1


def test_ensure_floor_creates_site_and_floor(db_url: str) -> None:
    factory = make_session_factory(make_engine(db_url))
    with factory() as session:
        service.ensure_floor(session, "A")
        service.ensure_floor(session, "A")
        session.commit()
        assert isinstance(session, Session)
        assert session.scalar(select(func.count()).select_from(Floor)) == 1
