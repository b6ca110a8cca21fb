// Talking to the swarmloc server (docs/API.md): fetches with the page's token, and the live
// WebSocket that reconnects by itself with exponential backoff.

const params = new URLSearchParams(window.location.search);

/** The token given as `?token=...` in the page URL, or null. */
export const token = params.get('token');

/** Base URL of the API: the page's own origin and path prefix (works behind a proxy prefix). */
function base() {
  const u = new URL(window.location.href);
  u.search = '';
  u.hash = '';
  if (!u.pathname.endsWith('/')) u.pathname = u.pathname.replace(/[^/]*$/, '');
  return u;
}

/** Absolute URL of API path `path` (no leading slash), e.g. `api/v1/nodes`. */
export function apiUrl(path) {
  return new URL(path, base()).toString();
}

/** GET a JSON document; throws an Error naming the path and status on failure. */
export async function getJson(path) {
  const headers = { Accept: 'application/json' };
  if (token) headers.Authorization = `Bearer ${token}`;
  const res = await fetch(apiUrl(path), { headers, cache: 'no-store' });
  if (!res.ok) {
    let detail = '';
    try {
      const body = await res.json();
      if (body && body.error) detail = `: ${body.error}`;
    } catch (_) { /* not JSON */ }
    throw new Error(`GET /${path} answered ${res.status}${detail}`);
  }
  return res.json();
}

/**
 * The live fix stream `/api/v1/live`. Calls `onFix(frame)` for every `{"type": "fix", ...}` frame
 * and `onState(state, detail)` with `connecting` / `open` / `closed` (waiting to retry).
 * Reconnects with exponential backoff (0.5 s doubling up to 10 s, reset once a connection has
 * stayed open) until `close()` is called.
 */
export class LiveStream {
  constructor(onFix, onState) {
    this.onFix = onFix;
    this.onState = onState;
    this.delay = 500;
    this.stopped = false;
    this.ws = null;
    this.timer = null;
    this.frames = 0;
    this.connect();
  }

  url() {
    const u = new URL(apiUrl('api/v1/live'));
    u.protocol = u.protocol === 'https:' ? 'wss:' : 'ws:';
    if (token) u.searchParams.set('token', token);
    return u.toString();
  }

  connect() {
    if (this.stopped) return;
    this.onState('connecting', '');
    let ws;
    try {
      ws = new WebSocket(this.url());
    } catch (e) {
      this.retry(String(e));
      return;
    }
    this.ws = ws;
    let opened = 0;
    ws.onopen = () => {
      opened = performance.now();
      this.onState('open', '');
    };
    ws.onmessage = (ev) => {
      let msg;
      try {
        msg = JSON.parse(ev.data);
      } catch (_) {
        return; // not ours to interpret
      }
      this.frames += 1;
      if (msg && msg.type === 'fix') this.onFix(msg);
    };
    ws.onclose = (ev) => {
      if (this.ws !== ws) return;
      this.ws = null;
      // A connection that stayed up for a while resets the backoff.
      if (opened && performance.now() - opened > 5000) this.delay = 500;
      this.retry(ev.code === 1008 ? 'refused (token?)' : `closed (${ev.code})`);
    };
    // Errors are followed by `close`, which schedules the retry.
    ws.onerror = () => {};
  }

  retry(why) {
    if (this.stopped) return;
    const wait = this.delay;
    this.delay = Math.min(this.delay * 2, 10000);
    this.onState('closed', `${why}; retrying in ${(wait / 1000).toFixed(1)} s`);
    this.timer = setTimeout(() => this.connect(), wait);
  }

  close() {
    this.stopped = true;
    clearTimeout(this.timer);
    if (this.ws) this.ws.close();
  }
}
