// Server-sent events over fetch() + ReadableStream: EventSource cannot send an Authorization
// header. A small parser of the text/event-stream format and a reconnect loop with backoff.

/** Feed text chunks, get {event, data, id} objects (the WHATWG event-stream rules, simplified:
 *  one data line per frame is what the service sends, several are joined with "\n"). */
export class SseParser {
  constructor(onMessage, onRetry = () => {}) {
    this.onMessage = onMessage;
    this.onRetry = onRetry;
    this.buffer = "";
    this.reset();
  }

  reset() {
    this.event = "";
    this.data = [];
    this.id = null;
  }

  push(chunk) {
    this.buffer += chunk;
    const lines = this.buffer.split(/\r\n|\r|\n/);
    this.buffer = lines.pop(); // an unfinished line waits for the next chunk
    for (const line of lines) this.line(line);
  }

  line(line) {
    if (line === "") {
      if (this.data.length) {
        this.onMessage({ event: this.event || "message", data: this.data.join("\n"), id: this.id });
      }
      this.reset();
      return;
    }
    if (line.startsWith(":")) return; // keep-alive comment
    const colon = line.indexOf(":");
    const field = colon < 0 ? line : line.slice(0, colon);
    let value = colon < 0 ? "" : line.slice(colon + 1);
    if (value.startsWith(" ")) value = value.slice(1);
    if (field === "event") this.event = value;
    else if (field === "data") this.data.push(value);
    else if (field === "id") this.id = value;
    else if (field === "retry" && /^\d+$/.test(value)) this.onRetry(Number(value));
  }
}

const sleep = (ms, signal) =>
  new Promise((resolve) => {
    const t = setTimeout(resolve, ms);
    signal.addEventListener("abort", () => { clearTimeout(t); resolve(); }, { once: true });
  });

/** The events stream with reconnect: onEvent(name, data, id); onState("live" | "reconnecting" |
 *  "stopped"). headers() is called for every connection (the token may change). */
export class EventStream {
  constructor(url, { headers = () => ({}), onEvent, onState = () => {} }) {
    this.url = url;
    this.headers = headers;
    this.onEvent = onEvent;
    this.onState = onState;
    this.controller = null;
    this.lastId = null;
    this.baseDelay = 1000;
  }

  start() {
    this.stop();
    const controller = new AbortController();
    this.controller = controller;
    this.run(controller.signal);
  }

  stop() {
    if (this.controller) this.controller.abort();
    this.controller = null;
  }

  async run(signal) {
    let delay = this.baseDelay;
    while (!signal.aborted) {
      try {
        const headers = { Accept: "text/event-stream", ...this.headers() };
        if (this.lastId !== null) headers["Last-Event-ID"] = this.lastId;
        const response = await fetch(this.url, { headers, signal, cache: "no-store" });
        if (!response.ok || !response.body) throw new Error("events: HTTP " + response.status);
        this.onState("live");
        delay = this.baseDelay;
        const parser = new SseParser(
          (msg) => {
            if (msg.id !== null) this.lastId = msg.id;
            let data = msg.data;
            try { data = JSON.parse(msg.data); } catch { /* keep the text */ }
            this.onEvent(msg.event, data, msg.id);
          },
          (ms) => { this.baseDelay = ms; delay = ms; },
        );
        const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
        for (;;) {
          const { value, done } = await reader.read();
          if (done) break;
          parser.push(value);
        }
      } catch {
        /* dropped or refused: reconnect below (an abort ends the loop) */
      }
      if (signal.aborted) break;
      this.onState("reconnecting");
      // exponential backoff with jitter, capped at 15 s
      await sleep(delay * (0.8 + 0.4 * Math.random()), signal);
      delay = Math.min(delay * 2, 15000);
    }
    this.onState("stopped");
  }
}
