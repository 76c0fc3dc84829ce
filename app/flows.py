"""The positioning pipeline of one observation: match lamps -> solve -> publish -> store.

Web code calls this; this module calls the pure algorithms in ``app.positioning``.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from typing import Any

import numpy as np
from anyio import to_thread

from app.core.metrics import BUS_PUBLISH_FAILURES, OBSERVATIONS, SOLVE_SECONDS
from app.positioning.solvers import PoseSolution, solve_pose, validate_pose
from app.schemas.agent import PoseOut
from app.schemas.observation import ObservationIn, ObservationOut, Validation
from app.services.errors import Invalid, NotFound
from app.state import AgentInfo, AppState, LampInfo, pose_message


def _match_lamps(
    obs: ObservationIn, lamps: dict[str, LampInfo]
) -> tuple[list[LampInfo], np.ndarray, list[str]]:
    """Registry lamps seen (on the floor most of them are on), their pixels (N, 2), unknown UIDs."""
    seen: set[str] = set()
    known: list[tuple[LampInfo, tuple[float, float]]] = []
    unknown: list[str] = []
    for s in obs.lamps:
        if s.uid in seen:
            raise Invalid(
                f"lamp {s.uid!r} appears more than once in one observation", reason="invalid_input"
            )
        seen.add(s.uid)
        lamp = lamps.get(s.uid)
        if lamp is None:
            unknown.append(s.uid)
        else:
            known.append((lamp, (s.u, s.v)))
    if known:
        floor = Counter(lp.floor for lp, _ in known).most_common(1)[0][0]
        known = [(lp, uv) for lp, uv in known if lp.floor == floor]
    pixels = np.array([uv for _, uv in known], dtype=np.float64).reshape(-1, 2)
    return [lp for lp, _ in known], pixels, unknown


def _camera_height(obs: ObservationIn, agent: AgentInfo, default_phone_m: float) -> float | None:
    if obs.pose is not None and obs.pose.z is not None:
        return obs.pose.z
    if agent.height_m is not None:
        return agent.height_m
    return default_phone_m if agent.kind == "phone" else None


def _solve(
    state: AppState, agent: AgentInfo, obs: ObservationIn
) -> tuple[PoseSolution, list[LampInfo], list[str]]:
    used, pixels, unknown = _match_lamps(obs, state.registry.lamps())
    world = np.array([lp.position for lp in used], dtype=np.float64).reshape(-1, 3)
    solution = solve_pose(
        world,
        pixels,
        agent.camera,
        gravity_cam=np.array(obs.gravity_cam) if obs.gravity_cam is not None else None,
        heading_deg=obs.heading_deg,
        camera_height_m=_camera_height(obs, agent, state.settings.phone_height_m),
        pixel_sigma=state.settings.pixel_sigma,
    )
    return solution, used, unknown


def _pose_out(solution: PoseSolution) -> PoseOut:
    assert solution.position is not None
    yaw, pitch, roll = solution.ypr()
    x, y, z = (float(c) for c in solution.position)
    return PoseOut(x=x, y=y, z=z, yaw_deg=yaw, pitch_deg=pitch, roll_deg=roll)


def _validation(solution: PoseSolution, obs: ObservationIn) -> Validation | None:
    if obs.pose is None:
        return None
    assert solution.position is not None
    claimed = np.array(
        [obs.pose.x, obs.pose.y, obs.pose.z if obs.pose.z is not None else solution.position[2]]
    )
    v = validate_pose(solution, claimed, obs.pose.yaw_deg)
    return Validation(consistent=v.consistent, error_m=v.error_m, reason=v.reason)


def _finite_or(value: float, default: float) -> float:
    return value if math.isfinite(value) else default


async def process_observation(state: AppState, agent_id: int, obs: ObservationIn) -> ObservationOut:
    # Cache hits stay on the event loop; only database reloads go to a worker thread.
    agent = state.registry.cached_agent(agent_id)
    if agent is None:
        agent = await to_thread.run_sync(state.registry.agent, agent_id)
    if agent is None:
        raise NotFound(f"agent {agent_id} not found")
    if not state.registry.lamps_loaded():
        await to_thread.run_sync(state.registry.lamps)
    # A pose solve takes well under a millisecond; a thread hop would cost more.
    t0 = time.perf_counter()
    solution, used, unknown = _solve(state, agent, obs)
    SOLVE_SECONDS.labels(solution.method or "none").observe(time.perf_counter() - t0)
    if not solution.ok:
        state.stats["rejected"] += 1
        OBSERVATIONS.labels("rejected", solution.reason.value if solution.reason else "").inc()
        raise Invalid(
            solution.message,
            reason=solution.reason.value if solution.reason else None,
            unknown_uids=unknown,
            lamps_matched=len(used),
        )
    pose = _pose_out(solution)
    accuracy = _finite_or(solution.accuracy_m, 0.0)
    residual = _finite_or(solution.residual_px, 0.0)
    floor = used[0].floor if used else agent.floor
    ts = obs.ts.timestamp()
    message = pose_message(
        agent.id, agent.name, agent.kind, floor, pose.model_dump(), accuracy, solution.method, ts
    )
    seq = await state.bus.publish("pose", message, ts=ts)
    if seq is None:
        BUS_PUBLISH_FAILURES.inc()
    state.history.add(_history_record(agent.id, obs, floor, pose, accuracy, solution, residual))
    state.stats["accepted"] += 1
    OBSERVATIONS.labels("accepted", "").inc()
    return ObservationOut(
        pose=pose,
        accuracy_m=accuracy,
        method=solution.method,
        lamps_used=solution.lamps_used,
        residual_px=residual,
        unknown_uids=unknown,
        seq=seq,
        validation=_validation(solution, obs),
    )


def _history_record(
    agent_id: int,
    obs: ObservationIn,
    floor: str | None,
    pose: PoseOut,
    accuracy: float,
    solution: PoseSolution,
    residual: float,
) -> dict[str, Any]:
    return {
        "agent_id": agent_id,
        "ts": obs.ts,
        "floor": floor,
        **pose.model_dump(),
        "accuracy_m": accuracy,
        "method": solution.method,
        "lamps_used": solution.lamps_used,
        "residual_px": residual,
    }
