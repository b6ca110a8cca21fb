// The page: state fed by the API (nodes every few seconds, fixes from the live stream, the
// selected UAV's stored track), mirrored into DOM lists whose rows carry data attributes
// (`data-uav`, `data-node`, positions) so the canvas content can be checked from outside.

import { getJson, LiveStream } from './api.js';
import { ellipse95, MapView, velocityArrow } from './map.js';
import { originFromFix } from './geo.js';
import { drawAltitude } from './plot.js';

const TRAIL_SECONDS = 120;
const TRAIL_MAX = 1200;
const TRACK_WINDOW_S = 600;
const NODE_REFRESH_MS = 3000;
const TRACK_REFRESH_MS = 5000;
const PALETTE = ['#5aa9ef', '#3ecf8e', '#ef7a5a', '#c58af5', '#f5d24b', '#4be0e0', '#f58ac5', '#9fd65a',
  '#ff9f40', '#7f8cff'];

const $ = (id) => document.getElementById(id);

const state = {
  nodes: new Map(), // node id → record of GET /api/v1/nodes
  uavs: new Map(), // uav id → { uav, color, fix, trail: [{t, x, y, z}] }
  selected: null,
  track: [], // [{t, x, y, z, szz}] of the selected UAV
  origin: null, // {lat, lon} when the server has a WGS84 origin
  tiles: { on: false, url: '', opacity: 0.6 },
  userMoved: false,
};

const map = new MapView($('map'), (uav) => select(uav));
map.canvas.addEventListener('wheel', () => { state.userMoved = true; });
map.canvas.addEventListener('pointermove', (ev) => { if (ev.buttons) state.userMoved = true; });

// ---- fixes ---------------------------------------------------------------------------------

function uavRecord(id) {
  let u = state.uavs.get(id);
  if (!u) {
    u = { uav: id, color: PALETTE[state.uavs.size % PALETTE.length], fix: null, trail: [], status: null };
    state.uavs.set(id, u);
  }
  return u;
}

// Every UAV's status (fix given or why not), every NODE_REFRESH_MS, also for UAVs never fixed.
async function refreshStatus() {
  try {
    const list = await getJson('api/v1/uavs?all=true');
    if (!Array.isArray(list)) return;
    for (const e of list) {
      if (!e || typeof e.uav !== 'string' || !e.status) continue;
      uavRecord(e.uav).status = e.status;
      if (validFix(e)) applyFix(e);
    }
  } catch (_) {
    // The live stream's state shows connection trouble; the status simply stays as it was.
  }
}

function validFix(f) {
  return f && typeof f.uav === 'string' && [f.t, f.x, f.y, f.z].every(Number.isFinite);
}

function applyFix(f) {
  if (!validFix(f)) return;
  const u = uavRecord(f.uav);
  const isNew = !u.fix;
  if (u.fix && f.t < u.fix.t) return; // out of order: keep the newest
  u.fix = f;
  u.trail.push({ t: f.t, x: f.x, y: f.y, z: f.z });
  const cutoff = f.t - TRAIL_SECONDS;
  while (u.trail.length > TRAIL_MAX || (u.trail.length && u.trail[0].t < cutoff)) u.trail.shift();
  if (f.uav === state.selected) {
    const last = state.track[state.track.length - 1];
    if (!last || f.t > last.t) state.track.push(trackPoint(f));
    trackDirty = true;
  }
  if (!state.origin) {
    const o = originFromFix(f);
    if (o) setOrigin(o);
  }
  if (isNew) autoFit();
  map.dirty = true;
}

// ---- nodes ---------------------------------------------------------------------------------

async function refreshNodes() {
  try {
    const list = await getJson('api/v1/nodes');
    if (!Array.isArray(list)) throw new Error('GET /api/v1/nodes did not answer a list');
    const seen = new Set();
    let added = false;
    for (const n of list) {
      if (!n || typeof n.node !== 'string') continue;
      seen.add(n.node);
      if (!state.nodes.has(n.node)) added = true;
      state.nodes.set(n.node, { ...n, moving: n.moving === true || !Number.isFinite(n.x), polled_at: Date.now() / 1000 });
      if (!state.origin) {
        const o = originFromFix(n);
        if (o) setOrigin(o);
      }
    }
    for (const id of [...state.nodes.keys()]) if (!seen.has(id)) state.nodes.delete(id);
    $('nodes-error').hidden = true;
    if (added) autoFit();
    renderNodes();
    map.dirty = true;
  } catch (e) {
    $('nodes-error').hidden = false;
    $('nodes-error').textContent = String(e.message || e);
  }
}

