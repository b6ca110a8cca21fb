// The map: a canvas in the local ENU frame (x east, y north, metres) with grid, scale bar,
// zoom (wheel, about the cursor) and pan (drag); reference nodes, a trail and the 95 %
// uncertainty ellipse per UAV, the selected UAV's stored track and an optional tile layer.

import { enuToLatLon, latLonToEnu, tileCorner, tileUrl, tileXY, zoomFor } from './geo.js';

/** Seconds of travel a velocity arrow shows: it ends where the UAV is in that time at its speed. */
export const ARROW_SECONDS = 5;

/**
 * The horizontal displacement {dx, dy} (m, east and north) of the velocity arrow of `vel` =
 * [vx, vy, vz] (ENU m/s, the fix's `vel`), or null when the fix carries no velocity (the range
 * methods) or it is not finite.
 */
export function velocityArrow(vel) {
  if (!Array.isArray(vel) || vel.length !== 3 || !vel.every(Number.isFinite)) return null;
  return { dx: vel[0] * ARROW_SECONDS, dy: vel[1] * ARROW_SECONDS };
}

/** χ² quantile with 2 degrees of freedom at 95 %: the ellipse {d : dᵀ Σ⁻¹ d ≤ 5.991}. */
export const CHI2_2DOF_95 = 5.991;

/**
 * Semi-axes (m) and orientation (rad, from +x towards +y) of the 95 % ellipse of the horizontal
 * block [[sxx, sxy], [sxy, syy]] of `cov` = [sxx, syy, szz, sxy, sxz, syz]. Null when the block
 * is not a finite positive semi-definite matrix.
 */
export function ellipse95(cov) {
  if (!Array.isArray(cov) || cov.length < 4) return null;
  const [a, c, , b] = cov; // sxx, syy, _, sxy
  if (![a, b, c].every(Number.isFinite)) return null;
  const mean = (a + c) / 2;
  const r = Math.hypot((a - c) / 2, b);
  const l1 = mean + r;
  const l2 = Math.max(mean - r, 0);
  if (!(l1 >= 0)) return null;
  return {
    a: Math.sqrt(CHI2_2DOF_95 * l1),
    b: Math.sqrt(CHI2_2DOF_95 * l2),
    angle: 0.5 * Math.atan2(2 * b, a - c),
  };
}

/** A "nice" step (1, 2 or 5 × 10^k) of at least `raw`. */
function niceStep(raw) {
  const p = 10 ** Math.floor(Math.log10(raw));
  for (const m of [1, 2, 5, 10]) if (m * p >= raw) return m * p;
  return 10 * p;
}

function fmtLen(m) {
  if (m >= 1000) return `${+(m / 1000).toFixed(3)} km`;
  if (m >= 1) return `${+m.toFixed(2)} m`;
  return `${+(m * 100).toFixed(1)} cm`;
}

export class MapView {
  constructor(canvas, onPick) {
    this.canvas = canvas;
    this.ctx = canvas.getContext('2d');
    this.onPick = onPick;
    this.cx = 0; // ENU centre of the view (m)
    this.cy = 0;
    this.scale = 4; // pixels per metre
    this.fitted = false;
    this.tileCache = new Map();
    this.onTileLoad = null;
    this.installInput();
  }

  /** ENU metres → canvas CSS pixels. */
  toScreen(x, y) {
    return [this.w / 2 + (x - this.cx) * this.scale, this.h / 2 - (y - this.cy) * this.scale];
  }

  /** Canvas CSS pixels → ENU metres. */
  toWorld(sx, sy) {
    return [this.cx + (sx - this.w / 2) / this.scale, this.cy - (sy - this.h / 2) / this.scale];
  }

