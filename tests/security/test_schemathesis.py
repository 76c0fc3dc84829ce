"""Schemathesis against the app's own OpenAPI schema, in process: every operation, positive and
negative examples, all checks, as admin and as an agent (with the agent's real id on agent
routes). No 5xx, no undocumented status codes or content types, no response that breaks its
schema.

Bounded: ``VLP_SCHEMATHESIS_EXAMPLES`` examples per operation, role and mode (default 12, the
whole module runs in about a minute); ``VLP_FUZZ_SECONDS`` set means more examples and random
(not derandomised) generation.

Not covered here: the WebSocket routes (not in OpenAPI; see test_authz_matrix and
tests/api/test_stream.py, test_ingest.py) and meaningful image / event payloads for the upload
routes (schemathesis sends random bytes there, which must give 4xx; real hostile images are
in test_hostile_images.py and the fuzz target in test_decode_fuzz.py).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import hypothesis
import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given
from schemathesis import GenerationMode
from schemathesis.python import asgi as st_asgi
from schemathesis.specs.openapi.checks import positive_data_acceptance

from app.core.config import Settings
from app.main import create_app
from tests.conftest import ADMIN, ADMIN_HEADERS, CAMERA, grid_lamps

FUZZ = bool(os.environ.get("VLP_FUZZ_SECONDS"))
EXAMPLES = int(os.environ.get("VLP_SCHEMATHESIS_EXAMPLES", "100" if FUZZ else "12"))

# Operations whose valid inputs depend on more than the JSON schema can say, so that
# "schema-valid input rejected" (positive_data_acceptance) is expected there. Every other check
# still runs on them. Keep the reason: a new entry needs one.
CROSS_FIELD: dict[str, str] = {
    "POST /api/v1/lamps": "an ITF lamp (no frequency_hz) needs a 4-digit uid",
    "PUT /api/v1/lamps/{uid}": "4-digit ITF uid; the body uid must equal the path uid",
    "PATCH /api/v1/lamps/{uid}": "the merged lamp is validated like a new one",
    "POST /api/v1/lamps/import": "CSV / multipart text content is not described by a schema",
    "PUT /api/v1/floors/{name}/plan": "a PNG/JPEG file and a JSON transform inside multipart",
    "POST /api/v1/agents": "the camera's principal point must lie inside the image",
    "PATCH /api/v1/agents/{agent_id}": "the camera's principal point must lie inside the image",
    "POST /api/v1/surveys/{survey_id}/samples": "a detection needs a uid or a frequency_hz",
    "POST /api/v1/agents/{agent_id}/frames": "random bytes are not images",
    "POST /api/v1/agents/{agent_id}/events": "random bytes are rarely a valid event batch",
    "POST /api/v1/agents/{agent_id}/observations": "a valid observation may have no pose (422)",
    "POST /api/v1/zones": "a polygon of >= 3 vertices, or a center with its radius_m",
    "POST /api/v1/tasks": "robot and target must be existing agents of the right kinds",
    "POST /api/v1/surveys": "the survey's agent must exist",
    "POST /api/v1/surveys/{survey_id}/apply": "anchors / accepted keys must be in the survey",
    "POST /api/v1/surveys/{survey_id}/solve": "a survey needs samples before it can be solved",
    "PUT /omlox/v2/providers/locations": "each location's trackable must exist (or its "
    "provider be bound to one); vlp-* provider ids are VLP Hub's cameras",
    "PUT /omlox/v2/providers/{provider_id}/location": "the body's provider_id must equal the "
    "path's; the trackable must exist (or the provider be bound to one)",
    "PUT /omlox/v2/zones/{zone_id}/transform": "the zone's floor must be georeferenced first "
    "(PUT /omlox/v2/zones/{zone_id} with ground_control_points)",
    "PUT /omlox/v2/zones/{zone_id}": "ground_control_points must be pairs that fit a "
    "georeference; the floor's own fields (name, type, floor) may not change",
    "PUT /omlox/v2/fences/{fence_id}": "region, name and floor must be the safety zone's",
    "POST /omlox/v2/fences": "the floor must exist (zone_id or floor); a Point needs its "
    "radius; the region a real polygon; name and id unused",
}


def _operations() -> list[str]:
    app = create_app(Settings(database_url="sqlite://", _env_file=None))
    return [f"{m.upper()} {p}" for p, ops in app.openapi()["paths"].items() for m in ops]


OPERATIONS = _operations()


@dataclass
class Target:
    schema: schemathesis.BaseSchema
    agent_id: int
    agent_token: str


@pytest.fixture(scope="module")
def target(tmp_path_factory: pytest.TempPathFactory, migrated_template: Path) -> Iterator[Target]:
    path = tmp_path_factory.mktemp("schemathesis") / "vlp.db"
    shutil.copy(migrated_template, path)
    settings = Settings(
        database_url=f"sqlite:///{path}",
        admin_token=ADMIN,
        rate_limit_per_token="100000/second",
        rate_limit_anonymous="100000/second",
        _env_file=None,
    )
    with TestClient(create_app(settings)) as client:  # seed: lamps and one robot agent
        assert (
            client.post(
                "/api/v1/lamps/import", json=grid_lamps(), headers=ADMIN_HEADERS
            ).status_code
            == 200
        )
        r = client.post(
            "/api/v1/agents",
            json={"name": "robot-st", "kind": "robot", "camera": CAMERA, "height_m": 0.2},
            headers=ADMIN_HEADERS,
        )
        assert r.status_code == 201, r.text
        agent_id, token = r.json()["id"], r.json()["token"]
    app = create_app(settings)
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    # The bearer token is ours to send (admin or agent); schemathesis still checks, with
    # ignored_auth, that each operation refuses a request without it.
    schema.config.generation.update(with_security_parameters=False)
    try:
        yield Target(schema, agent_id, token)
    finally:
        st_asgi.shutdown_lifespans()  # the app's lifespan, started by schemathesis


def _run(target: Target, label: str, token: str, path_parameters: dict[str, int] | None) -> None:
    operation = target.schema[label.split(" ", 1)[1]][label.split(" ", 1)[0]]
    excluded = [positive_data_acceptance] if label in CROSS_FIELD else []
    failures: list[str] = []
    for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
        strategy = operation.as_strategy(generation_mode=mode, path_parameters=path_parameters)

        @given(case=strategy)
        @hypothesis.settings(
            max_examples=EXAMPLES,
            deadline=None,
            database=None,
            derandomize=not FUZZ,
            suppress_health_check=list(HealthCheck),
            phases=[hypothesis.Phase.explicit, hypothesis.Phase.generate],
        )
        def check(case: schemathesis.Case) -> None:
            case.call_and_validate(
                headers={"Authorization": f"Bearer {token}"}, excluded_checks=excluded
            )

        try:
            check()
        except hypothesis.errors.Unsatisfiable:
            continue  # no parameters at all: nothing negative to generate
        except BaseException as exc:  # FailureGroup is a BaseExceptionGroup
            if isinstance(exc, KeyboardInterrupt):
                raise
            failures.append(f"[{mode.value}] {exc}")
    assert not failures, "\n\n".join(failures)


@pytest.mark.parametrize("label", OPERATIONS)
def test_operation_as_admin(target: Target, label: str) -> None:
    _run(target, label, ADMIN, None)


@pytest.mark.parametrize("label", [op for op in OPERATIONS if "{agent_id}" in op])
def test_agent_operation_as_its_agent(target: Target, label: str) -> None:
    """The agent's own id in the path, so that agent-only routes run their real code."""
    _run(target, label, target.agent_token, {"agent_id": target.agent_id})


@pytest.mark.parametrize("label", [op for op in OPERATIONS if "{agent_id}" not in op])
def test_other_operation_as_an_agent(target: Target, label: str) -> None:
    _run(target, label, target.agent_token, None)


def test_cross_field_table_names_real_operations() -> None:
    assert set(CROSS_FIELD) <= set(OPERATIONS)
