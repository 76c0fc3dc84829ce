"""Agents and their credentials."""

from __future__ import annotations

from datetime import UTC, datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.models import Agent, ApiToken
from app.schemas.agent import AgentCreate, AgentUpdate
from app.services.auth import issue_token
from app.services.errors import NotFound
from app.services.lamps import ensure_floor


def list_agents(session: Session) -> list[Agent]:
    return list(session.scalars(select(Agent).order_by(Agent.id)))


def get_agent(session: Session, agent_id: int) -> Agent:
    agent = session.get(Agent, agent_id)
    if agent is None:
        raise NotFound(f"agent {agent_id} not found")
    return agent


def create_agent(session: Session, data: AgentCreate) -> tuple[Agent, str]:
    """Create the agent and its token in one transaction; the secret is returned once."""
    agent = Agent(
        name=data.name,
        kind=data.kind,
        camera=data.camera.model_dump(exclude_none=True),
        height_m=data.height_m,
        floor=data.floor,
    )
    session.add(agent)
    session.flush()
    if data.floor:
        ensure_floor(session, data.floor)
    _, secret = issue_token(session, "agent", agent.id)
    session.commit()
    return agent, secret


def update_agent(session: Session, agent_id: int, data: AgentUpdate) -> Agent:
    agent = get_agent(session, agent_id)
    changes = data.model_dump(exclude_unset=True)
    if "camera" in changes:
        changes["camera"] = data.camera.model_dump(exclude_none=True) if data.camera else None
        if changes["camera"] is None:
            changes.pop("camera")
    for key, value in changes.items():
        setattr(agent, key, value)
    if agent.floor:
        ensure_floor(session, agent.floor)
    session.commit()
    return agent


def delete_agent(session: Session, agent_id: int) -> None:
    session.delete(get_agent(session, agent_id))
    session.commit()


def create_viewer_token(session: Session) -> tuple[ApiToken, str]:
    row, secret = issue_token(session, "viewer")
    session.commit()
    return row, secret


def revoke_tokens_of(session: Session, agent_id: int) -> None:
    now = datetime.now(UTC)
    for tok in session.scalars(select(ApiToken).where(ApiToken.agent_id == agent_id)):
        tok.revoked_at = now
    session.commit()
