// Live dashboard: floor map, lamps, agents and the positions stream.

import { AgentLayer } from "./agent-layer.js";
import { AgentList } from "./agent-list.js";
import { apiFetch, loadToken, positionsSocketUrl, saveToken, TOKEN_KEYS } from "./api.js";
import { $, announce, timestampMs } from "./dom.js";
import { createFloorMap, fitFloor, LampLayer, toLatLng } from "./map.js";
import { PositionStream } from "./stream.js";

const NARROW_SCREEN = window.matchMedia("(max-width: 760px)");
const LAMPS_REFETCH_DEBOUNCE_MS = 300;
const TOAST_MS = 6000;

const state = {
  config: null,
  token: "",
  floors: [], // [{name, lamp_count, bounds}]
  floor: null,
  agents: new Map(), // id -> agent record (see applyPose)
  dirty: new Set(),
  frameRequested: false,
  selectedId: null,
  messages: 0,
  rateSince: performance.now(),
  resyncs: 0,
  lampsTimer: 0,
  toastTimer: 0,
  lampsRequest: 0,
};

const ui = {};
let map;
let lampLayer;
let agentLayer;
let agentList;
let stream;

// ---------------------------------------------------------------- start-up

function main() {
  collectElements();
  map = createFloorMap(ui.map);
  lampLayer = new LampLayer(map);
  agentLayer = new AgentLayer(map, selectAgent);
  agentList = new AgentList(ui.agentList, ui.agentEmpty, selectAgent);
  stream = new PositionStream({
    url: () => positionsSocketUrl(state.token),
    onMessage: handleMessage,
    onState: showConnection,
    onGap: () => {
      state.resyncs += 1;
    },
  });
  bindUi();
  setPanelOpen(!NARROW_SCREEN.matches);
  setInterval(tick, 1000);
  boot();
}

function collectElements() {
  Object.assign(ui, {
    map: $("#map"),
    floorSelect: $("#floor-select"),
    fitButton: $("#fit-button"),
    conn: $("#conn"),
    connText: $("#conn-text"),
    rate: $("#msg-rate"),
    tokenButton: $("#token-button"),
    panelToggle: $("#panel-toggle"),
    panel: $("#side-panel"),
    agentCount: $("#agent-count"),
    agentList: $("#agent-list"),
    agentEmpty: $("#agent-empty"),
    live: $("#live"),
    tokenDialog: $("#token-dialog"),
    tokenForm: $("#token-form"),
    tokenInput: $("#token-input"),
    tokenError: $("#token-error"),
    tokenClear: $("#token-clear"),
  });
}

function bindUi() {
  ui.floorSelect.addEventListener("change", () => selectFloor(ui.floorSelect.value, { fit: true }));
  ui.fitButton.addEventListener("click", fitSelectedFloor);
  ui.panelToggle.addEventListener("click", () => setPanelOpen(!document.body.classList.contains("panel-open")));
  ui.tokenButton.addEventListener("click", () => askForToken(""));
  ui.tokenForm.addEventListener("submit", submitToken);
  ui.tokenClear.addEventListener("click", clearToken);
  window.addEventListener("hashchange", () => {
    const floor = floorFromHash();
    if (floor != null && floor !== state.floor) selectFloor(floor, { fit: true });
  });
}

async function boot() {
  showConnection("connecting");
  try {
    state.config = await apiFetch("config");
  } catch (error) {
    showConnection("offline");
    notify(`Server unreachable (${error.message}); retrying…`, "error");
    setTimeout(boot, 3000);
    return;
  }
  const isPublic = Boolean(state.config.public_dashboard);
  state.token = isPublic ? "" : loadToken(TOKEN_KEYS.dashboard) || loadToken(TOKEN_KEYS.admin);
  ui.tokenButton.hidden = isPublic;
  if (!isPublic && !state.token) {
    askForToken("");
    return;
  }
  await connect();
}