function fmt(v, digits) {
  return Number.isFinite(v) ? v.toFixed(digits) : '—';
}

function fmtAge(s) {
  if (!Number.isFinite(s)) return '—';
  if (s < 0) s = 0;
  if (s < 60) return `${s.toFixed(1)} s`;
  if (s < 3600) return `${(s / 60).toFixed(1)} min`;
  return `${(s / 3600).toFixed(1)} h`;
}

// A declared P0/γ as declared; an undeclared one as the default filter's estimate ± σ (the prior's
// wide σ until a GPS period calibrates it), marked "est.".
function channelCell(declared, est, key, sigmaKey, digits) {
  if (Number.isFinite(declared)) return fmt(declared, digits);
  if (!est || !Number.isFinite(est[key])) return '—';
  return `est. ${fmt(est[key], digits)} ± ${fmt(est[sigmaKey], digits)}`;
}

function renderNodes() {
  const body = $('node-list');
  const now = Date.now() / 1000;
  const rows = [];
  for (const n of [...state.nodes.values()].sort((a, b) => a.node.localeCompare(b.node))) {
    const tr = document.createElement('tr');
    tr.dataset.node = n.node;
    tr.dataset.x = String(n.x ?? '');
    tr.dataset.y = String(n.y ?? '');
    tr.dataset.z = String(n.z ?? '');
    // As of the last poll while that is recent (a node heard 38 times a second is not 2 s old
    // just because the list is polled every 3 s); counting on from it once polls stop.
    const polledAge = (n.polled_at ?? now) - n.last_heard_t;
    const sincePoll = now - (n.polled_at ?? now);
    const age = !Number.isFinite(n.last_heard_t) ? NaN
      : sincePoll <= 2 * NODE_REFRESH_MS / 1000 ? polledAge : polledAge + sincePoll;
    const pos = Number.isFinite(n.x) ? `${fmt(n.x, 1)}, ${fmt(n.y, 1)}, ${fmt(n.z, 1)}` : 'moving';
    const cells = [
      n.moving ? `${n.node} (moving)` : n.node, pos,
      Number.isFinite(age) ? fmtAge(age) : 'never',
      fmt(n.reports_per_s, 1), channelCell(n.p0_dbm, n.channel_estimate, 'p0_dbm', 'p0_sigma_db', 1),
      channelCell(n.gamma, n.channel_estimate, 'gamma', 'gamma_sigma', 2),
    ];
    for (const c of cells) {
      const td = document.createElement('td');
      td.textContent = c;
      tr.appendChild(td);
    }
    if (!Number.isFinite(age) || age > 30) tr.children[2].className = 'dead';
    else if (age > 5) tr.children[2].className = 'stale';
    rows.push(tr);
  }
  body.replaceChildren(...rows);
  $('node-count').textContent = String(rows.length);
  $('node-count').dataset.count = String(rows.length);
}

// ---- UAV list ------------------------------------------------------------------------------

const rowsByUav = new Map();

