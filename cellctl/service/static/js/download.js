// CSV downloads: a plain link while reads are open; with protected reads the file is fetched
// with the Authorization header and saved from a Blob (the token never goes in a URL).

import { API, authHeaders } from "./api.js";
import { h } from "./dom.js";
import { state } from "./store.js";

async function save(path, filename, button) {
  const response = await fetch(API + path, { headers: authHeaders(), cache: "no-store" });
  if (!response.ok) {
    button.title = `download failed: ${response.status}`;
    return;
  }
  const url = URL.createObjectURL(await response.blob());
  const a = h("a", { href: url, download: filename });
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
}

/** A link (open reads) or a button (protected reads) that downloads API + path. */
export function downloadLink(path, filename, label) {
  const open = !state.session || state.session.open_reads !== false;
  if (open) return h("a", { href: API + path, download: filename, class: "csv-link" }, label);
  const button = h("button", { type: "button", class: "small secondary csv-link" }, label);
  button.addEventListener("click", () => save(path, filename, button));
  return button;
}