/** Load floors/agents over REST, then open the stream. */
async function connect() {
  try {
    await loadInitialData();
  } catch (error) {
    if (error.isAuthError) {
      askForToken(`Token rejected: ${error.message}`);
    } else {
      notify(`Could not load data: ${error.message}`, "error");
      showConnection("offline");
      setTimeout(connect, 3000);
    }
    return;
  }
  stream.start();
}

async function loadInitialData() {
  const [floors, agents] = await Promise.all([
    apiFetch("floors", { token: state.token }),
    apiFetch("agents", { token: state.token }),
  ]);
  mergeAgentList(agents);
  state.floors = floors;
  renderFloorOptions();
  const wanted = floorFromHash();
  const known = floorNames();
  selectFloor(wanted != null && known.includes(wanted) ? wanted : defaultFloor(), { fit: true });
}

// ---------------------------------------------------------------- token

function askForToken(message) {
  stream.stop("auth");
  ui.tokenError.textContent = message;
  ui.tokenInput.value = "";
  if (!ui.tokenDialog.open) ui.tokenDialog.showModal();
  ui.tokenInput.focus();
}

function submitToken(event) {
  event.preventDefault();
  const token = ui.tokenInput.value.trim();
  if (!token) {
    ui.tokenError.textContent = "Enter a viewer or admin token.";
    return;
  }
  saveToken(TOKEN_KEYS.dashboard, token);
  state.token = token;
  ui.tokenDialog.close();
  connect();
}

function clearToken() {
  saveToken(TOKEN_KEYS.dashboard, "");
  state.token = "";
  ui.tokenInput.value = "";
  ui.tokenError.textContent = "Saved dashboard token cleared.";
  ui.tokenInput.focus();
}

/** A socket that never opens may be a refused token: check it over REST. */
async function probeToken() {
  if (!state.config || state.config.public_dashboard) return;
  try {
    await apiFetch("floors", { token: state.token });
  } catch (error) {
    if (error.isAuthError) askForToken(`Token rejected: ${error.message}`);
  }
}

// ---------------------------------------------------------------- floors

function floorNames() {
  const names = new Set(state.floors.map((f) => f.name));
  for (const agent of state.agents.values()) names.add(agent.floor);
  return [...names].sort((a, b) => a.localeCompare(b, undefined, { numeric: true }));
}

/** The floor with the most agents, then the most lamps. */
function defaultFloor() {
  const names = floorNames();
  if (!names.length) return "0";
  const agentsOn = (name) => [...state.agents.values()].filter((a) => a.floor === name).length;
  const lampsOn = (name) => state.floors.find((f) => f.name === name)?.lamp_count ?? 0;
  return names
    .map((name) => ({ name, agents: agentsOn(name), lamps: lampsOn(name) }))
    .sort((a, b) => b.agents - a.agents || b.lamps - a.lamps)[0].name;
}

function renderFloorOptions() {
  const current = state.floor ?? ui.floorSelect.value;
  ui.floorSelect.replaceChildren(
    ...floorNames().map((name) => {
      const lamps = state.floors.find((f) => f.name === name)?.lamp_count ?? 0;
      return new Option(`${name} (${lamps} lamp${lamps === 1 ? "" : "s"})`, name);
    }),
  );
  if (current != null && floorNames().includes(current)) ui.floorSelect.value = current;
}

function ensureFloorOption(name) {
  if (![...ui.floorSelect.options].some((o) => o.value === name)) renderFloorOptions();
}