function renderUavs() {
  const body = $('uav-list');
  const now = Date.now() / 1000;
  const ids = [...state.uavs.keys()].sort((a, b) => a.localeCompare(b, undefined, { numeric: true }));
  let order = false;
  for (const id of ids) {
    const u = state.uavs.get(id);
    if (!u.fix && !u.status) continue;
    let tr = rowsByUav.get(id);
    if (!tr) {
      tr = document.createElement('tr');
      tr.dataset.uav = id;
      for (let i = 0; i < 5; i++) tr.appendChild(document.createElement('td'));
      tr.addEventListener('click', () => select(id));
      rowsByUav.set(id, tr);
      order = true;
    }
    const f = u.fix;
    const st = u.status;
    // No fix now: say why (the last position, if any, stays on the map as it was).
    const noFix = st && st.fix === false && (!f || st.t > f.t) ? String(st.detail ?? st.reason ?? 'no fix') : '';
    tr.dataset.nofix = noFix;
    if (!f) {
      tr.dataset.fixless = 'true';
      tr.children[0].replaceChildren(id);
      tr.children[1].textContent = `no fix: ${noFix}`;
      tr.children[1].className = 'dead';
      for (const i of [2, 3, 4]) tr.children[i].textContent = '—';
      continue;
    }
    delete tr.dataset.fixless;
    const [sx, sy] = map.toScreen(f.x, f.y);
    Object.assign(tr.dataset, {
      x: String(f.x), y: String(f.y), z: String(f.z), t: String(f.t), method: String(f.method ?? ''),
      sx: sx.toFixed(1), sy: sy.toFixed(1),
    });
    const e = ellipse95(f.cov);
    const age = now - f.t;
    tr.children[0].innerHTML = '';
    const sw = document.createElement('span');
    sw.className = 'swatch';
    sw.style.background = u.color;
    tr.children[0].append(sw, id);
    // The velocity of the methods that estimate it (tight): its horizontal speed, drawn as the arrow.
    const arrow = velocityArrow(f.vel);
    tr.dataset.speed = arrow ? String(Math.hypot(f.vel[0], f.vel[1])) : '';
    tr.children[1].textContent = `${fmt(f.x, 1)}, ${fmt(f.y, 1)}, ${fmt(f.z, 1)}`
      + (arrow ? ` · ${fmt(Math.hypot(f.vel[0], f.vel[1]), 1)} m/s` : '');
    tr.children[1].className = noFix ? 'stale' : '';
    tr.children[1].title = noFix ? `no fix now: ${noFix}` : '';
    tr.children[2].textContent = e ? `${fmt(e.a, 1)} × ${fmt(e.b, 1)}` : '—';
    // The server's whiteness check (status.innovations_correlated, docs/METHOD.md "Checking the
    // noise model"): the noise model misses shadowing; the ellipse is already widened for it.
    const rho = st && Number.isFinite(st.innovation_rho1) ? st.innovation_rho1 : NaN;
    const understated = Boolean(st && st.innovations_correlated);
    tr.children[2].className = understated ? 'stale' : '';
    tr.children[2].dataset.understated = String(understated);
    tr.children[2].title = understated
      ? `the filter's innovations are correlated (ρ1 = ${rho.toFixed(2)}): shadowing its noise model misses; widened for it, treat with care`
      : '';
    if (understated) tr.children[2].textContent += ' ⚠';
    tr.children[3].textContent = String(f.method ?? '—');
    tr.children[4].textContent = fmtAge(age);
    tr.children[4].className = age > 10 ? 'dead' : age > 2 ? 'stale' : '';
    tr.classList.toggle('selected', id === state.selected);
  }
  if (order) body.replaceChildren(...ids.map((id) => rowsByUav.get(id)).filter(Boolean));
  $('uav-count').textContent = String(rowsByUav.size);
  $('uav-count').dataset.count = String(rowsByUav.size);
}

// ---- selection, track and altitude ---------------------------------------------------------

let trackDirty = false;
let trackTimer = null;

function trackPoint(f) {
  return { t: f.t, x: f.x, y: f.y, z: f.z, szz: Array.isArray(f.cov) ? f.cov[2] : NaN };
}

function select(uav) {
  state.selected = uav;
  state.track = [];
  $('selected').hidden = false;
  $('selected').dataset.uav = uav;
  $('sel-name').textContent = uav;
  $('track-info').textContent = 'loading…';
  clearInterval(trackTimer);
  loadTrack(uav);
  trackTimer = setInterval(() => loadTrack(uav), TRACK_REFRESH_MS);
  renderUavs();
  map.dirty = true;
}

async function loadTrack(uav) {
  const from = Date.now() / 1000 - TRACK_WINDOW_S;
  const path = `api/v1/uavs/${encodeURIComponent(uav)}/track?from=${from.toFixed(3)}&format=json`;
  try {
    const body = await getJson(path);
    if (state.selected !== uav) return;
    const list = Array.isArray(body) ? body : (body && (body.fixes || body.track)) || [];
    const pts = list.filter((f) => [f.t, f.x, f.y, f.z].every(Number.isFinite)).map(trackPoint);
    pts.sort((a, b) => a.t - b.t);
    // Keep live points newer than the stored ones (they may not be committed yet).
    const lastStored = pts.length ? pts[pts.length - 1].t : -Infinity;
    for (const p of state.track) if (p.t > lastStored) pts.push(p);
    state.track = pts;
    $('track-info').dataset.loaded = 'true';
    trackDirty = true;
    map.dirty = true;
  } catch (e) {
    if (state.selected === uav) $('track-info').textContent = String(e.message || e);
  }
}

