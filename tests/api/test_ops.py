"""Operations endpoints: readiness, metrics, request ids."""

from __future__ import annotations

from fastapi.testclient import TestClient
from pytest import MonkeyPatch
from starlette.requests import Request

from app.core import http_metrics
from app.core.config import Settings
from app.positioning.geometry import Pose
from tests.api.test_observations import LAMPS, post, sightings
from tests.conftest import ADMIN_HEADERS, create_agent, create_lamps, make_client


def test_readyz_reports_database_and_bus(client: TestClient) -> None:
    r = client.get("/readyz")
    assert r.status_code == 200
    assert r.json() == {"status": "ok", "database": "ok", "redis": "disabled"}


def test_readyz_is_503_when_redis_is_unreachable(settings: Settings) -> None:
    broken = settings.model_copy(update={"redis_url": "redis://127.0.0.1:1/0"})
    with make_client(broken) as client:
        r = client.get("/readyz")
        assert r.status_code == 503
        assert r.json()["redis"].startswith("error")


def test_metrics_count_observations_and_solve_time(client: TestClient) -> None:
    create_lamps(client, LAMPS)
    agent_id, headers = create_agent(client)
    post(client, agent_id, headers, lamps=sightings(Pose.from_ypr(0.6, 0.6, 0.2)))
    post(client, agent_id, headers, lamps=[])
    text = client.get("/metrics").text
    assert 'vlp_observations_total{reason="",result="accepted"}' in text
    assert 'result="rejected"' in text
    assert "vlp_solve_seconds_bucket" in text and "vlp_ws_clients" in text
    assert "http_request_duration_seconds" in text


def _route_middleware(client: TestClient) -> http_metrics.CachedRouteMiddleware:
    client.get("/healthz")  # the middleware stack is built on the first request
    middleware = client.app.middleware_stack  # type: ignore[attr-defined]
    while middleware is not None and not isinstance(middleware, http_metrics.CachedRouteMiddleware):
        middleware = getattr(middleware, "app", None)
    assert middleware is not None, "the memoised instrumentator middleware is in the stack"
    return middleware


def _scope(client: TestClient, method: str, path: str) -> dict[str, object]:
    return {"type": "http", "method": method, "path": path, "root_path": "",
            "app": client.app, "headers": [], "query_string": b""}  # fmt: skip


def test_request_metrics_name_the_route_template_once_looked_up(client: TestClient) -> None:
    """The handler label is the route's template (ids folded), looked up once per method and
    path; paths no route serves are not templated (the instrumentator groups them as
    ``none``, never labelled with what a client sent)."""
    mw = _route_middleware(client)
    path = "/omlox/v2/providers/uwb-7/location"
    first = mw._get_handler(Request(_scope(client, "PUT", path)))
    assert first == ("/omlox/v2/providers/{provider_id}/location", True)
    assert mw._get_handler(Request(_scope(client, "PUT", path))) == first
    assert ("PUT", path, "") in mw._names
    assert mw._get_handler(Request(_scope(client, "GET", "/api/v1/agents/12"))) == (
        "/api/v1/agents/{agent_id}",
        True,
    )
    assert mw._get_handler(Request(_scope(client, "GET", "/no-such-thing")))[1] is False
    text = client.get("/metrics").text
    assert "http_request_duration_seconds" in text and "no-such-thing" not in text


def test_route_cache_is_bounded(monkeypatch: MonkeyPatch, client: TestClient) -> None:
    monkeypatch.setattr(http_metrics, "ROUTE_CACHE_SIZE", 4)
    mw = _route_middleware(client)
    for i in range(20):
        mw._get_handler(Request(_scope(client, "GET", f"/api/v1/agents/{1000 + i}")))
    assert len(mw._names) <= 4
    assert ("GET", "/api/v1/agents/1019", "") in mw._names  # the newest kept


def test_request_id_is_echoed_or_made(client: TestClient) -> None:
    assert (
        client.get("/healthz", headers={"X-Request-ID": "abc-1"}).headers["x-request-id"] == "abc-1"
    )
    assert len(client.get("/healthz").headers["x-request-id"]) == 32


def test_rate_limit_per_token_gives_429_with_retry_after(settings: Settings) -> None:
    tight = settings.model_copy(
        update={"rate_limit_per_token": "5/minute", "rate_limit_anonymous": "3/minute"}
    )
    with make_client(tight) as client:
        codes = [client.get("/api/v1/lamps", headers=ADMIN_HEADERS).status_code for _ in range(7)]
        assert codes[:5] == [200] * 5 and codes[5:] == [429, 429]
        r = client.get("/api/v1/lamps", headers=ADMIN_HEADERS)
        assert int(r.headers["retry-after"]) >= 1 and "rate limit" in r.json()["detail"]
        # A token that does not resolve is no identity with a budget of its own: it is charged
        # to the client address, like requests without a token. Health checks are not limited.
        assert (
            client.get("/api/v1/lamps", headers={"Authorization": "Bearer nope"}).status_code == 401
        )
        assert all(client.get("/healthz").status_code == 200 for _ in range(10))
        anon = [client.get("/api/v1/config").status_code for _ in range(3)]
        assert anon == [200, 200, 429]


def test_body_limit_applies_while_streaming(settings: Settings) -> None:
    small = settings.model_copy(update={"max_body_bytes": 2048})
    with make_client(small) as client:
        from tests.conftest import ADMIN_HEADERS

        big = b'{"uid": "0001", "x": 0, "y": 0, "z": 2, "floor": "' + b"a" * 4000 + b'"}'
        r = client.post(
            "/api/v1/lamps",
            content=big,
            headers=ADMIN_HEADERS | {"Content-Type": "application/json"},
        )
        assert r.status_code == 413

        def chunks():  # no Content-Length: a chunked body
            for _ in range(10):
                yield b" " * 500

        r = client.post(
            "/api/v1/lamps",
            content=chunks(),
            headers=ADMIN_HEADERS | {"Content-Type": "application/json"},
        )
        assert r.status_code == 413 and "exceeds" in r.json()["detail"]
        ok = client.post(
            "/api/v1/lamps", json={"uid": "0001", "x": 0, "y": 0, "z": 2}, headers=ADMIN_HEADERS
        )
        assert ok.status_code == 201
