"""The omlox hub API (``/omlox/v2``) over VLP Hub's own model (see ``app.omlox.model``): zones
(floors), providers (agents' cameras and external providers), trackables (agents), fences (the
coordinator's safety zones) and locations. ``PUT /providers/locations`` and
``PUT /providers/{id}/location`` are inputs: an external provider's positions go through the
pipeline (``app.pipeline.external``) like any fix.

Reads need an admin or viewer token (or none on a public dashboard); a location may be posted by
an admin token (for any trackable) or by an agent's token (for that agent only). The omlox
objects VLP Hub has no place for are written by an admin token only: a floor's georeference
(``PUT /zones/{id}``: ``ground_control_points``) and a fence's rules (``PUT /fences/{id}``:
``timeout``, ``exit_tolerance``, ``tolerance_timeout``, ``exit_delay``, ``extrusion``,
``foreign_id``).

``crs``: ``local`` (a floor's metres, the default) or ``EPSG:4326`` (WGS84 ``[lon, lat, z]``)
where the floor is georeferenced (a single location of a floor without one: 400; lists leave
such locations out).
"""

from __future__ import annotations

import math
import uuid
from datetime import UTC, datetime
from typing import Annotated, Any, Literal

import numpy as np
from anyio import to_thread
from fastapi import APIRouter, Depends, Request, Response
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from sqlalchemy import select

from app.api.deps import AdminDep, OptionalPrincipalDep, PrincipalDep, StateDep
from app.db.models import Agent, Floor, Site, Zone
from app.omlox import geo, model
from app.omlox.errors import RESPONSES, OmloxError, OmloxRoute
from app.omlox.fences import RULE_FIELDS, FenceShape, shape_of
from app.omlox.live import FENCES_MESSAGE, GEOREF_MESSAGE, WGS84, OmloxLive, load_fences
from app.omlox.registry import PROVIDER_MESSAGE, provider_message, store_binding
from app.omlox.tables import OmloxFenceEvent, OmloxFenceRules, OmloxZoneGeoref
from app.pipeline.external import ExternalFix, process_external
from app.positioning.coop.proximity import Zone as ZoneShape
from app.schemas.common import Finite, Horizontal
from app.schemas.coop import ZoneCreate
from app.services.auth import Principal
from app.state import AppState

PREFIX = "/omlox/v2"
router = APIRouter(prefix=PREFIX, tags=["omlox"], route_class=OmloxRoute, responses=RESPONSES)
#: The providers' location writes, the routes every external fix takes: included ahead of the
#: other routers (FastAPI matches a request against the routes in order, ~5 us each).
locations_router = APIRouter(
    prefix=PREFIX, tags=["omlox"], route_class=OmloxRoute, responses=RESPONSES
)

#: The coordinate references VLP Hub serves and accepts: a floor's metres, or WGS84 where the
#: floor is georeferenced.
Crs = Literal["local", "EPSG:4326"]
#: The provider types an external provider may post (the definition's; ``vlp`` is VLP Hub's).
ExternalType = Literal["uwb", "gps", "wifi", "rfid", "ibeacon", "virtual", "unknown"]

#: Most locations one ``PUT /providers/locations`` carries.
MAX_LOCATIONS = 1000


async def get_live(request: Request) -> OmloxLive:
    live: OmloxLive = request.app.state.omlox
    await live.wait_ready()  # the stored bindings, georeferences and fences are loaded
    return live


LiveDep = Annotated[OmloxLive, Depends(get_live)]


async def require_viewer(state: StateDep, principal: OptionalPrincipalDep) -> Principal | None:
    if principal is None:
        if state.settings.public_dashboard:
            return None
        raise OmloxError(401, "missing bearer token (Authorization: Bearer <token>)")
    if principal.role not in ("admin", "viewer"):
        raise OmloxError(403, "an admin or viewer token is required")
    return principal


ViewerDep = Annotated[Principal | None, Depends(require_viewer)]


# ---------------------------------------------------------------- the model, read


def _agents(state: AppState) -> list[tuple[int, str, str]]:
    with state.session_factory() as session:
        return [(a.id, a.name, a.kind) for a in session.scalars(select(Agent).order_by(Agent.id))]


def _floors(state: AppState) -> list[tuple[str, str | None, bool]]:
    with state.session_factory() as session:
        rows = session.execute(
            select(Floor.name, Site.name, Floor.plan_transform)
            .join(Site, Site.id == Floor.site_id, isouter=True)
            .order_by(Floor.name)
        )
        return [(name, site, transform is not None) for name, site, transform in rows]


def _georef_rows(state: AppState) -> dict[str, OmloxZoneGeoref]:
    with state.session_factory() as session:
        rows = {r.floor: r for r in session.scalars(select(OmloxZoneGeoref))}
        session.expunge_all()
        return rows


def _zone(floor: tuple[str, str | None, bool], row: OmloxZoneGeoref | None) -> dict[str, Any]:
    fitted = geo.fit(row.ground_control_points) if row is not None else None
    return model.zone(*floor, georef=row, fitted=fitted.georef if fitted else None)


def _zones_rows(state: AppState) -> list[Zone]:
    with state.session_factory() as session:
        rows = list(session.scalars(select(Zone).order_by(Zone.id)))
        session.expunge_all()
        return rows


def _trackable(live: OmloxLive, agent: tuple[int, str, str]) -> dict[str, Any]:
    agent_id, name, kind = agent
    external = [p.id for p in live.registry.of_agent(agent_id)]
    return model.trackable(agent_id, name, kind, external)