  installInput() {
    const c = this.canvas;
    c.addEventListener('wheel', (ev) => {
      ev.preventDefault();
      const rect = c.getBoundingClientRect();
      const sx = ev.clientX - rect.left;
      const sy = ev.clientY - rect.top;
      const [wx, wy] = this.toWorld(sx, sy);
      const k = Math.exp(-ev.deltaY * 0.0015);
      this.scale = Math.min(2000, Math.max(0.001, this.scale * k));
      // Keep the point under the cursor fixed.
      this.cx = wx - (sx - this.w / 2) / this.scale;
      this.cy = wy + (sy - this.h / 2) / this.scale;
      this.fitted = true;
      this.dirty = true;
    }, { passive: false });
    let drag = null;
    c.addEventListener('pointerdown', (ev) => {
      drag = { x: ev.clientX, y: ev.clientY, cx: this.cx, cy: this.cy, moved: false };
      c.setPointerCapture(ev.pointerId);
    });
    c.addEventListener('pointermove', (ev) => {
      if (!drag) return;
      const dx = ev.clientX - drag.x;
      const dy = ev.clientY - drag.y;
      if (Math.abs(dx) + Math.abs(dy) > 3) {
        drag.moved = true;
        c.classList.add('dragging');
      }
      this.cx = drag.cx - dx / this.scale;
      this.cy = drag.cy + dy / this.scale;
      this.dirty = true;
    });
    c.addEventListener('pointerup', (ev) => {
      const wasClick = drag && !drag.moved;
      drag = null;
      c.classList.remove('dragging');
      if (wasClick) {
        const rect = c.getBoundingClientRect();
        this.pick(ev.clientX - rect.left, ev.clientY - rect.top);
      }
    });
  }

  /** Select the UAV marker nearest to (sx, sy) within 14 px. */
  pick(sx, sy) {
    let best = null;
    let bestD = 14;
    for (const u of this.lastUavs || []) {
      const [px, py] = this.toScreen(u.fix.x, u.fix.y);
      const d = Math.hypot(px - sx, py - sy);
      if (d < bestD) {
        bestD = d;
        best = u.uav;
      }
    }
    if (best) this.onPick(best);
  }

