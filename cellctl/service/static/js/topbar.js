// The top bar: state, ready, heartbeat age, links, stream, role and login/logout.

import { clearToken } from "./api.js";
import { announce } from "./dom.js";
import { HEARTBEAT_STALE_S, heartbeatAge } from "./live.js";
import { emit, on, state } from "./store.js";

const $ = (id) => document.getElementById(id);

function showStatus(status) {
  const el = $("tb-state-value");
  const text = status.state || "unknown";
  if (el.textContent !== text) announce(`Cell state ${text}`);
  el.textContent = text;
  el.dataset.state = text;
  const ready = $("tb-ready");
  ready.textContent = status.ready ? "yes" : "no";
  ready.dataset.ready = String(Boolean(status.ready));
}

function showHeartbeat() {
  const el = $("tb-heartbeat");
  const age = heartbeatAge();
  const stale = !(age <= HEARTBEAT_STALE_S);
  el.dataset.stale = String(stale);
  if (!Number.isFinite(age)) el.textContent = "none";
  else el.textContent = stale ? `stale (${age.toFixed(0)} s)` : `${age.toFixed(1)} s`;
}

function showLinks(links) {
  for (const el of document.querySelectorAll("#tb-links .link")) {
    const value = (links && links[el.dataset.link]) || "unknown";
    el.dataset.state = value;
    el.querySelector("b").textContent = value;
  }
}

function showStream(value) {
  const el = $("tb-stream");
  el.dataset.stream = value;
  el.textContent = value === "stopped" ? "log in to see live data" : value;
}

function showSession() {
  const s = state.session;
  const role = s && s.role;
  $("tb-role").textContent = role ? `${s.name || "?"} (${role})` : "not logged in";
  $("tb-login").hidden = Boolean(role);
  $("tb-logout").hidden = !role;
}

export function initTopbar() {
  on("status", showStatus);
  on("tick", showHeartbeat);
  on("links", showLinks);
  on("stream", showStream);
  on("session", showSession);
  $("tb-logout").addEventListener("click", () => {
    clearToken();
    emit("logout");
  });
  showSession();
  showLinks(null);
}