def _providers(live: OmloxLive, agents: list[tuple[int, str, str]]) -> list[dict[str, Any]]:
    out = [model.camera_provider(a, n, k) for a, n, k in agents]
    known = {a for a, _, _ in agents}
    out += [
        model.external_provider(p) for p in live.registry.providers.values() if p.agent_id in known
    ]
    return out


async def _find_agent(state: AppState, trackable_id: str) -> tuple[int, str, str]:
    agents = await to_thread.run_sync(_agents, state)
    for agent in agents:
        if trackable_id in (model.trackable_id(agent[0]), str(agent[0])):
            return agent
    raise OmloxError(404, f"trackable {trackable_id!r} not found")


async def _find_floor(state: AppState, zone_id: str) -> tuple[str, str | None, bool]:
    for floor in await to_thread.run_sync(_floors, state):
        if zone_id in (model.zone_id(floor[0]), floor[0]):
            return floor
    raise OmloxError(404, f"zone {zone_id!r} not found")


def _location_of_agent(state: AppState, live: OmloxLive, agent_id: int) -> dict[str, Any] | None:
    pose = state.latest.get(agent_id)
    if pose is None:
        return None
    return model.location(pose, live.registry.current_of(agent_id))


def _geo(loc: dict[str, Any], geojson: bool) -> dict[str, Any]:
    return model.geojson_location(loc) if geojson else loc


def _in_crs(live: OmloxLive, loc: dict[str, Any], crs: str | None) -> dict[str, Any]:
    """A local Location in ``crs`` (400 when WGS84 is asked of a floor without georeference)."""
    if crs != WGS84 or loc.get("crs") == WGS84:
        return loc
    out = live.to_wgs84(loc)
    if out is None:
        floor = (loc.get("properties") or {}).get("vlp_floor")
        raise OmloxError(400, f"crs {WGS84}: floor {floor!r} is not georeferenced")
    return out


def _all_in_crs(live: OmloxLive, locs: list[dict[str, Any]], crs: str | None) -> list[Any]:
    """Locations in ``crs``; in WGS84 those of floors without georeference are left out."""
    if crs != WGS84:
        return locs
    local = [loc for loc in locs if loc.get("crs") != WGS84]
    out = [loc for loc in locs if loc.get("crs") == WGS84]
    return out + [loc for loc in live.to_wgs84_many(local) if loc is not None]


class PointIn(BaseModel):
    model_config = ConfigDict(extra="allow")

    type: str = Field(pattern="^Point$")
    coordinates: list[Horizontal] = Field(min_length=2, max_length=3)


@router.get("/zones")
@router.get("/zones/summary")
async def zones(state: StateDep, _: ViewerDep) -> list[dict[str, Any]]:
    georefs = await to_thread.run_sync(_georef_rows, state)
    return [_zone(f, georefs.get(f[0])) for f in await to_thread.run_sync(_floors, state)]


@router.get("/zones/{zone_id}")
async def zone(zone_id: str, state: StateDep, _: ViewerDep) -> dict[str, Any]:
    floor = await _find_floor(state, zone_id)
    return _zone(floor, (await to_thread.run_sync(_georef_rows, state)).get(floor[0]))


class ZoneIn(BaseModel):
    """omlox ``Zone`` as written back: the georeference is VLP Hub's to keep (the rest of a
    zone is its floor, managed with ``/api/v1/floors``: given, it must match)."""

    model_config = ConfigDict(extra="allow")

    id: str | None = None
    name: str | None = None
    foreign_id: str | None = None
    type: str | None = None
    floor: Finite | None = None
    ground_control_points: list[list[Finite]] | None = Field(default=None, max_length=128)
    measurement_timestamp: datetime | None = None


def _write_georef(
    state: AppState, floor: str, gcps: list[list[float]] | None, measured: datetime | None
) -> None:
    with state.session_factory() as session:
        row = session.get(OmloxZoneGeoref, floor)
        if gcps is None:
            if row is not None:
                session.delete(row)
        elif row is None:
            session.add(
                OmloxZoneGeoref(
                    floor=floor,
                    ground_control_points=gcps,
                    measurement_timestamp=measured,
                    updated_at=datetime.now(UTC),
                )
            )
        else:
            row.ground_control_points = gcps
            row.measurement_timestamp = measured
            row.updated_at = datetime.now(UTC)
        session.commit()


@router.put("/zones/{zone_id}", status_code=204)
async def put_zone(
    zone_id: str, body: ZoneIn, state: StateDep, live: LiveDep, _: AdminDep
) -> Response:
    """Georeference a floor (``ground_control_points``: pairs of [lon, lat] WGS84 and [x, y]
    local metres; absent or null: the georeference is removed). Fields that are the floor's
    (``id``, ``name``, ``foreign_id``, ``type``, ``floor``) may be sent as GET answers them,
    not changed."""
    floor = await _find_floor(state, zone_id)
    current = model.zone(*floor)
    for key in ("id", "name", "foreign_id", "type", "floor"):
        value = getattr(body, key)
        if value is not None and value != current.get(key):
            raise OmloxError(
                400,
                f"{key}: the floor's (managed with /api/v1/floors); only the georeference "
                "(ground_control_points, measurement_timestamp) is written here",
            )
    gcps = body.ground_control_points
    fitted = None
    if gcps is not None:
        fitted = geo.fit([[float(v) for v in p] for p in gcps])
        if fitted.georef is None:
            raise OmloxError(400, fitted.reason)
    await to_thread.run_sync(_write_georef, state, floor[0], gcps, body.measurement_timestamp)
    if fitted is not None and fitted.georef is not None:
        live.georefs[floor[0]] = fitted.georef  # this replica at once; the others by the bus
    else:
        live.georefs.pop(floor[0], None)
    await state.bus.publish(GEOREF_MESSAGE, {"floor": floor[0]})
    return Response(status_code=204)


