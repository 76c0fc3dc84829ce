// Live agent markers: heading-rotated SVG icon, name label and accuracy circle.
// All glyphs are drawn pointing east (+x), so a CSS rotation of -yaw_deg
// (CSS turns clockwise, yaw is counter-clockwise from +x) gives the heading.

import { escapeHtml, toLatLng } from "./map.js";

const L = window.L;

const HEADING = '<path class="heading" d="M8 -7 L18 0 L8 7 Z"/>';

const GLYPHS = {
  robot:
    '<rect class="wheel" x="-8" y="-12" width="9" height="4" rx="1"/>' +
    '<rect class="wheel" x="-8" y="8" width="9" height="4" rx="1"/>' +
    '<rect class="body" x="-11" y="-9" width="20" height="18" rx="4"/>' +
    '<circle class="eye" cx="4" cy="0" r="2.5"/>' +
    HEADING,
  phone:
    '<ellipse class="body" cx="-2" cy="0" rx="6" ry="11"/>' +
    '<circle class="head" cx="1" cy="0" r="5.5"/>' +
    HEADING,
  event_camera:
    '<path class="body" d="M-10 0 L0 -10 L10 0 L0 10 Z"/>' +
    '<circle class="eye" cx="0" cy="0" r="3"/>' +
    HEADING,
  other: '<circle class="body" cx="0" cy="0" r="9"/>' + HEADING,
};

export const KIND_LABELS = {
  robot: "robot",
  phone: "person",
  event_camera: "event camera",
  other: "other",
};

export const kindClass = (kind) => (kind in GLYPHS ? kind : "other");

export function glyphSvg(kind, size = 36) {
  return (
    `<svg viewBox="-18 -18 36 36" width="${size}" height="${size}" aria-hidden="true" focusable="false">` +
    `${GLYPHS[kindClass(kind)]}</svg>`
  );
}

function agentIcon(agent) {
  return L.divIcon({
    className: `agent-icon kind-${kindClass(agent.kind)}`,
    html:
      `<div class="agent-glyph">${glyphSvg(agent.kind)}</div>` +
      `<span class="agent-label">${escapeHtml(agent.name)}</span>`,
    iconSize: [36, 36],
    iconAnchor: [18, 18],
  });
}

/** One agent on the map. */
class AgentMarker {
  constructor(agent, onSelect) {
    const at = toLatLng(agent.x, agent.y);
    this.kind = agent.kind;
    this.name = agent.name;
    // SVG (not canvas) so the circle moves in the same frame as its marker.
    this.accuracy = L.circle(at, {
      radius: safeRadius(agent.accuracy_m),
      className: `accuracy kind-${kindClass(agent.kind)}`,
      weight: 1,
      fillOpacity: 0.12,
      interactive: false,
    });
    this.marker = L.marker(at, {
      icon: agentIcon(agent),
      keyboard: true,
      title: agent.name,
      alt: agent.name,
      riseOnHover: true,
    });
    this.marker.on("click", () => onSelect(agent.id));
    this.glyph = null;
    this.yaw = null;
  }

  addTo(map) {
    this.accuracy.addTo(map);
    this.marker.addTo(map);
    const element = this.marker.getElement();
    this.glyph = element.querySelector(".agent-glyph");
    this.yaw = null;
  }

  remove() {
    this.accuracy.remove();
    this.marker.remove();
    this.glyph = null;
  }

  update(agent) {
    if (agent.kind !== this.kind || agent.name !== this.name) {
      this.kind = agent.kind;
      this.name = agent.name;
      this.marker.setIcon(agentIcon(agent));
      this.glyph = this.marker.getElement()?.querySelector(".agent-glyph") ?? null;
      this.yaw = null;
    }
    const at = toLatLng(agent.x, agent.y);
    this.marker.setLatLng(at);
    this.accuracy.setLatLng(at);
    this.accuracy.setRadius(safeRadius(agent.accuracy_m));
    this.setYaw(agent.yaw_deg);
  }

  setYaw(yawDeg) {
    if (!this.glyph || yawDeg === this.yaw) return;
    this.yaw = yawDeg;
    this.glyph.style.transform = `rotate(${-(Number(yawDeg) || 0)}deg)`;
  }

  setFlags({ stale, selected }) {
    const element = this.marker.getElement();
    if (!element) return;
    element.classList.toggle("stale", stale);
    element.classList.toggle("selected", selected);
  }
}

function safeRadius(accuracyM) {
  return Number.isFinite(accuracyM) && accuracyM > 0 ? accuracyM : 0;
}

/** Keeps one AgentMarker per agent that has a pose on the shown floor. */
export class AgentLayer {
  constructor(map, onSelect) {
    this.map = map;
    this.onSelect = onSelect;
    this.markers = new Map();
    this.floor = null;
  }

  setFloor(floor) {
    this.floor = floor;
  }

  /** Create, move or hide the agent's marker. */
  render(agent) {
    const visible = agent.hasPose && agent.floor === this.floor;
    let item = this.markers.get(agent.id);
    if (!visible) {
      if (item) this.removeMarker(agent.id);
      return;
    }
    if (!item) {
      item = new AgentMarker(agent, this.onSelect);
      this.markers.set(agent.id, item);
      item.addTo(this.map);
    }
    item.update(agent);
  }

  removeMarker(id) {
    this.markers.get(id)?.remove();
    this.markers.delete(id);
  }

  setFlags(id, flags) {
    this.markers.get(id)?.setFlags(flags);
  }
}
