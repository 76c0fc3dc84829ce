// Admin page, safety zones: list, add (polygon typed as JSON or drawn on the plan preview), delete.

import { $, confirmDialog, el } from "../common/dom.js";
import { floorError, inputText, parseNumber, reportFieldErrors } from "../common/forms.js";
import { AdminSection } from "./section.js";

/** Parse the polygon text: {polygon} or {error}. */
export function parsePolygon(text) {
  let polygon;
  try {
    polygon = JSON.parse(String(text || "").trim() || "[]");
  } catch (error) {
    return { error: `not valid JSON (${error.message})` };
  }
  if (!Array.isArray(polygon)) return { error: "must be a list of [x, y] pairs" };
  if (polygon.some((p) => !Array.isArray(p) || p.length !== 2 || !p.every(Number.isFinite))) {
    return { error: "every vertex must be [x, y] with numbers (metres)" };
  }
  if (polygon.length < 3) return { error: "needs at least 3 vertices" };
  return { polygon };
}

export class ZonesSection extends AdminSection {
  /** ctx: {token(), status(), onAuthError()}; plans: the PlansSection (for drawing). */
  constructor(ctx, plans) {
    super(ctx);
    this.plans = plans;
    this.zones = [];
    this.form = $("#zone-form");
    this.tbody = $("#zone-rows");
    this.form.addEventListener("submit", (e) => this.submit(e));
    $("#zone-draw").addEventListener("click", () => this.toggleDraw());
    $("#zone-undo").addEventListener("click", () => this.editVertices((v) => v.slice(0, -1)));
    $("#zone-clear").addEventListener("click", () => this.editVertices(() => []));
    $("#zone-polygon").addEventListener("input", () => this.plans.draw());
  }

  async load() {
    try {
      this.zones = await this.call("zones");
    } catch (error) {
      this.fail(error, "Could not load zones");
      return;
    }
    this.render();
    this.plans.setZones(this.zones);
  }

  render() {
    $("#zone-count").textContent = String(this.zones.length);
    $("#zone-empty").hidden = this.zones.length > 0;
    this.tbody.replaceChildren(
      ...this.zones.map((zone) =>
        el(
          "tr",
          { dataset: { testid: `zone-${zone.id}` } },
          el("td", { class: "num" }, String(zone.id)),
          el("th", { scope: "row" }, zone.name),
          el("td", {}, zone.floor),
          el("td", { class: "num" }, zone.radius_m ? `circle, r ${zone.radius_m} m` : String(zone.polygon.length)),
          el("td", { class: "num" }, String(zone.safety_distance_m)),
          el(
            "td",
            {},
            el(
              "button",
              { type: "button", class: "button-danger button-small", "aria-label": `Delete zone ${zone.name}`, onclick: () => this.remove(zone) },
              "Delete",
            ),
          ),
        ),
      ),
    );
  }

  /** Vertices currently in the textarea (what parses of it). */
  vertices() {
    try {
      const value = JSON.parse($("#zone-polygon").value.trim() || "[]");
      return Array.isArray(value) ? value.filter((p) => Array.isArray(p) && p.length === 2 && p.every(Number.isFinite)) : [];
    } catch {
      return [];
    }
  }

  editVertices(change) {
    $("#zone-polygon").value = JSON.stringify(change(this.vertices()));
    this.plans.draw();
  }

  toggleDraw() {
    if (this.plans.mode === "zone") {
      this.plans.setMode(null);
      return;
    }
    const floor = this.plans.floor?.name;
    if (!floor || !this.plans.image) {
      this.ctx.status("Choose a floor that has a plan in the Floor plan section first.", "error");
      $("#plan-floor").focus();
      return;
    }
    $("#zone-floor").value = floor;
    $("#zone-draw").setAttribute("aria-pressed", "true");
    $("#zone-draw").textContent = "Stop drawing";
    this.plans.startZone(
      (point) => this.editVertices((v) => [...v, [point.x, point.y]]),
      () => this.vertices(),
      () => {
        $("#zone-draw").setAttribute("aria-pressed", "false");
        $("#zone-draw").textContent = "Draw on the plan";
      },
    );
    this.ctx.status(`Drawing a zone on floor ${floor}: click the plan preview to add vertices.`, "info");
  }

  async submit(event) {
    event.preventDefault();
    const formError = $("#zone-error");
    formError.textContent = "";
    const errors = {};
    const name = $("#zone-name").value.trim();
    if (!name) errors.name = "required";
    const floor = $("#zone-floor").value.trim();
    const floorProblem = floorError(floor);
    if (floorProblem) errors.floor = floorProblem;
    const distance = parseNumber(inputText($("#zone-safety_distance_m")), { required: true, minExclusive: 0, max: 100 });
    if (distance.error) errors.safety_distance_m = distance.error;
    const polygon = parsePolygon($("#zone-polygon").value);
    if (polygon.error) errors.polygon = polygon.error;
    if (reportFieldErrors(this.form, errors, "zone-", formError)) return;
    try {
      const zone = await this.call("zones", {
        method: "POST",
        json: { name, floor, polygon: polygon.polygon, safety_distance_m: distance.value },
      });
      if (this.plans.mode === "zone") this.plans.setMode(null);
      $("#zone-name").value = "";
      $("#zone-polygon").value = "";
      this.ctx.status(`Zone ${zone.name} added (#${zone.id}).`, "ok");
      await this.load();
      $("#zone-name").focus();
    } catch (error) {
      formError.textContent = error.message;
      this.fail(error, "Could not add the zone");
    }
  }

  async remove(zone) {
    const ok = await confirmDialog(`Delete zone "${zone.name}" (#${zone.id}) on floor ${zone.floor}?`, {
      title: "Delete zone",
      confirmLabel: "Delete zone",
      danger: true,
    });
    if (!ok) return;
    try {
      await this.call(`zones/${zone.id}`, { method: "DELETE" });
      this.ctx.status(`Zone ${zone.name} deleted.`, "ok");
      await this.load();
      $("#zone-name").focus();
    } catch (error) {
      this.fail(error, `Could not delete zone ${zone.name}`);
    }
  }
}