class SimpleTransformIn(BaseModel):
    model_config = ConfigDict(extra="allow")

    position: PointIn
    source: str | None = None
    crs: Crs | None = None


@router.put("/zones/{zone_id}/transform")
async def transform(
    zone_id: str,
    body: SimpleTransformIn,
    state: StateDep,
    live: LiveDep,
    _: ViewerDep,
    geojson: bool = False,
) -> dict[str, Any]:
    """A position of the zone (floor) from local metres to WGS84 (``crs`` ``local`` or
    absent), or from WGS84 to local (``crs`` ``EPSG:4326``). 400 when the floor has no
    georeference (``PUT /zones/{id}`` with ``ground_control_points``)."""
    floor = await _find_floor(state, zone_id)
    georef = live.georefs.get(floor[0])
    if georef is None:
        raise OmloxError(
            400,
            f"zone {zone_id!r} (floor {floor[0]!r}) is not georeferenced: PUT /zones/{{id}} "
            "with ground_control_points first",
        )
    coords = [float(v) for v in body.position.coordinates]
    if body.crs == WGS84:
        out = georef.to_local(np.array([coords]))[0].tolist()
        crs = "local"
    else:
        out = georef.to_wgs84(np.array([coords]))[0].tolist()
        crs = WGS84
    point = {"type": "Point", "coordinates": out}
    answer = {"position": point, "source": model.zone_id(floor[0]), "crs": crs}
    if geojson:
        return {
            "type": "Feature",
            "geometry": point,
            "properties": {k: answer[k] for k in ("source", "crs")},
        }
    return answer


@router.get("/trackables")
@router.get("/trackables/summary")
async def trackables(state: StateDep, live: LiveDep, _: ViewerDep) -> list[dict[str, Any]]:
    return [_trackable(live, a) for a in await to_thread.run_sync(_agents, state)]


@router.get("/trackables/motions")
async def trackable_motions(
    state: StateDep,
    live: LiveDep,
    _: ViewerDep,
    crs: Crs | None = None,
    zone_id: str | None = None,
) -> list[dict[str, Any]]:
    """Every trackable's motion: its latest fused Location (in WGS84: those of georeferenced
    floors); ``zone_id``: of that zone only."""
    out = []
    for agent_id in sorted(state.latest):
        m = _motion(state, live, agent_id, crs)
        if m is not None and (not zone_id or m["location"]["source"] == zone_id):
            out.append(m)
    return out


@router.get("/trackables/{trackable_id}")
async def trackable(
    trackable_id: str, state: StateDep, live: LiveDep, _: ViewerDep
) -> dict[str, Any]:
    return _trackable(live, await _find_agent(state, trackable_id))


@router.get("/trackables/{trackable_id}/providers")
async def trackable_providers(
    trackable_id: str, state: StateDep, live: LiveDep, _: ViewerDep
) -> list[dict[str, Any]]:
    agent = await _find_agent(state, trackable_id)
    return _providers(live, [agent])


@router.get("/trackables/{trackable_id}/location")
async def trackable_location(
    trackable_id: str,
    state: StateDep,
    live: LiveDep,
    _: ViewerDep,
    crs: Crs | None = None,
    geojson: bool = False,
) -> dict[str, Any]:
    agent = await _find_agent(state, trackable_id)
    loc = _location_of_agent(state, live, agent[0])
    if loc is None:
        raise OmloxError(404, f"trackable {trackable_id!r} has no location yet")
    return _geo(_in_crs(live, loc, crs), geojson)


@router.get("/trackables/{trackable_id}/locations")
async def trackable_locations(
    trackable_id: str, state: StateDep, live: LiveDep, _: ViewerDep, crs: Crs | None = None
) -> list[dict[str, Any]]:
    """The fused location, then the last location of each of its external providers."""
    agent = await _find_agent(state, trackable_id)
    out = []
    loc = _location_of_agent(state, live, agent[0])
    if loc is not None:
        out.append(loc)
    for p in live.registry.of_agent(agent[0]):
        posted = live.registry.locations.get(p.id)
        if posted is not None:
            out.append(posted)
    return _all_in_crs(live, out, crs)


def _motion(state: AppState, live: OmloxLive, agent_id: int, crs: str | None) -> Any:
    pose = state.latest.get(agent_id)
    if pose is None:
        return None
    loc: dict[str, Any] | None = model.location(pose, live.registry.current_of(agent_id))
    if crs == WGS84 and loc is not None:
        loc = live.to_wgs84(loc)
    return model.motion(pose, loc) if loc is not None else None


@router.get("/trackables/{trackable_id}/motion")
async def trackable_motion(
    trackable_id: str, state: StateDep, live: LiveDep, _: ViewerDep, crs: Crs | None = None
) -> dict[str, Any]:
    agent = await _find_agent(state, trackable_id)
    if crs == WGS84 and agent[0] in state.latest:
        _in_crs(live, model.location(state.latest[agent[0]]), crs)  # 400 when not georeferenced
    m = _motion(state, live, agent[0], crs)
    if m is None:
        raise OmloxError(404, f"trackable {trackable_id!r} has no location yet")
    return m  # type: ignore[no-any-return]


@router.get("/providers")
@router.get("/providers/summary")
async def providers(state: StateDep, live: LiveDep, _: ViewerDep) -> list[dict[str, Any]]:
    return _providers(live, await to_thread.run_sync(_agents, state))


