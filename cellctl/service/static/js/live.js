// Live data: the first snapshot (/status, /cell), the events stream, the fallback polling and
// the heartbeat age. Views subscribe to the store's topics: status, step, links, alarms,
// result, cycle, golden, calibration, stream, tick.

import { API, api, authHeaders, has } from "./api.js";
import { EventStream } from "./sse.js";
import { emit, readsAllowed, state } from "./store.js";

export const HEARTBEAT_STALE_S = 3;

let stream = null;
let lastHeartbeatEventAt = 0;
let lastPollAt = 0;
let polling = false;
let requested = null; // the cycle id of the last result fetched (or being fetched)

function noteHeartbeat(value) {
  if (value === undefined || value === null) return;
  if (value !== state.heartbeat) {
    state.heartbeat = value;
    state.heartbeatAt = performance.now();
  }
}

/** Heartbeat age in seconds (Infinity before the first one). */
export function heartbeatAge() {
  return state.heartbeatAt ? (performance.now() - state.heartbeatAt) / 1000 : Infinity;
}

function applyStatus(status) {
  const before = state.status || {};
  state.status = { ...before, ...status };
  noteHeartbeat(status.heartbeat);
  if (!state.status.cycle_id) state.step = null;
  emit("status", state.status);
  if (status.last_cycle_id && status.last_cycle_id !== before.last_cycle_id
      && (!state.lastResult || state.lastResult.cycle_id !== status.last_cycle_id)) {
    loadResult(status.last_cycle_id);
  }
}

function applyCell(cell) {
  state.cell = cell;
  const { links, alarms, step, calibration, program, measurement, simulation, ...flat } = cell;
  if (links) { state.links = links; emit("links", links); }
  if (Array.isArray(alarms)) { state.alarms = alarms; emit("alarms", alarms); }
  state.step = step || null;
  applyStatus(flat);
  emit("step", state.step);
  emit("cell", cell);
}

/** Fetch the full cycle object and publish it as the last result. */
export async function loadResult(cycleId) {
  // the status change and the result event both announce a finished cycle: fetch it once
  if (cycleId === requested) return;
  requested = cycleId;
  try {
    const record = await api(`/cycles/${encodeURIComponent(cycleId)}`);
    // answers may cross: never replace a newer cycle by an older one
    if (state.lastResult && (state.lastResult.started_at || "") > (record.started_at || "")) return;
    state.lastResult = record;
    emit("result", record);
  } catch {
    requested = null; // the next status or result event tries again
  }
}

/** /status (always there) and /cell (where the server has it). */
export async function snapshot() {
  if (!readsAllowed()) return false;
  try {
    applyStatus(await api("/status"));
    if (has("get", "/cell")) applyCell(await api("/cell"));
    return true;
  } catch {
    return false;
  }
}

export async function refreshAlarms() {
  if (!readsAllowed()) return;
  try {
    if (has("get", "/alarms")) {
      state.alarms = (await api("/alarms")).alarms || [];
      emit("alarms", state.alarms);
    } else if (has("get", "/cell")) {
      applyCell(await api("/cell"));
    }
  } catch {
    /* keep the last list */
  }
}

function onEvent(name, data) {
  switch (name) {
    case "status":
      applyStatus(data);
      break;
    case "step":
      if (data && data.type === "step") {
        state.step = data;
        emit("step", data);
      }
      break;
    case "cycle":
      emit("cycle", data);
      break;
    case "result":
      if (data && data.cycle_id) loadResult(data.cycle_id);
      break;
    case "heartbeat":
      lastHeartbeatEventAt = performance.now();
      noteHeartbeat(data && data.heartbeat);
      break;
    case "links":
      state.links = data;
      emit("links", data);
      break;
    case "alarm":
      refreshAlarms();
      emit("alarm", data);
      break;
    default:
      emit(name, data); // golden, calibration, and whatever comes later
  }
}

function setStream(value) {
  state.stream = value;
  emit("stream", value);
  if (value === "live") snapshot(); // catch up on what happened while the stream was down
}

/** (Re)start the events stream, e.g. after a login. */
export function startLive() {
  if (stream) stream.stop();
  stream = null;
  if (!readsAllowed()) {
    setStream("stopped");
    return;
  }
  stream = new EventStream(API + "/events", { headers: () => authHeaders(), onEvent, onState: setStream });
  stream.start();
}

async function poll() {
  if (polling || !readsAllowed()) return;
  polling = true;
  try {
    if (state.stream === "live") {
      // a server without heartbeat events: read the counter from /status
      applyStatus(await api("/status"));
    } else if (await snapshot()) {
      if (state.stream !== "live") { state.stream = "polling"; emit("stream", "polling"); }
    }
  } catch {
    /* stale heartbeat shows it */
  } finally {
    polling = false;
  }
}

/** The 4 Hz ticker: heartbeat age, fallback polling. */
export function startTicker() {
  setInterval(() => {
    const now = performance.now();
    const heartbeatEventsFlow = now - lastHeartbeatEventAt < 2500;
    const interval = state.stream === "live" ? 1000 : 2000;
    if ((state.stream !== "live" || !heartbeatEventsFlow) && now - lastPollAt >= interval) {
      lastPollAt = now;
      poll();
    }
    emit("tick", heartbeatAge());
  }, 250);
}
