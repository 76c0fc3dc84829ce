// Tiny DOM helpers shared by the dashboard and the admin page.

/**
 * el("button", {class: "x", type: "button", onclick: fn}, "text", childNode)
 * Attributes starting with "on" become listeners; `dataset` sets data-*; null/false are skipped.
 */
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [name, value] of Object.entries(attrs)) {
    if (value == null || value === false) continue;
    if (name.startsWith("on") && typeof value === "function") {
      node.addEventListener(name.slice(2), value);
    } else if (name === "dataset") {
      Object.assign(node.dataset, value);
    } else if (name === "class") {
      node.className = value;
    } else if (value === true) {
      node.setAttribute(name, "");
    } else {
      node.setAttribute(name, String(value));
    }
  }
  node.append(...children.flat().filter((c) => c != null && c !== false));
  return node;
}

export function $(selector, root = document) {
  const node = root.querySelector(selector);
  if (!node) throw new Error(`missing element ${selector}`);
  return node;
}

/** Write a message to an aria-live region; kind: "info" | "ok" | "error". */
export function announce(region, message, kind = "info") {
  region.dataset.kind = kind;
  // Clearing first makes screen readers repeat identical consecutive messages.
  region.textContent = "";
  requestAnimationFrame(() => {
    region.textContent = message;
  });
}

/** "0.4 s", "12 s", "3 min", "2 h" */
export function formatAge(seconds) {
  if (!Number.isFinite(seconds)) return "—";
  if (seconds < 10) return `${Math.max(0, seconds).toFixed(1)} s`;
  if (seconds < 120) return `${Math.round(seconds)} s`;
  if (seconds < 7200) return `${Math.round(seconds / 60)} min`;
  return `${Math.round(seconds / 3600)} h`;
}

export function formatNumber(value, digits = 2) {
  return Number.isFinite(value) ? value.toFixed(digits) : "—";
}

/** Convert a contract timestamp (epoch seconds or ISO 8601 string) to epoch milliseconds. */
export function timestampMs(ts) {
  if (typeof ts === "number") return ts * 1000;
  if (typeof ts === "string" && ts) {
    const parsed = Date.parse(ts);
    return Number.isNaN(parsed) ? NaN : parsed;
  }
  return NaN;
}

/** Copy text to the clipboard, falling back to selecting an input for non-secure contexts. */
export async function copyText(text, fallbackInput) {
  try {
    await navigator.clipboard.writeText(text);
    return true;
  } catch {
    if (!fallbackInput) return false;
    fallbackInput.focus();
    fallbackInput.select();
    return document.execCommand && document.execCommand("copy");
  }
}

/**
 * Modal confirmation in a <dialog> (Escape or "Cancel" answers false, focus returns to where it
 * was). Resolves true when confirmed. options: {title, confirmLabel, cancelLabel, danger}
 */
export function confirmDialog(message, options = {}) {
  const previous = document.activeElement;
  const titleId = `confirm-title-${Date.now()}`;
  const ok = el("button", { type: "submit", value: "ok", class: options.danger ? "button-danger" : null }, options.confirmLabel || "OK");
  const cancel = el("button", { type: "submit", value: "cancel", class: "button-secondary" }, options.cancelLabel || "Cancel");
  const dialog = el(
    "dialog",
    { class: "confirm-dialog", "aria-labelledby": titleId, "data-testid": "confirm-dialog" },
    el(
      "form",
      { method: "dialog", class: "stack" },
      el("h2", { id: titleId }, options.title || "Please confirm"),
      ...String(message).split("\n").map((line) => el("p", {}, line)),
      el("div", { class: "actions" }, ok, cancel),
    ),
  );
  document.body.append(dialog);
  return new Promise((resolve) => {
    dialog.addEventListener("close", () => {
      resolve(dialog.returnValue === "ok");
      dialog.remove();
      if (previous && previous.isConnected && typeof previous.focus === "function") previous.focus();
    });
    dialog.showModal();
    cancel.focus(); // the safe answer is the default
  });
}