@router.get("/providers/locations")
async def provider_locations(
    state: StateDep,
    live: LiveDep,
    _: ViewerDep,
    crs: Crs | None = None,
    zone_id: str | None = None,
    geojson: bool = False,
) -> list[dict[str, Any]]:
    """The last location of every provider: each agent's fused pose (from its camera or its
    current external provider) and the raw last location of every other external provider."""
    out = []
    current = set()
    for agent_id in list(state.latest):
        loc = _location_of_agent(state, live, agent_id)
        if loc is not None:
            out.append(loc)
            current.add(loc["provider_id"])
    out += [loc for pid, loc in live.registry.locations.items() if pid not in current]
    if zone_id:
        out = [loc for loc in out if loc.get("source") == zone_id]
    return [_geo(loc, geojson) for loc in _all_in_crs(live, out, crs)]


async def _find_provider(state: AppState, live: LiveDep, provider_id: str) -> dict[str, Any]:
    agent_id = model.camera_agent(provider_id)
    if agent_id is not None:
        for a, n, k in await to_thread.run_sync(_agents, state):
            if a == agent_id:
                return model.camera_provider(a, n, k)
    elif provider_id in live.registry.providers:
        return model.external_provider(live.registry.providers[provider_id])
    raise OmloxError(404, f"provider {provider_id!r} not found")


@router.get("/providers/{provider_id}")
async def provider(
    provider_id: str, state: StateDep, live: LiveDep, _: ViewerDep
) -> dict[str, Any]:
    return await _find_provider(state, live, provider_id)


@router.get("/providers/{provider_id}/trackables")
async def provider_trackables(
    provider_id: str, state: StateDep, live: LiveDep, _: ViewerDep
) -> list[dict[str, Any]]:
    found = await _find_provider(state, live, provider_id)
    agent = await _find_agent(state, str(found["properties"]["agent_id"]))
    return [_trackable(live, agent)]


@router.get("/providers/{provider_id}/location")
async def provider_location(
    provider_id: str,
    state: StateDep,
    live: LiveDep,
    _: ViewerDep,
    crs: Crs | None = None,
    geojson: bool = False,
) -> dict[str, Any]:
    found = await _find_provider(state, live, provider_id)
    agent_id = int(found["properties"]["agent_id"])
    if model.camera_agent(provider_id) is None:
        posted = live.registry.locations.get(provider_id)
        if posted is not None:
            return _geo(_in_crs(live, posted, crs), geojson)
    else:
        pose = state.latest.get(agent_id)
        if pose is not None:
            return _geo(_in_crs(live, model.location(pose), crs), geojson)
    raise OmloxError(404, f"provider {provider_id!r} has no location yet")


# ---------------------------------------------------------------- locations, posted


class LocationIn(BaseModel):
    """omlox ``Location`` as posted; unknown fields are kept in the provider's last location."""

    model_config = ConfigDict(extra="allow")

    position: PointIn
    source: str = Field(max_length=200)
    provider_type: ExternalType
    provider_id: str = Field(min_length=1, max_length=200)
    timestamp_generated: datetime | None = None
    crs: Crs | None = None
    accuracy: Finite | None = Field(default=None, ge=0, le=1e4)
    floor: Finite | None = Field(default=None, ge=-1e3, le=1e3)
    true_heading: Finite | None = None
    trackables: list[str] | None = Field(default=None, max_length=16)
    name: str | None = Field(default=None, max_length=100)


async def _ingest(
    state: AppState, live: OmloxLive, principal: Principal, locations: list[LocationIn]
) -> None:
    _writer(principal)
    agents, floors = await live.lookups()
    ids = set(agents.values())
    names = {ref for loc in locations for ref in (loc.trackables or ())}
    zones = {loc.source for loc in locations}
    if any(n not in agents and not (n.isdigit() and int(n) in ids) for n in names) or any(
        z not in floors and z not in floors.values() for z in zones
    ):
        agents, floors = await live.lookups(refresh=True)  # a new agent or floor, maybe
    fixes: list[ExternalFix] = []
    bindings: list[model.ExternalProvider] = []
    for loc in locations:
        ptype = loc.provider_type
        if ptype not in model.PROVIDER_TYPES:
            raise OmloxError(
                400, f"provider_type {ptype!r}: one of {', '.join(model.PROVIDER_TYPES)}"
            )
        if model.camera_agent(loc.provider_id) is not None:
            raise OmloxError(400, f"provider id {loc.provider_id!r} is reserved for VLP cameras")
        agent_id = _agent_of(loc, agents, live, principal)
        if principal.role == "agent" and principal.agent_id != agent_id:
            raise OmloxError(403, "an agent token posts locations of its own trackable only")
        bound = live.registry.providers.get(loc.provider_id)
        if principal.role == "agent" and bound is not None and bound.agent_id != agent_id:
            # An agent may not take over another trackable's provider (an admin may move it).
            raise OmloxError(403, f"provider {loc.provider_id!r} belongs to another trackable")
        floor = floors.get(loc.source) or (loc.source if loc.source in floors.values() else None)
        if floor is None and loc.floor is not None:
            name = str(int(loc.floor)) if float(loc.floor).is_integer() else str(loc.floor)
            floor = name if name in floors.values() else None
        coords = [float(v) for v in loc.position.coordinates]
        if loc.crs == WGS84:
            georef = live.georefs.get(floor) if floor is not None else None
            if georef is None:
                raise OmloxError(
                    400,
                    f"crs {WGS84}: the location's zone (source {loc.source!r}) is not a "
                    "georeferenced floor",
                )
            coords = georef.to_local(np.array([coords]))[0].tolist()
        heading = loc.true_heading
        fixes.append(
            ExternalFix(
                agent_id=agent_id,
                ts=loc.timestamp_generated or datetime.now(UTC),
                x=coords[0],
                y=coords[1],
                z=coords[2] if len(coords) > 2 else None,
                accuracy_m=loc.accuracy,
                heading_deg=None if heading is None else (90.0 - heading) % 360.0,
                floor=floor,
                method=f"omlox_{ptype}",
            )
        )
        bindings.append(model.ExternalProvider(loc.provider_id, ptype, agent_id, loc.name))
    for provider, loc, fix in zip(bindings, locations, fixes, strict=True):
        posted = loc.model_dump(mode="json", exclude_none=True)
        posted["trackables"] = [model.trackable_id(provider.agent_id)]
        if loc.crs == WGS84:  # kept in local metres, like every location the hub holds
            local = [fix.x, fix.y] + ([fix.z] if fix.z is not None else [])
            posted["position"] = {"type": "Point", "coordinates": local}
            posted["crs"] = "local"
        live.registry.locations[provider.id] = posted
    # New bindings (or an agent's provider changed) are stored before they are announced.
    changed = list({p.id: p for p in bindings if live.registry.needs_announce(p)}.values())
    if changed:
        await to_thread.run_sync(_store_bindings, state, changed)
    # A provider that is new, or not its agent's current one, is announced on the bus just
    # before its fixes (the stream's readers name each omlox_* pose's provider from it).
    run: list[ExternalFix] = []
    for fix, provider in zip(fixes, bindings, strict=True):
        if live.registry.needs_announce(provider):
            if run:
                await process_external(state, run)
                run = []
            live.registry.bind(provider)
            await state.bus.publish(PROVIDER_MESSAGE, provider_message(provider))
        run.append(fix)
    if run:
        await process_external(state, run)


