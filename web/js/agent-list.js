// Side-panel list of every agent (all floors): name, kind, method, accuracy and age.

import { glyphSvg, KIND_LABELS, kindClass } from "./agent-layer.js";
import { el, formatAge } from "./dom.js";

export const STALE_AFTER_S = 3;

export class AgentList {
  /**
   * @param {HTMLElement} listElement  <ul>
   * @param {HTMLElement} emptyElement shown when there is no agent
   * @param {(id: number) => void} onSelect
   */
  constructor(listElement, emptyElement, onSelect) {
    this.list = listElement;
    this.empty = emptyElement;
    this.onSelect = onSelect;
    this.rows = new Map(); // id -> {item, button, fields...}
  }

  get size() {
    return this.rows.size;
  }

  /** Create or refresh the row of one agent. */
  render(agent) {
    let row = this.rows.get(agent.id);
    if (!row) {
      row = this.createRow(agent);
      this.rows.set(agent.id, row);
      this.insertSorted(row, agent.name);
    } else if (row.name !== agent.name) {
      row.item.remove();
      this.insertSorted(row, agent.name);
    }
    this.fill(row, agent);
    this.empty.hidden = this.rows.size > 0;
  }

  remove(id) {
    this.rows.get(id)?.item.remove();
    this.rows.delete(id);
    this.empty.hidden = this.rows.size > 0;
  }

  ids() {
    return [...this.rows.keys()];
  }

  createRow(agent) {
    const fields = {
      glyphEl: el("span", { class: "agent-row-glyph" }),
      nameEl: el("span", { class: "agent-row-name" }),
      metaEl: el("span", { class: "agent-row-meta" }),
      ageEl: el("span", { class: "agent-row-age" }),
    };
    const button = el(
      "button",
      { type: "button", class: "agent-row", onclick: () => this.onSelect(agent.id) },
      fields.glyphEl,
      el("span", { class: "agent-row-text" }, fields.nameEl, fields.metaEl),
      fields.ageEl,
    );
    return { item: el("li", {}, button), button, ...fields, name: null, kind: null };
  }

  insertSorted(row, name) {
    row.name = name;
    const before = [...this.rows.values()].find(
      (other) => other !== row && other.item.isConnected && compareNames(other.name, name) > 0,
    );
    this.list.insertBefore(row.item, before ? before.item : null);
  }

  fill(row, agent) {
    if (row.kind !== agent.kind) {
      row.kind = agent.kind;
      row.glyphEl.className = `agent-row-glyph kind-${kindClass(agent.kind)}`;
      row.glyphEl.innerHTML = glyphSvg(agent.kind, 24);
    }
    // Only touch the DOM when the text changes: 500 updates/s must not relayout the panel.
    setText(row.nameEl, agent.name);
    setText(row.metaEl, describe(agent));
  }

  /** Refresh ages and stale flags; returns the ids that are stale. */
  tick(agents, nowMs, selectedId) {
    const stale = new Set();
    for (const [id, row] of this.rows) {
      const agent = agents.get(id);
      if (!agent) continue;
      const ageS = agent.updatedAtMs ? (nowMs - agent.updatedAtMs) / 1000 : NaN;
      const isStale = !(ageS <= STALE_AFTER_S);
      if (isStale) stale.add(id);
      setText(row.ageEl, agent.hasPose ? formatAge(ageS) : "no fix");
      row.button.classList.toggle("stale", isStale);
      row.button.classList.toggle("selected", id === selectedId);
      row.button.setAttribute("aria-current", id === selectedId ? "true" : "false");
    }
    return stale;
  }
}

function setText(node, text) {
  if (node.textContent !== text) node.textContent = text;
}

function describe(agent) {
  const parts = [KIND_LABELS[kindClass(agent.kind)], `floor ${agent.floor}`];
  if (agent.hasPose) {
    if (agent.method) parts.push(agent.method);
    if (Number.isFinite(agent.accuracy_m)) parts.push(`±${agent.accuracy_m.toFixed(2)} m`);
  }
  return parts.join(" · ");
}

function compareNames(a, b) {
  return String(a).localeCompare(String(b), undefined, { numeric: true, sensitivity: "base" });
}
