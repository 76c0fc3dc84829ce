"""Calibration surveys: a robot drives under the lamps, the server builds the lamp map."""

from __future__ import annotations

from typing import Any

from anyio import to_thread
from fastapi import APIRouter, HTTPException, status

from app.api.deps import AdminDep, IdPath, PrincipalDep, SessionDep, StateDep
from app.schemas.common import ERROR_RESPONSES
from app.schemas.survey import (
    SurveyApply,
    SurveyApplyOut,
    SurveyCreate,
    SurveyRead,
    SurveySampleIn,
    SurveySamplesIn,
    SurveySolve,
)
from app.services import surveys as service
from app.services.auth import Principal
from app.state import AppState

router = APIRouter(prefix="/api/v1", tags=["surveys"], responses=ERROR_RESPONSES)


def _may_use(principal: Principal, agent_id: int | None) -> None:
    if principal.role == "admin":
        return
    if principal.role == "agent" and principal.agent_id == agent_id:
        return
    raise HTTPException(status.HTTP_403_FORBIDDEN, "only the survey's robot or an admin")


@router.post(
    "/surveys",
    response_model=SurveyRead,
    status_code=status.HTTP_201_CREATED,
    summary="Open a survey for a robot agent",
)
def create_survey(data: SurveyCreate, session: SessionDep, admin: AdminDep) -> SurveyRead:
    survey = service.create_survey(session, data, admin.actor)
    return service.survey_read(session, survey)


@router.get("/surveys", response_model=list[SurveyRead], summary="List surveys, newest first")
def list_surveys(session: SessionDep, _: AdminDep) -> list[SurveyRead]:
    return [service.survey_read(session, s) for s in service.list_surveys(session)]


@router.get(
    "/surveys/{survey_id}",
    response_model=SurveyRead,
    summary="A survey and its proposed map, compared with the registry",
)
def get_survey(survey_id: IdPath, session: SessionDep, principal: PrincipalDep) -> SurveyRead:
    survey = service.get_survey(session, survey_id)
    _may_use(principal, survey.agent_id)
    return service.survey_read(session, survey)


@router.post("/surveys/{survey_id}/samples", summary="Post one sample or {samples: [...]}")
def post_samples(
    survey_id: IdPath,
    body: SurveySampleIn | SurveySamplesIn,
    session: SessionDep,
    principal: PrincipalDep,
) -> dict[str, int]:
    survey = service.get_survey(session, survey_id)
    _may_use(principal, survey.agent_id)
    samples = body.samples if isinstance(body, SurveySamplesIn) else [body]
    total = service.add_samples(session, survey, samples)
    return {"accepted": len(samples), "samples": total}


@router.post(
    "/surveys/{survey_id}/solve",
    response_model=SurveyRead,
    summary="Run the calibration pipeline over the samples",
)
async def solve_survey(
    survey_id: IdPath, state: StateDep, _: AdminDep, body: SurveySolve | None = None
) -> SurveyRead:
    """The body (optional): the solver's settings, each left out keeps the survey's (422 for a
    value out of bounds; docs/api.md)."""

    def run() -> SurveyRead:
        with state.session_factory() as session:
            survey = service.solve_survey(session, service.get_survey(session, survey_id), body)
            return service.survey_read(session, survey)

    return await to_thread.run_sync(run, limiter=state.cpu_limiter)


@router.post(
    "/surveys/{survey_id}/apply",
    response_model=SurveyApplyOut,
    summary="Write the proposed lamps into the registry (one transaction, audited)",
)
def apply_survey(
    survey_id: IdPath, body: SurveyApply, session: SessionDep, state: StateDep, admin: AdminDep
) -> dict[str, Any]:
    survey = service.get_survey(session, survey_id)
    result = service.apply_survey(session, survey, body, admin.actor)
    _lamps_changed(state)
    return result | {"survey": service.survey_read(session, survey).model_dump(mode="json")}


def _lamps_changed(state: AppState) -> None:
    state.registry.invalidate_lamps()
    state.publish_from_thread("lamps_changed")