def _store_bindings(state: AppState, providers: list[model.ExternalProvider]) -> None:
    with state.session_factory() as session:
        for provider in providers:
            store_binding(session, provider)
        session.commit()


def _writer(principal: Principal) -> None:
    if principal.role not in ("admin", "agent"):
        raise OmloxError(403, "an admin or agent token is required to post locations")


def _agent_of(
    loc: LocationIn, agents: dict[str, int], live: OmloxLive, principal: Principal
) -> int:
    for ref in loc.trackables or ():
        if ref in agents:
            return agents[ref]
        if ref.isdigit() and int(ref) in agents.values():
            return int(ref)
        raise OmloxError(404, f"trackable {ref!r} not found")
    known = live.registry.providers.get(loc.provider_id)
    if known is not None:
        return known.agent_id
    if principal.role == "agent" and principal.agent_id is not None:
        return principal.agent_id
    raise OmloxError(
        400,
        f"provider {loc.provider_id!r} is not assigned to a trackable: name it in 'trackables'",
    )


@locations_router.put("/providers/locations", status_code=204)
async def put_locations(
    body: Annotated[list[LocationIn], Field(max_length=MAX_LOCATIONS)],
    state: StateDep,
    live: LiveDep,
    principal: PrincipalDep,
) -> Response:
    await _ingest(state, live, principal, body)
    return Response(status_code=204)


@locations_router.put("/providers/{provider_id}/location", status_code=204)
async def put_location(
    provider_id: str,
    body: LocationIn,
    state: StateDep,
    live: LiveDep,
    principal: PrincipalDep,
) -> Response:
    _writer(principal)
    if body.provider_id != provider_id:
        raise OmloxError(400, "provider_id of the location differs from the path's")
    await _ingest(state, live, principal, [body])
    return Response(status_code=204)


# ---------------------------------------------------------------- fences

#: How a task's area answers a write (its area follows the task).
TASK_AREA = "a rendezvous task's area (managed with /api/v1/tasks)"


def _inside_now(state: AppState, shape: FenceShape) -> list[int]:
    out = []
    for agent_id, pose in list(state.latest.items()):
        if agent_id == shape.exclude:
            continue
        if pose.get("floor") != shape.floor or pose.get("status") == "offline":
            continue
        x, y = pose.get("x"), pose.get("y")
        if isinstance(x, float | int) and isinstance(y, float | int) and math.isfinite(x + y):
            if shape.contains((x, y)):
                out.append(agent_id)
    return out


def _fence_rows(state: AppState) -> list[tuple[Zone, OmloxFenceRules | None]]:
    with state.session_factory() as session:
        rules = {r.zone_id: r for r in session.scalars(select(OmloxFenceRules))}
        rows = list(session.scalars(select(Zone).order_by(Zone.id)))
        session.expunge_all()
        return [(z, rules.get(z.id)) for z in rows]


async def _all_fences(state: AppState, live: OmloxLive) -> list[FenceShape]:
    """The safety zones' fences (as stored now), then the task areas (live)."""
    rows = await to_thread.run_sync(_fence_rows, state)
    return [shape_of(z, r) for z, r in rows] + list(live.task_fences.values())


async def _find_fence(state: AppState, live: OmloxLive, fence_id: str) -> FenceShape:
    for shape in await _all_fences(state, live):
        if fence_id == shape.id or (shape.zone_id and fence_id == str(shape.zone_id)):
            return shape
    raise OmloxError(404, f"fence {fence_id!r} not found")


def _inside_by_events(live: OmloxLive, fence_id: str) -> set[int]:
    """The trackables inside a fence as its events say (an entry, no exit since)."""
    return {agent for fid, agent in list(live.watch.entered) if fid == fence_id}


def _inside(state: AppState, live: OmloxLive, shape: FenceShape, spatial: bool) -> set[int]:
    return set(_inside_now(state, shape)) if spatial else _inside_by_events(live, shape.id)


