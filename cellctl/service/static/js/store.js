// The HMI's shared state and a tiny publish/subscribe bus.

export const state = {
  session: null,        // /api/v1/session answer (role, name, simulation, open_reads)
  status: null,         // the flat status (status events, /status, or /cell)
  cell: null,           // last /api/v1/cell answer (links, alarms, program ...)
  step: null,           // {cycle_id, step, index, total} of the running cycle
  links: null,          // {plc, scara, laser, camera}
  heartbeat: null,      // last heartbeat counter
  heartbeatAt: 0,       // performance.now() when the counter last changed
  alarms: [],
  lastResult: null,     // the full cycle object of the last finished cycle
  stream: "connecting", // live | reconnecting | polling | stopped
};

const listeners = new Map();

/** Subscribe to a topic; returns the unsubscribe function. */
export function on(topic, fn) {
  if (!listeners.has(topic)) listeners.set(topic, new Set());
  listeners.get(topic).add(fn);
  return () => listeners.get(topic).delete(fn);
}

export function emit(topic, payload) {
  for (const fn of listeners.get(topic) || []) {
    try {
      fn(payload);
    } catch (err) {
      // a broken view must not stop the others; surface it where a developer looks
      console.error(err);
    }
  }
}

const ROLES = { plc: 1, operator: 2, engineer: 3 };

/** Does the logged-in role include `minimum`? */
export function can(minimum) {
  const role = state.session && state.session.role;
  return Boolean(role) && (ROLES[role] || 0) >= ROLES[minimum];
}

export function roleName() {
  return (state.session && state.session.role) || null;
}

/** Reason text for an action the role cannot take. */
export function needs(minimum) {
  const role = roleName();
  return role ? `needs role ${minimum} (you are ${role})` : `log in as ${minimum} or above`;
}

/** Reads need a token unless the server opens them. */
export function readsAllowed() {
  const s = state.session;
  return !s || s.open_reads !== false || Boolean(s.role);
}
