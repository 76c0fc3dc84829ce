"""Two replicas (one Redis bus, one database) bridged to one real Mosquitto: each pose reaches
the broker once (the replica holding the bus's ``mqtt-bridge`` lease publishes, the other
stands by), and an observation sent over MQTT is solved and answered once (a shared
subscription)."""

from __future__ import annotations

import os
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import orjson
import paho.mqtt.client as mqtt
import pytest
from paho.mqtt.enums import CallbackAPIVersion

from app.core.config import Settings
from app.positioning.geometry import Pose
from tests.api.test_observations import sightings
from tests.conftest import ADMIN_HEADERS, create_agent, create_lamps, grid_lamps, make_client
from tests.omlox.test_mqtt import MOSQUITTO, Broker, Listener, wait
from tests.omlox.test_rest import uwb_location

pytestmark = pytest.mark.skipif(not Path(MOSQUITTO).exists(), reason="mosquitto not installed")


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[Broker]:
    b = Broker(tmp_path)
    b.start()
    try:
        yield b
    finally:
        b.stop()


@pytest.fixture
def redis_url() -> str:
    url = os.environ.get("VLP_TEST_REDIS_URL")
    if not url:
        pytest.skip("VLP_TEST_REDIS_URL not set (e.g. redis://127.0.0.1:6379/0)")
    return url


def _replicas_settings(settings: Settings, broker: Broker, redis_url: str) -> Settings:
    """Two replicas' settings: one broker, one Redis bus (a prefix of their own)."""
    return settings.model_copy(
        update={
            "mqtt_url": f"mqtt://127.0.0.1:{broker.port}",
            "redis_url": redis_url,
            "redis_prefix": f"vlptest:{uuid.uuid4().hex[:8]}",
        }
    )


def test_one_replica_publishes_observations_answered_once(
    settings: Settings, broker: Broker, redis_url: str, tmp_path: Path
) -> None:
    listener = Listener(broker.port)
    shared = _replicas_settings(settings, broker, redis_url)
    try:
        with make_client(shared) as a, make_client(shared) as b:
            bridges = [c.app.state.mqtt for c in (a, b)]  # type: ignore[attr-defined]
            wait(lambda: all(br.stats["connects"] for br in bridges))
            assert sorted(br.leading for br in bridges) == [False, True]
            create_lamps(a, grid_lamps())
            robot, headers = create_agent(a, height_m=0.2)
            t0 = time.time() - 2.0
            body = [uwb_location(robot, 0.5 + 0.01 * i, 1.0, t0 + 0.05 * i) for i in range(10)]
            r = a.put("/omlox/v2/providers/locations", json=body, headers=ADMIN_HEADERS)
            assert r.status_code == 204, r.text
            topic = f"vlp/0/{robot}/pose"
            wait(lambda: len(listener.on(lambda t: t == topic)) >= 10)
            token = headers["Authorization"][7:]
            obs = {"ts": time.time(), "lamps": sightings(Pose.from_ypr(1.0, 1.0, 0.2), noise=0.3)}
            pub = mqtt.Client(CallbackAPIVersion.VERSION2, client_id="replica-agent")
            pub.connect("127.0.0.1", broker.port)
            pub.loop_start()
            pub.publish(
                f"vlp/agents/{robot}/observations",
                orjson.dumps({"token": token, "observation": obs, "id": 1}),
                qos=1,
            )
            wait(lambda: listener.on(lambda t: t == f"vlp/agents/{robot}/answers"))
            time.sleep(1.0)  # a second answer would have come by now
            pub.loop_stop()
            pub.disconnect()
            assert len(listener.on(lambda t: t == topic)) == 11  # 10 fixes, the observation
            assert sum(br.stats["received"] for br in bridges) == 1
            assert len(listener.on(lambda t: t == f"vlp/agents/{robot}/answers")) == 1
            assert sum(br.stats["standby_skipped"] for br in bridges) >= 10
    finally:
        listener.close()


def test_a_standby_taking_over_publishes_what_the_leader_did_not(
    settings: Settings, broker: Broker, redis_url: str
) -> None:
    """The publishing replica's bridge dies (no lease renewal, nothing published): the other
    takes the lease and publishes first the event raised in between, once, and the agents'
    latest poses."""
    listener = Listener(broker.port)
    shared = _replicas_settings(settings, broker, redis_url)
    try:
        with make_client(shared) as a, make_client(shared) as b:
            clients = {id(c.app.state.mqtt): c for c in (a, b)}  # type: ignore[attr-defined]
            bridges = [c.app.state.mqtt for c in (a, b)]  # type: ignore[attr-defined]
            wait(lambda: all(br.stats["connects"] for br in bridges))
            leader = next(br for br in bridges if br.leading)
            standby = next(br for br in bridges if not br.leading)
            create_lamps(a, grid_lamps())
            robot, _ = create_agent(a, "robot-1", "robot", height_m=0.2)
            person, _ = create_agent(a, "alice", "phone")
            t0 = time.time() - 5.0
            far = [
                uwb_location(robot, 1.0, 1.0, t0),
                uwb_location(person, 6.0, 1.0, t0, provider_id="ble-9"),
            ]
            assert (
                a.put("/omlox/v2/providers/locations", json=far, headers=ADMIN_HEADERS).status_code
                == 204
            )
            wait(lambda: listener.on(lambda t: t == f"vlp/0/{person}/pose"))
            time.sleep(1.5)  # the leader has recorded the seq it published since

            async def crash() -> None:
                for task in leader._tasks:  # the lease is not given up: it runs out
                    task.cancel()

            clients[id(leader)].portal.call(crash)  # type: ignore[union-attr]
            near = [
                uwb_location(robot, 5.7, 1.0, t0 + 1.0),
                uwb_location(person, 6.0, 1.0, t0 + 1.0, provider_id="ble-9"),
            ]
            r = clients[id(standby)].put(
                "/omlox/v2/providers/locations", json=near, headers=ADMIN_HEADERS
            )
            assert r.status_code == 204, r.text
            events = wait(lambda: listener.on(lambda t: t == "vlp/events/proximity"), 20.0)
            assert standby.leading and standby.stats["replayed"] >= 1
            time.sleep(1.0)  # a second copy would have come by now
            events = listener.on(lambda t: t == "vlp/events/proximity")
            assert len(events) == 1, events
            poses = listener.on(lambda t: t == f"vlp/0/{robot}/pose")
            assert poses[-1]["x"] > 3.0  # the robot's latest pose, published on the takeover
    finally:
        listener.close()