def _fence_wgs84(live: OmloxLive, body: dict[str, Any]) -> dict[str, Any] | None:
    """A fence with its region in WGS84 (``radius`` stays metres), or None when its floor has
    no georeference."""
    georef = live.georefs.get((body.get("properties") or {}).get("vlp_floor"))
    if georef is None:
        return None
    region = body["region"]
    if region["type"] == "Point":
        lonlat = georef.to_wgs84(np.array([region["coordinates"]], dtype=float))[0].tolist()
        coords: Any = lonlat
    else:
        ring = georef.to_wgs84(np.array(region["coordinates"][0], dtype=float)).tolist()
        coords = [ring]
    return body | {"region": {"type": region["type"], "coordinates": coords}, "crs": WGS84}


def _fences_in_crs(live: OmloxLive, bodies: list[dict[str, Any]], crs: str | None) -> list[Any]:
    """Fences in ``crs``; in WGS84 those of floors without georeference are left out."""
    if crs != WGS84:
        return bodies
    out = [_fence_wgs84(live, b) for b in bodies]
    return [b for b in out if b is not None]


def _fence_in_crs(live: OmloxLive, body: dict[str, Any], crs: str | None) -> dict[str, Any]:
    if crs != WGS84:
        return body
    out = _fence_wgs84(live, body)
    if out is None:
        floor = (body.get("properties") or {}).get("vlp_floor")
        raise OmloxError(400, f"crs {WGS84}: floor {floor!r} is not georeferenced")
    return out


@router.get("/fences")
@router.get("/fences/summary")
async def fences(
    state: StateDep, live: LiveDep, _: ViewerDep, crs: Crs | None = None
) -> list[dict[str, Any]]:
    """The safety zones (polygons or circles) and the areas of active rendezvous tasks (a
    ``Point`` at the task's target, moving with it, ``radius`` its arrival tolerance); with
    ``crs`` ``EPSG:4326`` their regions in WGS84 (fences of floors without a georeference left
    out)."""
    return _fences_in_crs(live, [f.body for f in await _all_fences(state, live)], crs)


@router.get("/fences/{fence_id}")
async def fence(
    fence_id: str,
    state: StateDep,
    live: LiveDep,
    _: ViewerDep,
    crs: Crs | None = None,
    geojson: bool = False,
) -> dict[str, Any]:
    """A fence; ``crs`` as ``GET /fences`` (a floor without georeference: 400); ``geojson``:
    as a GeoJSON Feature (the region its geometry, the rest its properties)."""
    body = _fence_in_crs(live, (await _find_fence(state, live, fence_id)).body, crs)
    if geojson:
        rest = {k: v for k, v in body.items() if k != "region"}
        return {"type": "Feature", "geometry": body["region"], "properties": rest}
    return body


class FenceIn(BaseModel):
    """omlox ``Fence`` as written back: its rules are VLP Hub's to keep here; the region, name
    and floor are the safety zone's (``/api/v1/zones``): given, they must match."""

    model_config = ConfigDict(extra="allow")

    id: str | None = None
    name: str | None = None
    floor: Finite | None = None
    region: dict[str, Any] | None = None
    radius: Finite | None = None
    timeout: Finite | None = Field(default=None, ge=-1, le=86_400_000)
    exit_tolerance: Finite | None = Field(default=None, ge=0, le=1000)
    tolerance_timeout: Finite | None = Field(default=None, ge=-1, le=86_400_000)
    exit_delay: Finite | None = Field(default=None, ge=0, le=86_400_000)
    extrusion: Finite | None = Field(default=None, ge=0, le=1000)
    foreign_id: str | None = Field(default=None, max_length=200)


class RegionIn(BaseModel):
    """A fence's region: a GeoJSON ``Point`` (with the fence's ``radius``) or ``Polygon``
    (one ring: holes are not kept)."""

    type: Literal["Point", "Polygon"]
    coordinates: list[Any] = Field(min_length=1, max_length=1000)


class FenceCreate(FenceIn):
    """omlox ``Fence`` as created (``POST /fences``): a safety zone of the floor its
    ``zone_id`` or ``floor`` names, with its rules; ``properties.safety_distance_m`` its
    robot-person distance (else the server's default)."""

    id: uuid.UUID | None = None  # type: ignore[assignment]
    region: RegionIn  # type: ignore[assignment]
    radius: Finite | None = Field(default=None, gt=0, le=1000)
    name: str | None = Field(default=None, min_length=1, max_length=100)
    crs: Crs | None = None
    zone_id: str | None = Field(default=None, max_length=200)
    properties: dict[str, Any] | None = None


def _same_region(given: dict[str, Any], current: dict[str, Any]) -> bool:
    try:
        a = np.array(given["coordinates"], dtype=float)
        b = np.array(current["coordinates"], dtype=float)
    except (KeyError, TypeError, ValueError):
        return False
    return (
        given.get("type") == current["type"]
        and a.shape == b.shape
        and bool(np.allclose(a, b, atol=1e-6))
    )


def _write_rules(state: AppState, zone_id: int, values: dict[str, Any]) -> None:
    with state.session_factory() as session:
        row = session.get(OmloxFenceRules, zone_id)
        if row is None:
            row = OmloxFenceRules(zone_id=zone_id)
            session.add(row)
        for name, column in RULE_FIELDS.items():
            setattr(row, column, values.get(name))
        session.commit()


async def _fences_changed(state: AppState, live: OmloxLive, what: str = FENCES_MESSAGE) -> None:
    """This replica's fences read again at once; the others (and the coordinator, for
    ``zones_changed``) by the bus."""

    def reload() -> None:
        with state.session_factory() as session:
            live.fences = load_fences(session)

    await to_thread.run_sync(reload)
    await state.bus.publish(what, {})


