"""The MQTT bridge (``VLP_MQTT_URL``; off without it): the live hub's messages published to a
broker, and agents' observations taken from it into the pipeline.

Out (``P`` = ``VLP_MQTT_PREFIX``, default ``vlp``):

- ``P/{floor}/{agent_id}/pose``: every fused pose (the stream's ``pose`` data), QoS 0,
  retained (a new subscriber gets each agent's last pose at once); floor ``_`` when unknown;
- ``P/agents/{agent_id}/status``: track status changes, QoS 1, retained;
- ``P/events/{kind}``: cooperative events (proximity, tasks), QoS 1;
- ``P/tasks/{task_id}``: rendezvous task progress, QoS 1;
- ``P/agents/{agent_id}/answers``: the answer to each observation that came in over MQTT, QoS 1.

Replicas: each reads the whole live stream, so one publishes (it holds the bus's
``mqtt-bridge`` lease, renewed every second, and records beside it the last ``seq`` it
published); another takes over within ``LEASE_TTL_S`` if it goes. A standing-by replica holds
the last ``REPLAY_WINDOW_S`` of QoS 1 messages (and each agent's latest pose) it would have
published; taking over, it publishes those after the recorded ``seq`` first, in order: nothing
is lost in the handover, and what is sent twice (at most the second before the recorded
``seq``) carries the same ``seq`` and event ``id`` (MQTT QoS 1 is at-least-once anyway).
Observations come in through a shared subscription (``$share/P-hub/...``: each to one
replica).

In: ``P/agents/{agent_id}/observations``, QoS 1: ``{"token": "<the agent's token>",
"observation": {...}}`` (the body of ``POST /api/v1/agents/{id}/observations``). The token
must be that agent's; others are refused (counted, answered with an error when the token is
the agent's but the observation is invalid).

Broker: ``mqtt://[user[:password]@]host[:port]`` (1883), or with TLS
``mqtts://[user[:password]@]host[:port][?ca=/ca.pem&cert=/client.pem&key=/client.key]`` (8883;
the system's CAs without ``ca``; ``cert``/``key``: a client certificate). The user name and
password (percent-encoded in the URL) are the broker's authentication; a broker that refuses
them is retried with the same back-off and counted (``stats["auth_failures"]``).

The paho client runs in the server's event loop (its socket watched by the loop, no thread of
its own: a publish is a write on the loop, not a wake-up of another thread fighting for the
GIL); the bridge reconnects it (0.1 s to 2 s back-off, the TCP/TLS connect in a worker thread).
QoS 1 messages published while the broker is away are held (at most
``VLP_MQTT_QUEUE_SIZE``, beyond which they are dropped and counted) and sent, in order, once it
is back. Poses (QoS 0) are not held: the next pose
supersedes them.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import ssl
import time
import uuid
from collections import deque
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qs, unquote, urlsplit

import orjson
import paho.mqtt.client as mqtt
from paho.mqtt.enums import CallbackAPIVersion
from pydantic import ValidationError

from app.core.config import Settings
from app.omlox.live import HubReader
from app.schemas.observation import ObservationIn
from app.services.errors import ServiceError
from app.state import AppState

log = logging.getLogger(__name__)

#: The bus lease of the replica that publishes, and how long it holds without renewal (s).
LEASE = "mqtt-bridge"
LEASE_TTL_S = 3.0
#: The bus mark of the last ``seq`` the lease holder published, and how long it is kept (s).
MARK = "mqtt-bridge-seq"
MARK_TTL_S = 3600.0
#: What a standby keeps to publish if it takes over: the last seconds of the stream, at most
#: ``REPLAY_MAX`` QoS 1 messages (beyond: the oldest dropped, counted).
REPLAY_WINDOW_S = 3 * LEASE_TTL_S
REPLAY_MAX = 20_000


@dataclass(frozen=True)
class Broker:
    """Where the broker is and how to authenticate to it (``VLP_MQTT_URL``)."""

    host: str
    port: int
    username: str | None = None
    password: str | None = None
    tls: bool = False
    ca_file: str | None = None
    cert_file: str | None = None
    key_file: str | None = None

    def tls_context(self) -> ssl.SSLContext | None:
        if not self.tls:
            return None
        context = ssl.create_default_context(cafile=self.ca_file)  # verifies the host name
        if self.cert_file:
            context.load_cert_chain(self.cert_file, self.key_file)
        return context


def broker_of(url: str) -> Broker:
    """The broker of ``VLP_MQTT_URL`` (see the module); ValueError with what is wrong."""
    parts = urlsplit(url)
    usage = "VLP_MQTT_URL: mqtt[s]://[user:password@]host[:port][?ca=...&cert=...&key=...]"
    if parts.scheme not in ("mqtt", "tcp", "mqtts", "ssl") or not parts.hostname:
        raise ValueError(usage)
    tls = parts.scheme in ("mqtts", "ssl")
    query = {k: v[-1] for k, v in parse_qs(parts.query).items()}
    unknown = set(query) - {"ca", "cert", "key"}
    if unknown or (query and not tls):
        raise ValueError(f"{usage} (ca, cert and key with mqtts:// only)")
    if "key" in query and "cert" not in query:
        raise ValueError("VLP_MQTT_URL: key without cert")
    try:
        port = parts.port or (8883 if tls else 1883)
    except ValueError as exc:
        raise ValueError(usage) from exc
    return Broker(
        host=parts.hostname,
        port=port,
        username=unquote(parts.username) if parts.username else None,
        password=unquote(parts.password) if parts.password is not None else None,
        tls=tls,
        ca_file=query.get("ca"),
        cert_file=query.get("cert"),
        key_file=query.get("key"),
    )


class MqttBridge:
    def __init__(self, state: AppState, settings: Settings, client_id: str | None = None) -> None:
        assert settings.mqtt_url
        self.state = state
        self.prefix = settings.mqtt_prefix
        self.broker = broker_of(settings.mqtt_url)
        self.host, self.port = self.broker.host, self.broker.port
        self.client = mqtt.Client(
            CallbackAPIVersion.VERSION2,
            client_id=client_id or f"vlp-hub-{uuid.uuid4().hex[:12]}",
            clean_session=False,
        )
        if self.broker.username:
            self.client.username_pw_set(self.broker.username, self.broker.password)
        context = self.broker.tls_context()
        if context is not None:
            self.client.tls_set_context(context)
        self.client.max_queued_messages_set(settings.mqtt_queue_size)
        self.client.on_socket_open = self._on_socket_open
        self.client.on_socket_close = self._on_socket_close
        self.client.on_socket_register_write = self._on_socket_register_write
        self.client.on_socket_unregister_write = self._on_socket_unregister_write
        self.client.on_connect = self._on_connect
        self.client.on_disconnect = self._on_disconnect
        self.client.on_message = self._on_message
        self.connected = asyncio.Event()
        self.stats = {
            "published": 0,
            "dropped": 0,
            "poses_skipped": 0,
            "connects": 0,
            "disconnects": 0,
            "received": 0,
            "refused": 0,
            "auth_failures": 0,
            "standby_skipped": 0,
            "replayed": 0,
            "replay_dropped": 0,
        }
        #: Whether this replica publishes (one replica does, cluster-wide: the bus's lease).
        self.leading = False
        #: The last seq published (the leader), or held for a takeover (a standby): QoS 1
        #: messages as (monotonic time, seq, topic, payload, qos, retain), and poses by topic.
        self.last_seq = 0
        self._held: deque[tuple[float, int, str, bytes, int, bool]] = deque()
        self._held_poses: dict[str, tuple[float, int, bytes]] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._reader: HubReader | None = None
        self._inbound: set[asyncio.Task[None]] = set()
        #: the socket paho has open (None: none, connect again)
        self._sock: Any = None
        self._closed = asyncio.Event()

    # ------------------------------------------------------------------ lifecycle

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._reader = HubReader(self.state.hub)
        self.client.connect_async(self.host, self.port, keepalive=30)
        self.leading = await self.state.bus.try_lead(LEASE, LEASE_TTL_S)
        self._tasks = [
            asyncio.create_task(self._run(), name="mqtt-bridge"),
            asyncio.create_task(self._connection(), name="mqtt-connection"),
            asyncio.create_task(self._lead(), name="mqtt-lease"),
        ]

    async def stop(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        if self._reader is not None:
            self._reader.close()
        for task in list(self._inbound):
            task.cancel()
        if self._sock is not None:
            self.client.disconnect()  # queues DISCONNECT; the loop writes it
            for _ in range(20):
                if self._sock is None:
                    break
                self.client.loop_write()
                await asyncio.sleep(0.01)
        self._forget_socket()

    async def _connection(self) -> None:
        """Connect, and connect again whenever the socket closes (back-off 0.1 s to 2 s);
        paho's housekeeping (keep-alive pings, retries) every half second meanwhile."""
        delay = 0.1
        while True:
            if self._sock is None:
                self._closed.clear()
                try:
                    await asyncio.to_thread(self.client.reconnect)
                except (OSError, ssl.SSLError, ValueError) as exc:
                    log.warning("mqtt connect to %s:%d failed: %s", self.host, self.port, exc)
                    self._forget_socket()
                    await asyncio.sleep(delay)
                    delay = min(2.0, delay * 2)
                    continue
            with contextlib.suppress(TimeoutError):  # (not wait_for: see HubReader.get)
                async with asyncio.timeout(0.5):
                    await self._closed.wait()
            if self._sock is not None:
                self.client.loop_misc()
                if self.connected.is_set():
                    delay = 0.1
            else:
                await asyncio.sleep(delay)  # closed (refused, or the broker went): back off
                delay = min(2.0, delay * 2)

    # ------------------------------------------------------------------ the socket, on the loop

    def _call(self, fn: Any, *args: Any) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(fn, *args)

    def _on_socket_open(self, client: mqtt.Client, _u: Any, sock: Any) -> None:
        # Each publish is its own small write: with Nagle on, one waits for the broker's
        # delayed ACK of the one before (tens of ms at p99).
        with contextlib.suppress(OSError, AttributeError):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

        def watch() -> None:
            assert self._loop is not None
            self._sock = sock
            self._loop.add_reader(sock, self._readable)

        self._call(watch)

    def _readable(self) -> None:
        self.client.loop_read()

    def _writable(self) -> None:
        self.client.loop_write()

    def _on_socket_close(self, client: mqtt.Client, _u: Any, sock: Any) -> None:
        def unwatch() -> None:
            self._forget_socket(sock)
            self._closed.set()

        self._call(unwatch)

    def _on_socket_register_write(self, client: mqtt.Client, _u: Any, sock: Any) -> None:
        def watch() -> None:
            assert self._loop is not None
            with contextlib.suppress(ValueError, OSError):  # already closed
                self._loop.add_writer(sock, self._writable)

        self._call(watch)

    def _on_socket_unregister_write(self, client: mqtt.Client, _u: Any, sock: Any) -> None:
        def unwatch() -> None:
            assert self._loop is not None
            with contextlib.suppress(ValueError, OSError):
                self._loop.remove_writer(sock)

        self._call(unwatch)

    def _forget_socket(self, sock: Any = None) -> None:
        sock = sock if sock is not None else self._sock
        loop = self._loop
        if sock is not None and loop is not None and not loop.is_closed():
            with contextlib.suppress(ValueError, OSError):
                loop.remove_reader(sock)
            with contextlib.suppress(ValueError, OSError):
                loop.remove_writer(sock)
        if sock is self._sock or sock is None:
            self._sock = None

    # ------------------------------------------------------------------ out

    async def _lead(self) -> None:
        """Hold (or wait for) the bridge's lease: with several replicas one publishes."""
        while True:
            await asyncio.sleep(LEASE_TTL_S / 3)
            leading = await self.state.bus.try_lead(LEASE, LEASE_TTL_S)
            if leading and self.leading:
                await self.state.bus.put_mark(MARK, self.last_seq, MARK_TTL_S)
            elif leading:
                await self.take_over()
            elif self.leading:
                log.info("mqtt bridge standing by")
                self.leading = False

    async def take_over(self) -> None:
        """Become the publisher: first what the last one did not publish (held here, after
        its recorded seq), in stream order."""
        mark = await self.state.bus.get_mark(MARK) or 0
        if mark > self.state.hub.seq:
            mark = 0  # the bus's numbering started again (Redis restarted): all that is held
        self._forget_old(time.monotonic())
        items = [(seq, t, p, q, r) for _, seq, t, p, q, r in self._held if seq > mark]
        items += [(seq, t, p, 0, True) for t, (_, seq, p) in self._held_poses.items() if seq > mark]
        items.sort(key=lambda item: item[0])
        for _, topic, payload, qos, retain in items:
            self._publish(topic, payload, qos, retain)
        self.stats["replayed"] += len(items)
        self._held.clear()
        self._held_poses.clear()
        log.info("mqtt bridge publishing (%d held messages after seq %d sent)", len(items), mark)
        self.leading = True

    async def _run(self) -> None:
        assert self._reader is not None
        while True:
            messages = await self._reader.get()
            if not self.leading:
                self.stats["standby_skipped"] += len(messages)
                self._hold(messages)
                continue
            for message in messages:
                for topic, payload, qos, retain in self.outgoing(message):
                    self._publish(topic, payload, qos, retain)
                seq = message.get("seq")
                if isinstance(seq, int):
                    self.last_seq = seq

    def _hold(self, messages: list[dict[str, Any]]) -> None:
        """A standby keeps what it would have published, for a takeover."""
        now = time.monotonic()
        for message in messages:
            seq = message.get("seq")
            if not isinstance(seq, int):
                continue
            for topic, payload, qos, retain in self.outgoing(message):
                if qos == 0:
                    self._held_poses[topic] = (now, seq, payload)
                else:
                    if len(self._held) >= REPLAY_MAX:
                        self._held.popleft()
                        self.stats["replay_dropped"] += 1
                    self._held.append((now, seq, topic, payload, qos, retain))
        self._forget_old(now)

    def _forget_old(self, now: float) -> None:
        while self._held and now - self._held[0][0] > REPLAY_WINDOW_S:
            self._held.popleft()
        if len(self._held_poses) > REPLAY_MAX:
            old = [t for t, (at, _, _) in self._held_poses.items() if now - at > REPLAY_WINDOW_S]
            for topic in old:
                del self._held_poses[topic]

    def outgoing(self, message: dict[str, Any]) -> list[tuple[str, bytes, int, bool]]:
        """What one live message becomes on the broker: (topic, payload, qos, retain)."""
        kind = message.get("type")
        data = message.get("data")
        p = self.prefix
        if not isinstance(data, dict):
            return []
        body = orjson.dumps(data | {"seq": message.get("seq")})
        if kind == "pose":
            floor = _segment(data.get("floor"))
            return [(f"{p}/{floor}/{data['agent_id']}/pose", body, 0, True)]
        if kind == "status":
            return [(f"{p}/agents/{data['agent_id']}/status", body, 1, True)]
        if kind == "event":
            return [(f"{p}/events/{_segment(data.get('kind'))}", body, 1, False)]
        if kind == "task":
            return [(f"{p}/tasks/{data['task_id']}", body, 1, False)]
        return []

    def _publish(self, topic: str, payload: bytes, qos: int, retain: bool) -> None:
        info = self.client.publish(topic, payload, qos=qos, retain=retain)
        if info.rc == mqtt.MQTT_ERR_SUCCESS:
            self.stats["published"] += 1
        elif info.rc == mqtt.MQTT_ERR_NO_CONN:
            if qos == 0:
                self.stats["poses_skipped"] += 1  # not held: the next pose supersedes it
            else:
                self.stats["published"] += 1  # held by the client, sent on reconnect
        else:  # MQTT_ERR_QUEUE_SIZE: the hold is full
            self.stats["dropped"] += 1

    # ------------------------------------------------------------------ callbacks (the loop)

    def _on_connect(self, client: mqtt.Client, _u: Any, _f: Any, rc: Any, _p: Any = None) -> None:
        if getattr(rc, "is_failure", False):
            # bad user name or password (MQTT 3.1.1 codes 4, 5), or another refusal
            if getattr(rc, "value", None) in (4, 5, 134, 135):
                self.stats["auth_failures"] += 1
            log.warning("mqtt connect to %s:%d refused: %s", self.host, self.port, rc)
            return
        self.stats["connects"] += 1
        # A shared subscription: with several replicas, each observation reaches one of them.
        client.subscribe(f"$share/{self.prefix}-hub/{self.prefix}/agents/+/observations", qos=1)
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self.connected.set)

    def _on_disconnect(self, _c: Any, _u: Any, _f: Any, rc: Any, _p: Any = None) -> None:
        self.stats["disconnects"] += 1
        if self._loop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self.connected.clear)

    def _on_message(self, _c: Any, _u: Any, msg: mqtt.MQTTMessage) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        loop.call_soon_threadsafe(self._spawn, msg.topic, bytes(msg.payload))

    # ------------------------------------------------------------------ in

    def _spawn(self, topic: str, payload: bytes) -> None:
        task = asyncio.create_task(self.observation(topic, payload))
        self._inbound.add(task)
        task.add_done_callback(self._inbound.discard)

    async def observation(self, topic: str, payload: bytes) -> None:
        """One observation from ``P/agents/{id}/observations`` into the pipeline; the answer to
        ``P/agents/{id}/answers``."""
        self.stats["received"] += 1
        parts = topic.split("/")
        if len(parts) != 4 or not parts[2].isdigit():
            self.stats["refused"] += 1
            return
        agent_id = int(parts[2])
        try:
            body = orjson.loads(payload)
            token = body["token"]
            raw = body["observation"]
        except (orjson.JSONDecodeError, KeyError, TypeError):
            self.stats["refused"] += 1
            return
        principal = (await self.state.resolve_tokens([str(token)])).get(str(token))
        if principal is None or principal.role != "agent" or principal.agent_id != agent_id:
            self.stats["refused"] += 1  # no answer: the sender is not this agent
            return
        answer: dict[str, Any]
        try:
            obs = ObservationIn.model_validate(raw)
        except ValidationError as exc:
            answer = {"ok": False, "status": 422, "detail": str(exc)[:1000]}
        else:
            outcome = await self.state.observations.submit((agent_id, obs))
            if isinstance(outcome, ServiceError):
                answer = {"ok": False, "status": outcome.status_code, "detail": outcome.detail()}
            else:
                answer = {"ok": True, "answer": outcome.model_dump(mode="json")}
        if "id" in body:
            answer["id"] = body["id"]
        self._publish(f"{self.prefix}/agents/{agent_id}/answers", orjson.dumps(answer), 1, False)


def _segment(value: Any) -> str:
    """A topic level from a value (no wildcards or separators)."""
    text = "_" if value is None else str(value)
    for bad in "/+#":
        text = text.replace(bad, "_")
    return text or "_"
