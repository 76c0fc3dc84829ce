"""Authorisation matrix: every route of the app (REST and WebSocket) against every kind of
caller. The expectations are one table (ROUTES, by policy, and POLICIES, by caller); a route
the table does not name fails ``test_every_route_has_a_policy``.

Callers: no token, a malformed token, a revoked agent token, a viewer, the agent that owns the
object in the path ("agent A"), another agent ("agent B") and the admin. Expected classes:
``401``, ``403``, or ``ok`` (anything else below 500: 2xx, 404, 409, 422...). Bodies are
deliberately invalid (an unknown field) so that an allowed write is a 422 with no side effect;
where the route itself decides who may act on the object, a valid body is sent, because
validation comes before that decision.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from fastapi.routing import APIRoute, APIWebSocketRoute, _IncludedRouter
from fastapi.testclient import TestClient
from starlette.routing import BaseRoute, Mount, Route
from starlette.websockets import WebSocketDisconnect

from app.core.config import Settings
from app.main import create_app
from tests.conftest import ADMIN, ADMIN_HEADERS, create_agent, grid_lamps, viewer_headers

CALLERS = ("none", "bad", "revoked", "viewer", "agent_own", "agent_other", "admin")
OK, U, F = "ok", "401", "403"

# Policy -> expected class per caller (in CALLERS order).
POLICIES: dict[str, tuple[str, ...]] = {
    #                      none bad revoked viewer own other admin
    "public": (OK, OK, OK, OK, OK, OK, OK),
    "reader": (U, U, U, OK, OK, OK, OK),
    "any_token": (U, U, U, OK, OK, OK, OK),  # like reader, but a token even on a public dashboard
    "reader_or_own": (U, U, U, OK, OK, F, OK),
    "admin": (U, U, U, F, F, F, OK),
    "own_agent": (U, U, U, F, OK, F, F),
    "own_agent_or_admin": (U, U, U, F, OK, F, OK),
    # WebSockets: tokens in ?token=; a refused caller is closed with 1008 ("403" here).
    "ws_viewer": (F, F, F, OK, F, F, OK),
    "ws_own_agent": (F, F, F, F, OK, F, F),
    # omlox (/omlox/v2): reads for viewers and admins; locations posted by admins and agents
    # (an agent for its own trackable: the body decides).
    "omlox_reader": (U, U, U, OK, F, F, OK),
    # A read sent as PUT (a coordinate transform): a reader's, but like every non-GET it needs
    # a token even on a public dashboard (refused before its body is read).
    "omlox_put_reader": (U, U, U, OK, F, F, OK),
    "omlox_writer": (U, U, U, F, OK, OK, OK),
    # Once agent A's post bound the provider to A, agent B's post for it is refused.
    "omlox_writer_bound": (U, U, U, F, OK, F, OK),
}
# With VLP_PUBLIC_DASHBOARD=true, the reads need no token (a bad token is still refused).
PUBLIC_DASHBOARD_NONE = {
    "reader": OK,
    "reader_or_own": OK,
    "ws_viewer": OK,
    "omlox_reader": OK,
}

ROUTES: dict[str, str] = {
    "GET /healthz": "public",
    "GET /readyz": "public",
    "GET /metrics": "public",
    "GET /agent": "public",
    "GET /openapi.json": "public",
    "GET /docs": "public",
    "GET /ca": "public",
    "GET /ca.crt": "public",
    "GET /redoc": "public",
    "GET /api/v1/config": "public",
    "GET /api/v1/lamps": "reader",
    "POST /api/v1/lamps": "admin",
    "GET /api/v1/lamps/export": "reader",
    "POST /api/v1/lamps/import": "admin",
    "GET /api/v1/lamps/{uid}": "reader",
    "PUT /api/v1/lamps/{uid}": "admin",
    "PATCH /api/v1/lamps/{uid}": "admin",
    "DELETE /api/v1/lamps/{uid}": "admin",
    "GET /api/v1/lamps/{uid}/sightings": "admin",
    "GET /api/v1/floors": "reader",
    "PUT /api/v1/floors/{name}/plan": "admin",
    "PATCH /api/v1/floors/{name}/plan": "admin",
    "GET /api/v1/floors/{name}/plan": "reader",
    "DELETE /api/v1/floors/{name}/plan": "admin",
    "POST /api/v1/agents": "admin",
    "GET /api/v1/agents": "reader",
    "GET /api/v1/agents/{agent_id}": "reader_or_own",
    "PATCH /api/v1/agents/{agent_id}": "admin",
    "DELETE /api/v1/agents/{agent_id}": "admin",
    "POST /api/v1/tokens": "admin",
    "GET /api/v1/tokens": "admin",
    "DELETE /api/v1/tokens/{token_id}": "admin",
    "POST /api/v1/tokens/{token_id}/rotate": "admin",
    "POST /api/v1/agents/{agent_id}/token/rotate": "own_agent_or_admin",
    "POST /api/v1/agents/{agent_id}/observations": "own_agent",
    "POST /api/v1/agents/{agent_id}/observations/batch": "own_agent",
    "POST /api/v1/agents/{agent_id}/events": "own_agent",
    "POST /api/v1/agents/{agent_id}/frames": "own_agent",
    "GET /api/v1/audit": "admin",
    "GET /api/v1/auth/me": "any_token",
    "POST /api/v1/surveys": "admin",
    "GET /api/v1/surveys": "admin",
    "GET /api/v1/surveys/{survey_id}": "own_agent_or_admin",
    "POST /api/v1/surveys/{survey_id}/samples": "own_agent_or_admin",
    "POST /api/v1/surveys/{survey_id}/solve": "admin",
    "POST /api/v1/surveys/{survey_id}/apply": "admin",
    "GET /api/v1/agents/{agent_id}/track": "reader_or_own",
    "GET /api/v1/agents/{agent_id}/goal": "reader_or_own",
    "GET /api/v1/agents/{agent_id}/history": "reader_or_own",
    "POST /api/v1/zones": "admin",
    "GET /api/v1/zones": "reader",
    "DELETE /api/v1/zones/{zone_id}": "admin",
    "POST /api/v1/tasks": "admin",
    "GET /api/v1/tasks": "reader",
    "GET /api/v1/tasks/{task_id}": "reader",
    "DELETE /api/v1/tasks/{task_id}": "admin",
    "GET /api/v1/events": "reader",
    "WS /ws/v1/positions": "ws_viewer",
    "WS /ws/v1/agents/{agent_id}": "ws_own_agent",
    "GET /omlox/v2/fences": "omlox_reader",
    "GET /omlox/v2/fences/summary": "omlox_reader",
    "GET /omlox/v2/fences/{fence_id}": "omlox_reader",
    "GET /omlox/v2/fences/{fence_id}/trackables": "omlox_reader",
    "GET /omlox/v2/providers": "omlox_reader",
    "GET /omlox/v2/providers/locations": "omlox_reader",
    "GET /omlox/v2/providers/summary": "omlox_reader",
    "GET /omlox/v2/providers/{provider_id}": "omlox_reader",
    "GET /omlox/v2/providers/{provider_id}/location": "omlox_reader",
    "GET /omlox/v2/providers/{provider_id}/trackables": "omlox_reader",
    "GET /omlox/v2/trackables": "omlox_reader",
    "GET /omlox/v2/trackables/summary": "omlox_reader",
    "GET /omlox/v2/trackables/{trackable_id}": "omlox_reader",
    "GET /omlox/v2/trackables/{trackable_id}/fences": "omlox_reader",
    "GET /omlox/v2/trackables/{trackable_id}/location": "omlox_reader",
    "GET /omlox/v2/trackables/{trackable_id}/locations": "omlox_reader",
    "GET /omlox/v2/trackables/{trackable_id}/providers": "omlox_reader",
    "GET /omlox/v2/zones": "omlox_reader",
    "GET /omlox/v2/zones/summary": "omlox_reader",
    "GET /omlox/v2/zones/{zone_id}": "omlox_reader",
    "PUT /omlox/v2/zones/{zone_id}/transform": "omlox_put_reader",
    "GET /omlox/v2/fences/{fence_id}/events": "omlox_reader",
    "GET /omlox/v2/fences/{fence_id}/motions": "omlox_reader",
    "GET /omlox/v2/trackables/motions": "omlox_reader",
    "GET /omlox/v2/trackables/{trackable_id}/motion": "omlox_reader",
    # The omlox objects VLP Hub keeps itself: a floor's georeference, a fence's rules.
    "PUT /omlox/v2/fences/{fence_id}": "admin",
    # Fences created and deleted through omlox are safety zones: the admin's, as /zones.
    "POST /omlox/v2/fences": "admin",
    "DELETE /omlox/v2/fences": "admin",
    "DELETE /omlox/v2/fences/{fence_id}": "admin",
    "PUT /omlox/v2/zones/{zone_id}": "admin",
    "PUT /omlox/v2/providers/locations": "omlox_writer_bound",
    "PUT /omlox/v2/providers/{provider_id}/location": "omlox_writer",
    "WS /omlox/v2/ws/socket": "ws_viewer",
}

# Valid bodies where the route decides on the object after validating the body.
VALID_BODIES: dict[str, Any] = {
    "POST /api/v1/surveys/{survey_id}/samples": {
        "ts": 1.0,
        "pose": {"x": 0.0, "y": 0.0, "z": 0.2, "yaw_deg": 0.0},
        "detections": [],
    },
    "POST /api/v1/agents/{agent_id}/token/rotate": {"overlap_s": 60},
    "PUT /omlox/v2/providers/locations": [
        {
            "position": {"type": "Point", "coordinates": [1.0, 1.0]},
            "source": "0",
            "provider_type": "uwb",
            "provider_id": "authz-tag",
        }
    ],
    "PUT /omlox/v2/providers/{provider_id}/location": {
        "position": {"type": "Point", "coordinates": [1.0, 1.0]},
        "source": "0",
        "provider_type": "uwb",
        "provider_id": "authz-tag",
    },
}
INVALID_BODY = {"not_a_field": 1}


def _walk(routes: list[BaseRoute]) -> Iterator[BaseRoute]:
    for route in routes:
        if isinstance(route, _IncludedRouter):
            yield from _walk(route.original_router.routes)
        else:
            yield route


def app_routes() -> list[str]:
    app = create_app(Settings(database_url="sqlite://", _env_file=None))
    found: list[str] = []
    for route in _walk(app.routes):
        if isinstance(route, APIWebSocketRoute):
            found.append(f"WS {route.path}")
        elif isinstance(route, APIRoute | Route):
            found += [f"{m} {route.path}" for m in sorted(route.methods or ()) if m != "HEAD"]
        elif isinstance(route, Mount):
            assert route.name == "web", f"unexpected mount {route.path!r}: add it to the matrix"
        else:
            raise AssertionError(f"unknown route type {type(route).__name__}")
    return found


ALL_ROUTES = app_routes()


def test_every_route_has_a_policy() -> None:
    missing = sorted(set(ALL_ROUTES) - set(ROUTES))
    stale = sorted(set(ROUTES) - set(ALL_ROUTES))
    assert not missing, f"routes without an entry in the authorisation matrix: {missing}"
    assert not stale, f"matrix entries for routes that no longer exist: {stale}"


@dataclass
class World:
    client: TestClient
    tokens: dict[str, str | None]
    params: dict[str, str]


def _world(settings: Settings) -> Iterator[World]:
    with TestClient(create_app(settings)) as client:
        assert (
            client.post(
                "/api/v1/lamps/import", json=grid_lamps(), headers=ADMIN_HEADERS
            ).status_code
            == 200
        )
        a_id, a_headers = create_agent(client, "robot-a", kind="robot", height_m=0.2)
        b_id, b_headers = create_agent(client, "phone-b", kind="phone")
        c_id, c_headers = create_agent(client, "robot-c", kind="robot")
        viewer = viewer_headers(client)
        tokens = client.get("/api/v1/tokens", headers=ADMIN_HEADERS).json()
        c_token = next(t["id"] for t in tokens if t["agent_id"] == c_id)
        viewer_token = next(t["id"] for t in tokens if t["role"] == "viewer")
        assert client.delete(f"/api/v1/tokens/{c_token}", headers=ADMIN_HEADERS).status_code == 204
        survey = client.post("/api/v1/surveys", json={"agent_id": a_id}, headers=ADMIN_HEADERS)
        zone = client.post(
            "/api/v1/zones",
            json={
                "name": "z",
                "floor": "0",
                "polygon": [[0, 0], [1, 0], [1, 1]],
                "safety_distance_m": 1.0,
            },
            headers=ADMIN_HEADERS,
        )
        task = client.post(
            "/api/v1/tasks", json={"robot": a_id, "target_agent": b_id}, headers=ADMIN_HEADERS
        )
        for r in (survey, zone, task):
            assert r.status_code == 201, r.text

        def bearer(h: dict[str, str]) -> str:
            return h["Authorization"].removeprefix("Bearer ")

        yield World(
            client,
            {
                "none": None,
                "bad": "vlp_" + "x" * 43,
                "revoked": bearer(c_headers),
                "viewer": bearer(viewer),
                "agent_own": bearer(a_headers),
                "agent_other": bearer(b_headers),
                "admin": ADMIN,
            },
            {
                "agent_id": str(a_id),
                "uid": "0101",
                "name": "0",
                "token_id": str(viewer_token),
                "survey_id": str(survey.json()["id"]),
                "zone_id": str(zone.json()["id"]),
                "task_id": str(task.json()["id"]),
            },
        )


def _settings(tmp_path: Path, migrated_template: Path, public: bool) -> Settings:
    path = tmp_path / "authz.db"
    shutil.copy(migrated_template, path)
    return Settings(
        database_url=f"sqlite:///{path}",
        admin_token=ADMIN,
        public_dashboard=public,
        rate_limit_per_token="100000/second",
        rate_limit_anonymous="100000/second",
        ws_heartbeat_s=1.0,
        token_cache_s=0,
        _env_file=None,
    )


def _classify_http(status: int) -> str:
    assert status < 500, f"server error {status}"
    return U if status == 401 else F if status == 403 else OK


def _call(world: World, route: str, caller: str) -> str:
    method, template = route.split(" ", 1)
    path = template
    for key, value in world.params.items():
        path = path.replace("{" + key + "}", value)
    token = world.tokens[caller]
    if method == "WS":
        url = path + (f"?token={token}" if token else "")
        try:
            with world.client.websocket_connect(url) as ws:
                if route == "WS /ws/v1/positions":
                    assert ws.receive_json()["type"] in ("snapshot", "heartbeat")
                ws.close()
        except WebSocketDisconnect as exc:
            assert exc.code == 1008, f"refused with {exc.code}"
            return F
        return OK
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    kwargs: dict[str, Any] = {}
    if method in ("POST", "PUT", "PATCH"):
        kwargs["json"] = VALID_BODIES.get(route, INVALID_BODY)
    r = world.client.request(method, path, headers=headers, **kwargs)
    if r.status_code == 401:
        assert r.headers.get("www-authenticate") == "Bearer", route
    return _classify_http(r.status_code)


@pytest.fixture(scope="module")
def shared_world(
    tmp_path_factory: pytest.TempPathFactory, migrated_template: Path
) -> Iterator[World]:
    """One world for the routes that change nothing with these bodies (all but DELETEs)."""
    yield from _world(_settings(tmp_path_factory.mktemp("authz"), migrated_template, public=False))


def _check(world: World, route: str) -> None:
    expected = dict(zip(CALLERS, POLICIES[ROUTES[route]], strict=True))
    got = {caller: _call(world, route, caller) for caller in CALLERS}  # admin last
    wrong = {c: (got[c], expected[c]) for c in CALLERS if got[c] != expected[c]}
    assert not wrong, f"{route}: caller -> (got, expected): {wrong}"


@pytest.mark.parametrize("route", sorted(r for r in ROUTES if not r.startswith("DELETE ")))
def test_route_against_every_caller(route: str, shared_world: World) -> None:
    _check(shared_world, route)


@pytest.mark.parametrize("route", sorted(r for r in ROUTES if r.startswith("DELETE ")))
def test_delete_route_against_every_caller(
    route: str, tmp_path: Path, migrated_template: Path
) -> None:
    for world in _world(_settings(tmp_path, migrated_template, public=False)):
        _check(world, route)


def test_public_dashboard_opens_reads_only(tmp_path: Path, migrated_template: Path) -> None:
    """With VLP_PUBLIC_DASHBOARD=true, anonymous callers read; they still cannot write, and a
    bad token is still refused."""
    wrong = {}
    for world in _world(_settings(tmp_path, migrated_template, public=True)):
        for route, policy in sorted(ROUTES.items()):
            if route.split(" ", 1)[0] == "DELETE":
                continue  # would change the world for the routes after it
            expected = PUBLIC_DASHBOARD_NONE.get(policy, POLICIES[policy][0])
            got = _call(world, route, "none")
            if got != expected:
                wrong[route] = (got, expected)
            bad = _call(world, route, "bad")
            if bad != POLICIES[policy][1]:
                wrong[route + " (bad token)"] = (bad, POLICIES[policy][1])
    assert not wrong, wrong