@router.put("/fences/{fence_id}", status_code=204)
async def put_fence(
    fence_id: str, body: FenceIn, state: StateDep, live: LiveDep, _: AdminDep
) -> Response:
    """Set a fence's omlox rules (``timeout``, ``exit_tolerance``, ``tolerance_timeout``,
    ``exit_delay``, ``extrusion``, ``foreign_id``; one absent: the definition's default). The
    hub's fence events follow them from the next position on."""
    shape = await _find_fence(state, live, fence_id)
    if shape.task_id:
        raise OmloxError(400, f"fence {fence_id!r} is {TASK_AREA}")
    current = shape.body
    keys = ["id", "name", "floor"]
    if current["region"]["type"] == "Point":  # (the definition: ignored for a polygon)
        keys.append("radius")
    for key in keys:
        value = getattr(body, key)
        if value is not None and value != current.get(key):
            raise OmloxError(400, f"{key}: the safety zone's (managed with /api/v1/zones)")
    if body.region is not None and not _same_region(body.region, current["region"]):
        raise OmloxError(400, "region: the safety zone's (managed with /api/v1/zones)")
    values = {name: getattr(body, name) for name in RULE_FIELDS}
    await to_thread.run_sync(_write_rules, state, shape.zone_id, values)
    await _fences_changed(state, live)
    return Response(status_code=204)


async def _fence_floor(live: OmloxLive, body: FenceCreate) -> str:
    _agents, floors = await live.lookups(refresh=True)
    if body.zone_id is not None:
        floor = floors.get(body.zone_id) or (
            body.zone_id if body.zone_id in floors.values() else None
        )
        if floor is None:
            raise OmloxError(400, f"zone_id {body.zone_id!r}: no such zone (floor)")
        return floor
    if body.floor is not None:
        name = str(int(body.floor)) if float(body.floor).is_integer() else str(body.floor)
        if name in floors.values():
            return name
        raise OmloxError(400, f"floor {body.floor}: no VLP floor named {name!r}")
    raise OmloxError(400, "zone_id or floor: the floor the fence is on")


def _vertices(body: FenceCreate) -> list[list[float]]:
    """The region's points, [x, y] each (a Polygon's outer ring, unclosed)."""
    try:
        if body.region.type == "Point":
            points = np.array([body.region.coordinates], dtype=float)
        else:
            rings = body.region.coordinates
            if len(rings) != 1:
                raise OmloxError(400, "region: a Polygon of one ring (holes are not kept)")
            points = np.array(rings[0], dtype=float)
    except (TypeError, ValueError) as exc:
        raise OmloxError(400, "region: coordinates are numbers, [x, y] or [x, y, z]") from exc
    if points.ndim != 2 or points.shape[1] not in (2, 3) or not np.all(np.isfinite(points)):
        raise OmloxError(400, "region: coordinates are finite [x, y] or [x, y, z]")
    if len(points) > 1 and np.allclose(points[0], points[-1]):
        points = points[:-1]
    return points[:, :2].tolist()


def _create_fence(state: AppState, data: ZoneCreate, values: dict[str, Any], fid: str) -> Zone:
    with state.session_factory() as session:
        if session.scalar(select(OmloxFenceRules.zone_id).where(OmloxFenceRules.fence_id == fid)):
            raise OmloxError(400, f"id {fid}: a fence has it")
        if any(model.fence_id(z) == fid for z in session.scalars(select(Zone.id))):
            raise OmloxError(400, f"id {fid}: a fence has it")
        if session.scalar(select(Zone.id).where(Zone.name == data.name)) is not None:
            raise OmloxError(400, f"name {data.name!r}: a fence (safety zone) has it")
        zone = Zone(**data.columns())
        session.add(zone)
        session.flush()
        rules = OmloxFenceRules(zone_id=zone.id, fence_id=fid)
        for name, column in RULE_FIELDS.items():
            setattr(rules, column, values.get(name))
        session.add(rules)
        session.commit()
        session.refresh(zone)
        session.expunge(zone)
        return zone


@router.post("/fences", status_code=201)
async def create_fence(
    body: FenceCreate, request: Request, state: StateDep, live: LiveDep, _: AdminDep
) -> JSONResponse:
    """Create a fence: a safety zone (``/api/v1/zones``) with its omlox rules. ``region``: a
    ``Polygon`` or a ``Point`` with ``radius`` (m), in the floor's metres or, with ``crs``
    ``EPSG:4326``, WGS84 on a georeferenced floor; ``id`` kept where given (a UUID)."""
    floor = await _fence_floor(live, body)
    points = _vertices(body)
    if body.crs == WGS84:
        georef = live.georefs.get(floor)
        if georef is None:
            raise OmloxError(400, f"crs {WGS84}: floor {floor!r} is not georeferenced")
        points = georef.to_local(np.array(points)).tolist()
    if body.region.type == "Point" and body.radius is None:
        raise OmloxError(400, "radius: a Point region needs its radius (m, > 0)")
    fid = str(body.id or uuid.uuid4())
    props = body.properties or {}
    distance = props.get("safety_distance_m", state.settings.safety_distance_m)
    try:
        data = ZoneCreate(
            name=body.name or f"fence {fid[:8]}",
            floor=floor,
            polygon=points if body.region.type == "Polygon" else None,
            center=points[0] if body.region.type == "Point" else None,
            radius_m=body.radius if body.region.type == "Point" else None,
            safety_distance_m=distance,
        )
        ZoneShape(data.name, data.polygon, data.safety_distance_m, radius_m=data.radius_m)  # type: ignore[arg-type]
    except (ValidationError, ValueError) as exc:
        raise OmloxError(400, f"fence: {_reason(exc)}") from exc
    values = {name: getattr(body, name) for name in RULE_FIELDS}
    zone = await to_thread.run_sync(_create_fence, state, data, values, fid)
    await _fences_changed(state, live, "zones_changed")
    out = next(f.body for f in live.zone_fences if f.zone_id == zone.id)
    return JSONResponse(out, status_code=201, headers={"Location": f"{PREFIX}/fences/{fid}"})