  /** Centre and scale the view on the given ENU points (with a margin). */
  fit(points) {
    if (points.length === 0) return;
    let x0 = Infinity; let x1 = -Infinity; let y0 = Infinity; let y1 = -Infinity;
    for (const [x, y] of points) {
      x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y);
    }
    this.resize();
    this.cx = (x0 + x1) / 2;
    this.cy = (y0 + y1) / 2;
    this.scale = 0.8 * Math.min(this.w / Math.max(x1 - x0, 10), this.h / Math.max(y1 - y0, 10));
    this.fitted = true;
    this.dirty = true;
  }

  resize() {
    const dpr = window.devicePixelRatio || 1;
    const rect = this.canvas.getBoundingClientRect();
    this.w = Math.max(1, rect.width);
    this.h = Math.max(1, rect.height);
    const pw = Math.round(this.w * dpr);
    const ph = Math.round(this.h * dpr);
    if (this.canvas.width !== pw || this.canvas.height !== ph) {
      this.canvas.width = pw;
      this.canvas.height = ph;
    }
    this.ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  }

  /** Redraw everything from `s` (the page state of app.js). */
  draw(s) {
    this.resize();
    const g = this.ctx;
    g.fillStyle = '#0c1117';
    g.fillRect(0, 0, this.w, this.h);
    if (s.tiles.on && s.origin && s.tiles.url) this.drawTiles(s);
    this.drawGrid();
    this.drawNodes(s.nodes);
    const uavs = [...s.uavs.values()].filter((u) => u.fix);
    this.lastUavs = uavs;
    for (const u of uavs) this.drawTrail(u.trail, u.color, 1.5, 0.55);
    if (s.selected && s.track.length > 1) {
      const u = s.uavs.get(s.selected);
      this.drawFadingTrack(s.track, u ? u.color : '#fff');
    }
    // The selected UAV last, so that it is on top and its label is placed first.
    const order = [...uavs].sort((a, b) => (a.uav === s.selected) - (b.uav === s.selected));
    for (const u of order) this.drawUav(u, u.uav === s.selected);
    this.drawLabels(order.reverse(), s.selected);
    this.drawScaleBar();
  }

  // The stored track of the selected UAV, fading from transparent (oldest) to the live trail's
  // strength (newest), so that ten minutes of it do not hide the other UAVs.
  drawFadingTrack(points, color) {
    const chunks = 12;
    const n = points.length;
    for (let c = 0; c < chunks; c++) {
      const a = Math.floor((c * (n - 1)) / chunks);
      const b = Math.floor(((c + 1) * (n - 1)) / chunks);
      if (b <= a) continue;
      this.drawTrail(points.slice(a, b + 1), color, 2, 0.08 + (0.62 * (c + 1)) / chunks);
    }
  }

  // UAV names beside their markers, each at the first of four places that does not overlap a
  // name already placed (the selected UAV's first); a name with no free place is left out
  // (the list still names it).
  drawLabels(uavs, selected) {
    const g = this.ctx;
    const placed = [];
    this.labelBoxes = [];
    for (const u of uavs) {
      const [sx, sy] = this.toScreen(u.fix.x, u.fix.y);
      const sel = u.uav === selected;
      g.font = sel ? 'bold 12px system-ui, sans-serif' : '11px system-ui, sans-serif';
      const w = g.measureText(u.uav).width;
      const h = 12;
      const spots = [[sx + 9, sy - 7], [sx + 9, sy + 16], [sx - 9 - w, sy - 7], [sx - 9 - w, sy + 16]];
      const free = spots.find(([x, y]) => !placed.some((p) => x < p.x + p.w && x + w > p.x && y - h < p.y && y > p.y - p.h));
      const spot = free || (sel ? spots[0] : null);
      if (!spot) continue;
      placed.push({ x: spot[0], y: spot[1], w, h });
      this.labelBoxes.push({ uav: u.uav, x: spot[0], y: spot[1] - h, w, h });
      g.fillStyle = '#e8eef5';
      g.fillText(u.uav, spot[0], spot[1]);
    }
  }

  drawGrid() {
    const g = this.ctx;
    const step = niceStep(80 / this.scale);
    const [wx0, wy1] = this.toWorld(0, 0);
    const [wx1, wy0] = this.toWorld(this.w, this.h);
    g.lineWidth = 1;
    g.font = '10px system-ui, sans-serif';
    g.fillStyle = '#5b6b7e';
    for (let x = Math.ceil(wx0 / step) * step; x <= wx1; x += step) {
      const [sx] = this.toScreen(x, 0);
      g.strokeStyle = Math.abs(x) < step / 2 ? '#3b4b5e' : '#1c2632';
      g.beginPath(); g.moveTo(Math.round(sx) + 0.5, 0); g.lineTo(Math.round(sx) + 0.5, this.h); g.stroke();
      g.fillText(`${+x.toFixed(6)}`, sx + 3, this.h - 4);
    }
    for (let y = Math.ceil(wy0 / step) * step; y <= wy1; y += step) {
      const [, sy] = this.toScreen(0, y);
      g.strokeStyle = Math.abs(y) < step / 2 ? '#3b4b5e' : '#1c2632';
      g.beginPath(); g.moveTo(0, Math.round(sy) + 0.5); g.lineTo(this.w, Math.round(sy) + 0.5); g.stroke();
      g.fillText(`${+y.toFixed(6)}`, 3, sy - 3);
    }
    g.fillStyle = '#8796a8';
    g.fillText('N ↑  E →  (m, local ENU)', this.w - 150, 14);
  }

  drawScaleBar() {
    const g = this.ctx;
    const len = niceStep(120 / this.scale);
    const px = len * this.scale;
    const x = 16;
    const y = this.h - 24;
    g.strokeStyle = '#dbe3ec';
    g.fillStyle = '#dbe3ec';
    g.lineWidth = 2;
    g.beginPath();
    g.moveTo(x, y - 5); g.lineTo(x, y); g.lineTo(x + px, y); g.lineTo(x + px, y - 5);
    g.stroke();
    g.font = '11px system-ui, sans-serif';
    g.fillText(fmtLen(len), x + px / 2 - 14, y - 7);
  }

  drawNodes(nodes) {
    const g = this.ctx;
    g.font = '11px system-ui, sans-serif';
    for (const n of nodes.values()) {
      if (!Number.isFinite(n.x) || !Number.isFinite(n.y)) continue;
      const [sx, sy] = this.toScreen(n.x, n.y);
      g.fillStyle = n.moving ? '#f5b84b' : '#c9d4e0';
      g.strokeStyle = '#0c1117';
      g.lineWidth = 1.5;
      g.beginPath();
      g.moveTo(sx, sy - 8); g.lineTo(sx + 7, sy + 5); g.lineTo(sx - 7, sy + 5); g.closePath();
      g.fill(); g.stroke();
      g.fillStyle = '#aab6c4';
      g.fillText(n.node, sx + 9, sy + 4);
    }
  }

  drawTrail(points, color, width, alpha) {
    if (points.length < 2) return;
    const g = this.ctx;
    g.save();
    g.globalAlpha = alpha;
    g.strokeStyle = color;
    g.lineWidth = width;
    g.lineJoin = 'round';
    g.beginPath();
    points.forEach((p, i) => {
      const [sx, sy] = this.toScreen(p.x, p.y);
      if (i === 0) g.moveTo(sx, sy); else g.lineTo(sx, sy);
    });
    g.stroke();
    g.restore();
  }

  drawUav(u, selected) {
    const g = this.ctx;
    const f = u.fix;
    const [sx, sy] = this.toScreen(f.x, f.y);
    const e = ellipse95(f.cov);
    if (e) {
      g.save();
      g.strokeStyle = u.color;
      g.fillStyle = u.color;
      g.globalAlpha = 0.18;
      g.beginPath();
      // Screen y points down: the angle from +x towards +y (north) is negated.
      g.ellipse(sx, sy, Math.max(e.a * this.scale, 0.5), Math.max(e.b * this.scale, 0.5), -e.angle, 0, 2 * Math.PI);
      g.fill();
      g.globalAlpha = 0.8;
      g.lineWidth = 1;
      g.stroke();
      g.restore();
    }
    const arrow = velocityArrow(f.vel);
    if (arrow) {
      const [ex, ey] = this.toScreen(f.x + arrow.dx, f.y + arrow.dy);
      const len = Math.hypot(ex - sx, ey - sy);
      if (len >= 2) {
        const ux = (ex - sx) / len, uy = (ey - sy) / len;
        const h = Math.min(8, len / 2);
        g.save();
        g.strokeStyle = u.color;
        g.fillStyle = u.color;
        g.lineWidth = 2;
        g.beginPath(); g.moveTo(sx, sy); g.lineTo(ex, ey); g.stroke();
        g.beginPath();
        g.moveTo(ex, ey);
        g.lineTo(ex - h * ux + 0.5 * h * uy, ey - h * uy - 0.5 * h * ux);
        g.lineTo(ex - h * ux - 0.5 * h * uy, ey - h * uy + 0.5 * h * ux);
        g.closePath(); g.fill();
        g.restore();
      }
    }
    g.fillStyle = u.color;
    g.strokeStyle = selected ? '#ffffff' : '#0c1117';
    g.lineWidth = selected ? 2.5 : 1.5;
    g.beginPath();
    g.arc(sx, sy, selected ? 7 : 5.5, 0, 2 * Math.PI);
    g.fill(); g.stroke();
  }

  drawTiles(s) {
    const g = this.ctx;
    const o = s.origin;
    const z = zoomFor(1 / this.scale, o.lat);
    const [wx0, wy1] = this.toWorld(0, 0);
    const [wx1, wy0] = this.toWorld(this.w, this.h);
    const nw = enuToLatLon(o, wx0, wy1);
    const se = enuToLatLon(o, wx1, wy0);
    const [tx0, ty0] = tileXY(nw.lat, nw.lon, z).map(Math.floor);
    const [tx1, ty1] = tileXY(se.lat, se.lon, z).map(Math.floor);
    if ((tx1 - tx0 + 1) * (ty1 - ty0 + 1) > 200) return; // a zoom the tiles cannot serve
    g.save();
    g.globalAlpha = s.tiles.opacity;
    for (let tx = tx0; tx <= tx1; tx++) {
      for (let ty = ty0; ty <= ty1; ty++) {
        const img = this.tile(s.tiles.url, z, tx, ty);
        if (!img.complete || img.naturalWidth === 0) continue;
        const a = tileCorner(tx, ty, z);
        const b = tileCorner(tx + 1, ty + 1, z);
        const [ax, ay] = this.toScreen(...latLonToEnu(o, a.lat, a.lon));
        const [bx, by] = this.toScreen(...latLonToEnu(o, b.lat, b.lon));
        g.drawImage(img, ax, ay, bx - ax, by - ay);
      }
    }
    g.restore();
  }

  tile(template, z, x, y) {
    const url = tileUrl(template, z, x, y);
    let img = this.tileCache.get(url);
    if (!img) {
      if (this.tileCache.size > 500) this.tileCache.clear();
      img = new Image();
      img.onload = () => { this.dirty = true; };
      img.src = url;
      this.tileCache.set(url, img);
    }
    return img;
  }
}