function renderTrack() {
  if (!state.selected || !trackDirty) return;
  trackDirty = false;
  const u = state.uavs.get(state.selected);
  const n = state.track.length;
  $('track-info').dataset.points = String(n);
  if ($('track-info').dataset.loaded) {
    const span = n > 1 ? state.track[n - 1].t - state.track[0].t : 0;
    $('track-info').textContent = `${n} fixes over ${span.toFixed(0)} s`;
  }
  drawAltitude($('alt-plot'), state.track, u ? u.color : '#5aa9ef');
}

// ---- view ----------------------------------------------------------------------------------

function allPoints() {
  const pts = [];
  for (const n of state.nodes.values()) if (Number.isFinite(n.x) && Number.isFinite(n.y)) pts.push([n.x, n.y]);
  for (const u of state.uavs.values()) if (u.fix) pts.push([u.fix.x, u.fix.y]);
  return pts;
}

function autoFit() {
  if (!state.userMoved) map.fit(allPoints());
}

$('fit').addEventListener('click', () => {
  state.userMoved = false;
  map.fit(allPoints());
});

function setOrigin(o) {
  state.origin = o;
  const p = $('tiles-origin');
  p.dataset.origin = `${o.lat},${o.lon}`;
  p.textContent = `Origin ${o.lat.toFixed(6)}°, ${o.lon.toFixed(6)}° (from the server's fixes).`;
}

function loadTileSettings() {
  try {
    const saved = JSON.parse(localStorage.getItem('swarmloc.tiles') || '{}');
    if (typeof saved.url === 'string') state.tiles.url = saved.url;
    if (Number.isFinite(saved.opacity)) state.tiles.opacity = saved.opacity;
  } catch (_) { /* no saved settings */ }
  $('tiles-url').value = state.tiles.url;
  $('tiles-opacity').value = String(state.tiles.opacity);
  const sync = () => {
    state.tiles.url = $('tiles-url').value.trim();
    state.tiles.on = $('tiles-on').checked;
    state.tiles.opacity = Number($('tiles-opacity').value);
    try {
      localStorage.setItem('swarmloc.tiles', JSON.stringify({ url: state.tiles.url, opacity: state.tiles.opacity }));
    } catch (_) { /* storage disabled */ }
    map.dirty = true;
  };
  for (const id of ['tiles-url', 'tiles-on', 'tiles-opacity']) $(id).addEventListener('input', sync);
}

function setConn(st, detail) {
  const el = $('conn');
  el.dataset.state = st;
  el.textContent = st === 'open' ? 'live' : st === 'connecting' ? 'connecting…' : `offline — ${detail}`;
}

function frame() {
  const u = state.selected && state.uavs.get(state.selected);
  if ($('follow').checked && u && u.fix) {
    map.cx = u.fix.x;
    map.cy = u.fix.y;
    map.dirty = true;
  }
  if (map.dirty) {
    map.dirty = false;
    map.draw(state);
  }
  renderTrack();
  requestAnimationFrame(frame);
}

async function start() {
  loadTileSettings();
  window.addEventListener('resize', () => { map.dirty = true; trackDirty = true; });
  try {
    const latest = await getJson('api/v1/uavs');
    if (Array.isArray(latest)) for (const f of latest) applyFix(f);
  } catch (e) {
    setConn('closed', String(e.message || e));
  }
  refreshNodes();
  setInterval(refreshNodes, NODE_REFRESH_MS);
  refreshStatus();
  setInterval(refreshStatus, NODE_REFRESH_MS);
  setInterval(() => {
    renderUavs();
    renderNodes();
    $('clock').textContent = new Date().toISOString().slice(11, 19) + ' UTC';
  }, 500);
  window.swarmlocLive = new LiveStream(applyFix, setConn);
  window.swarmlocMap = map; // for the browser test (label placement)
  map.dirty = true;
  requestAnimationFrame(frame);
}

start();