def _reason(exc: Exception) -> str:
    if isinstance(exc, ValidationError):
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ()))
        return f"{where}: {first['msg']}" if where else str(first["msg"])
    return str(exc)


def _delete_zones(state: AppState, zone_ids: list[int]) -> None:
    with state.session_factory() as session:
        for zone_id in zone_ids:
            row = session.get(Zone, zone_id)
            if row is not None:
                session.delete(row)
        session.commit()


@router.delete("/fences/{fence_id}", status_code=204)
async def delete_fence(fence_id: str, state: StateDep, live: LiveDep, _: AdminDep) -> Response:
    """Delete a fence: its safety zone, rules and event history (a task's area: 400)."""
    shape = await _find_fence(state, live, fence_id)
    if shape.task_id:
        raise OmloxError(400, f"fence {fence_id!r} is {TASK_AREA}")
    await to_thread.run_sync(_delete_zones, state, [shape.zone_id])
    await _fences_changed(state, live, "zones_changed")
    return Response(status_code=204)


@router.delete("/fences", status_code=204)
async def delete_fences(state: StateDep, live: LiveDep, _: AdminDep) -> Response:
    """Delete every safety zone's fence (the task areas go with their tasks)."""
    rows = await to_thread.run_sync(_fence_rows, state)
    await to_thread.run_sync(_delete_zones, state, [z.id for z, _r in rows])
    await _fences_changed(state, live, "zones_changed")
    return Response(status_code=204)


@router.get("/fences/{fence_id}/trackables")
async def fence_trackables(
    fence_id: str,
    state: StateDep,
    live: LiveDep,
    _: ViewerDep,
    spatial_query: bool = False,
) -> list[dict[str, Any]]:
    """The trackables inside the fence: as its events say (an entry and no exit yet, with the
    fence's timeouts; kept across restarts), or with ``spatial_query`` those whose latest
    fused position is inside it."""
    shape = await _find_fence(state, live, fence_id)
    ids = _inside(state, live, shape, spatial_query)
    return [_trackable(live, a) for a in await to_thread.run_sync(_agents, state) if a[0] in ids]


@router.get("/fences/{fence_id}/motions")
async def fence_motions(
    fence_id: str,
    state: StateDep,
    live: LiveDep,
    _: ViewerDep,
    crs: Crs | None = None,
    spatial_query: bool = False,
) -> list[dict[str, Any]]:
    """The motions of the trackables inside the fence (as ``/fences/{id}/trackables``)."""
    shape = await _find_fence(state, live, fence_id)
    ids = _inside(state, live, shape, spatial_query)
    out = [_motion(state, live, a, crs) for a in sorted(ids)]
    return [m for m in out if m is not None]


def _events(state: AppState, zone_id: int, since: datetime | None, limit: int) -> list[Any]:
    with state.session_factory() as session:
        query = select(OmloxFenceEvent).where(OmloxFenceEvent.zone_id == zone_id)
        if since is not None:
            query = query.where(OmloxFenceEvent.created_at > since)
        rows = list(session.scalars(query.order_by(OmloxFenceEvent.id).limit(limit)))
        session.expunge_all()
        return rows


@router.get("/fences/{fence_id}/events")
async def fence_events(
    fence_id: str,
    state: StateDep,
    live: LiveDep,
    _: ViewerDep,
    since: datetime | None = None,
    limit: Annotated[int, Field(ge=1, le=1000)] = 100,
) -> list[dict[str, Any]]:
    """VLP Hub's extension (not in the definition): the stored ``FenceEvent`` history of a
    fence, oldest first; ``since``: those stored after that time; at most ``limit``."""
    shape = await _find_fence(state, live, fence_id)
    body = shape.body
    out: list[dict[str, Any]] = []
    if shape.task_id:
        return out  # a task's area: its events are streamed, not stored
    for e in await to_thread.run_sync(_events, state, shape.zone_id, since, limit):
        tid = model.trackable_id(e.agent_id)
        event: dict[str, Any] = {
            "id": e.event_id,
            "fence_id": body["id"],
            "event_type": e.event_type,
            "trackable_id": tid,
            "trackables": [tid],
            "entry_time": model.iso(e.entry_time),
            "properties": body["properties"],
        }
        if e.exit_time is not None:
            event["exit_time"] = model.iso(e.exit_time)
        if body.get("foreign_id"):
            event["foreign_id"] = body["foreign_id"]
        out.append(event)
    return out


@router.get("/trackables/{trackable_id}/fences")
async def trackable_fences(
    trackable_id: str,
    state: StateDep,
    live: LiveDep,
    _: ViewerDep,
    spatial_query: bool = False,
    crs: Crs | None = None,
) -> list[dict[str, Any]]:
    """The fences the trackable is inside (as ``/fences/{id}/trackables`` says it)."""
    agent = await _find_agent(state, trackable_id)
    bodies = [
        shape.body
        for shape in await _all_fences(state, live)
        if agent[0] in _inside(state, live, shape, spatial_query)
    ]
    return _fences_in_crs(live, bodies, crs)