function floorFromHash() {
  const match = /(?:^#|&)floor=([^&]*)/.exec(location.hash);
  return match ? decodeURIComponent(match[1]) : null;
}

function selectFloor(name, { fit }) {
  const changed = name !== state.floor;
  state.floor = name;
  ui.floorSelect.value = name;
  history.replaceState(null, "", `#floor=${encodeURIComponent(name)}`);
  agentLayer.setFloor(name);
  if (changed) {
    for (const id of state.agents.keys()) state.dirty.add(id);
    scheduleFrame();
    loadLamps();
  }
  if (fit) fitSelectedFloor();
}

function fitSelectedFloor() {
  const floor = state.floors.find((f) => f.name === state.floor);
  const bounds = floor?.bounds ?? agentBounds(state.floor);
  fitFloor(map, bounds ?? [0, 0, 10, 10]);
}

function agentBounds(floor) {
  const onFloor = [...state.agents.values()].filter((a) => a.hasPose && a.floor === floor);
  if (!onFloor.length) return null;
  const xs = onFloor.map((a) => a.x);
  const ys = onFloor.map((a) => a.y);
  return [Math.min(...xs), Math.min(...ys), Math.max(...xs), Math.max(...ys)];
}

async function loadLamps() {
  const request = ++state.lampsRequest;
  const floor = state.floor;
  try {
    const lamps = await apiFetch(`lamps?floor=${encodeURIComponent(floor)}`, { token: state.token });
    if (request === state.lampsRequest) lampLayer.setLamps(lamps);
  } catch (error) {
    notify(`Could not load lamps: ${error.message}`, "error");
  }
}

/** lamps_changed: refresh the floor list (counts, bounds) and the shown lamps. */
function scheduleLampsRefresh() {
  clearTimeout(state.lampsTimer);
  state.lampsTimer = setTimeout(async () => {
    try {
      state.floors = await apiFetch("floors", { token: state.token });
      renderFloorOptions();
    } catch (error) {
      notify(`Could not load floors: ${error.message}`, "error");
    }
    loadLamps();
  }, LAMPS_REFETCH_DEBOUNCE_MS);
}

// ---------------------------------------------------------------- agents

/** Agents from GET /agents: adds those without a live pose, drops deleted ones. */
function mergeAgentList(agents) {
  const seen = new Set();
  for (const agent of agents) {
    seen.add(agent.id);
    const record = state.agents.get(agent.id) ?? { id: agent.id, hasPose: false, updatedAtMs: 0 };
    record.name = agent.name;
    record.kind = agent.kind;
    if (!record.hasPose) {
      record.floor = String(agent.last_pose?.floor ?? agent.floor ?? "0");
      if (agent.last_pose && Number.isFinite(agent.last_pose.x)) applyPoseFields(record, agent.last_pose, 0);
    }
    state.agents.set(agent.id, record);
    markDirty(agent.id);
  }
  for (const id of state.agents.keys()) {
    if (!seen.has(id)) removeAgent(id);
  }
}

function applyPoseFields(record, pose, receivedAtMs) {
  record.x = Number(pose.x);
  record.y = Number(pose.y);
  record.z = Number(pose.z);
  record.yaw_deg = Number(pose.yaw_deg) || 0;
  record.accuracy_m = Number(pose.accuracy_m);
  record.method = pose.method ?? record.method ?? "";
  record.ts = pose.ts;
  record.hasPose = Number.isFinite(record.x) && Number.isFinite(record.y);
  // Live poses are aged from their arrival (immune to clock skew); snapshot and REST poses
  // from their own timestamp, never later than now.
  const stamped = timestampMs(pose.ts);
  record.updatedAtMs = receivedAtMs || (Number.isFinite(stamped) ? Math.min(stamped, Date.now()) : 0);
}

/** PoseMsg = {agent_id, name, kind, floor, x, y, z, yaw_deg, accuracy_m, method, ts} */
function applyPose(pose, live) {
  const id = pose.agent_id;
  const record = state.agents.get(id) ?? { id };
  record.name = pose.name ?? record.name ?? `agent ${id}`;
  record.kind = pose.kind ?? record.kind ?? "other";
  record.floor = String(pose.floor ?? record.floor ?? "0");
  applyPoseFields(record, pose, live ? Date.now() : 0);
  if (!state.agents.has(id)) {
    state.agents.set(id, record);
    ensureFloorOption(record.floor);
  }
  markDirty(id);
}

function removeAgent(id) {
  state.agents.delete(id);
  if (state.selectedId === id) state.selectedId = null;
  markDirty(id);
}

function selectAgent(id) {
  const agent = state.agents.get(id);
  if (!agent) return;
  state.selectedId = id;
  if (agent.hasPose) {
    // Another floor: show it whole first (its scale may differ a lot), then centre the agent.
    if (agent.floor !== state.floor) selectFloor(agent.floor, { fit: true });
    map.panTo(toLatLng(agent.x, agent.y), { animate: true });
  } else {
    notify(`${agent.name} has no position yet.`);
  }
  if (NARROW_SCREEN.matches) setPanelOpen(false);
  tick();
}

// ---------------------------------------------------------------- stream

function handleMessage(msg) {
  state.messages += 1;
  switch (msg.type) {
    case "snapshot":
      applySnapshot(msg.data || []);
      break;
    case "pose":
      if (msg.data) applyPose(msg.data, true);
      break;
    case "agent_removed":
      if (msg.data) removeAgent(msg.data.agent_id);
      break;
    case "lamps_changed":
      scheduleLampsRefresh();
      break;
    default: // heartbeat and unknown types: nothing to render
      break;
  }
}

async function applySnapshot(poses) {
  for (const pose of poses) applyPose(pose, false);
  // Agents may have been added or deleted while we were away; the REST list is the truth.
  try {
    mergeAgentList(await apiFetch("agents", { token: state.token }));
    for (const pose of poses) if (!state.agents.has(pose.agent_id)) applyPose(pose, false);
  } catch (error) {
    notify(`Could not refresh agents: ${error.message}`, "error");
  }
}

function showConnection(connState, info = {}) {
  const labels = {
    connecting: "Connecting…",
    live: "Live",
    reconnecting: `Reconnecting in ${((info.delayMs ?? 0) / 1000).toFixed(1)} s`,
    auth: "Token required",
    offline: "Server unreachable",
    stopped: "Disconnected",
  };
  ui.conn.dataset.state = connState;
  ui.connText.textContent = labels[connState] ?? connState;
  if (connState === "reconnecting" && !info.opened) probeToken();
}

// ---------------------------------------------------------------- rendering

function markDirty(id) {
  state.dirty.add(id);
  scheduleFrame();
}

/** All map/list updates happen at most once per animation frame. */
function scheduleFrame() {
  if (state.frameRequested) return;
  state.frameRequested = true;
  requestAnimationFrame(flush);
}

function flush() {
  state.frameRequested = false;
  for (const id of state.dirty) {
    const agent = state.agents.get(id);
    if (agent) {
      agentLayer.render(agent);
      agentList.render(agent);
    } else {
      agentLayer.removeMarker(id);
      agentList.remove(id);
    }
  }
  state.dirty.clear();
  ui.agentCount.textContent = String(state.agents.size);
}

/** Once a second: ages, stale flags and the message rate. */
function tick() {
  const stale = agentList.tick(state.agents, Date.now(), state.selectedId);
  for (const id of state.agents.keys()) {
    agentLayer.setFlags(id, { stale: stale.has(id), selected: id === state.selectedId });
  }
  const now = performance.now();
  const rate = (state.messages * 1000) / Math.max(1, now - state.rateSince);
  state.messages = 0;
  state.rateSince = now;
  ui.rate.textContent = `${rate.toFixed(rate < 10 ? 1 : 0)} msg/s`;
  ui.rate.title = state.resyncs ? `${state.resyncs} resync(s) after sequence gaps` : "";
}

/** Status message: read out by screen readers (aria-live) and shown briefly as a toast. */
function notify(message, kind = "info") {
  announce(ui.live, message, kind);
  clearTimeout(state.toastTimer);
  state.toastTimer = setTimeout(() => {
    ui.live.textContent = "";
  }, TOAST_MS);
}

function setPanelOpen(open) {
  document.body.classList.toggle("panel-open", open);
  ui.panelToggle.setAttribute("aria-expanded", String(open));
  // The map changes size with the panel (wide screens); let Leaflet re-measure.
  setTimeout(() => map.invalidateSize({ pan: false }), 220);
}

main();
