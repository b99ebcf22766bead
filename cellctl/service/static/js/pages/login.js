// Login by token: the token is checked with GET /api/v1/session (Authorization header) and
// kept in sessionStorage only.

import { api, clearToken, has, setToken } from "../api.js";
import { fill, h, message } from "../dom.js";
import { emit, state } from "../store.js";

export function render(main) {
  const input = h("input", { id: "login-token", type: "password", autocomplete: "off", required: true,
    spellcheck: "false", "aria-describedby": "login-help" });
  const out = h("div", { "aria-live": "polite", id: "login-message" });
  const form = h("form", { id: "login-form" },
    h("div", { class: "form-row" }, h("label", { for: "login-token" }, "Access token", input),
      h("button", { type: "submit" }, "Log in")),
    h("p", { class: "note", id: "login-help" },
      "The token is kept in this browser tab only (session storage) and sent in the Authorization header."));
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const token = input.value.trim();
    if (!token) return;
    if (!has("get", "/session")) {
      fill(out, message("This server has no /api/v1/session: the token cannot be checked.", "error"));
      return;
    }
    try {
      const session = await api("/session", { token });
      if (!session.role) throw new Error("the server did not recognise the token");
      setToken(token);
      input.value = "";
      state.session = session;
      emit("login", session);
      fill(out, message(`Logged in as ${session.name} (${session.role})`, "ok"));
      location.hash = "#/live";
    } catch (err) {
      clearToken();
      fill(out, message(err.status === 401 ? "Token not accepted." : err.message, "error"));
    }
  });
  const s = state.session;
  fill(main, h("section", { class: "panel", "aria-labelledby": "login-h" },
    h("h1", { id: "login-h" }, "Log in"),
    s && s.role ? h("p", {}, `Logged in as ${s.name} (${s.role}).`) : null,
    form, out));
  input.focus();
}
