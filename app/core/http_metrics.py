"""HTTP request metrics (``http_requests_total``, ``http_request_duration_seconds`` ...) from
prometheus-fastapi-instrumentator, with each request's route template looked up once per
method and path rather than on every request.

The instrumentator names a request's handler (``/omlox/v2/providers/{provider_id}/location``)
by flattening the application's routes and matching the request against each of them: with
this application's 170 routes that cost 1.3 ms of CPU a request, as much as the rest of a small
``PUT`` together (cProfile of ``bench.omlox``). The routes do not change once the app is built,
so the answer for a ``(method, path, root_path)`` is kept, in a bounded LRU: paths that carry
ids (one per agent or provider) stay few, and a client sending random paths only evicts.
"""

from __future__ import annotations

from collections import OrderedDict

from fastapi import FastAPI
from prometheus_fastapi_instrumentator import Instrumentator
from prometheus_fastapi_instrumentator.middleware import PrometheusInstrumentatorMiddleware
from starlette.requests import Request

#: Route names kept (method, path, root_path) -> (handler, templated).
ROUTE_CACHE_SIZE = 4096


class CachedRouteMiddleware(PrometheusInstrumentatorMiddleware):
    """The instrumentator's middleware with its handler lookup memoised."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self._names: OrderedDict[tuple[str, str, str], tuple[str, bool]] = OrderedDict()

    def _get_handler(self, request: Request) -> tuple[str, bool]:
        scope = request.scope
        key = (scope.get("method", ""), scope.get("path", ""), scope.get("root_path", ""))
        hit = self._names.get(key)
        if hit is not None:
            self._names.move_to_end(key)
            return hit
        found = super()._get_handler(request)
        self._names[key] = found
        if len(self._names) > ROUTE_CACHE_SIZE:
            self._names.popitem(last=False)
        return found


def instrument(app: FastAPI, excluded: list[str]) -> None:
    """Instrument ``app`` and expose ``/metrics`` (the instrumentator's defaults), with the
    memoised handler lookup in place of the instrumentator's own middleware."""
    Instrumentator(excluded_handlers=excluded).instrument(app).expose(app, include_in_schema=False)
    swapped = 0
    for entry in app.user_middleware:
        cls: object = entry.cls
        if cls is PrometheusInstrumentatorMiddleware:
            entry.cls = CachedRouteMiddleware
            swapped += 1
    if swapped != 1:  # a new instrumentator version that adds it otherwise: fail loudly
        raise RuntimeError(f"expected one instrumentator middleware, found {swapped}")
