// Altitude over time of the selected UAV: a small line plot with labelled axes, drawn on a canvas.

function niceStep(raw) {
  const p = 10 ** Math.floor(Math.log10(raw));
  for (const m of [1, 2, 5, 10]) if (m * p >= raw) return m * p;
  return 10 * p;
}

/**
 * Draw z(t) of `points` ([{t, z}], time-ordered) on `canvas`, with ±2σ of z shaded where the
 * points carry `szz`. Time runs to the newest point (labelled as seconds before it).
 */
export function drawAltitude(canvas, points, color) {
  const dpr = window.devicePixelRatio || 1;
  const rect = canvas.getBoundingClientRect();
  const w = Math.max(1, rect.width);
  const h = Math.max(1, rect.height);
  canvas.width = Math.round(w * dpr);
  canvas.height = Math.round(h * dpr);
  const g = canvas.getContext('2d');
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.fillStyle = '#0c1117';
  g.fillRect(0, 0, w, h);
  g.font = '10px system-ui, sans-serif';
  canvas.dataset.points = String(points.length);
  if (points.length < 2) {
    g.fillStyle = '#8796a8';
    g.fillText(points.length ? 'one fix so far' : 'no stored fixes yet', 10, h / 2);
    return;
  }
  const L = 40; const R = 8; const T = 8; const B = 18;
  const t1 = points[points.length - 1].t;
  const t0 = points[0].t;
  let z0 = Infinity; let z1 = -Infinity;
  for (const p of points) {
    const s = Number.isFinite(p.szz) && p.szz > 0 ? 2 * Math.sqrt(p.szz) : 0;
    z0 = Math.min(z0, p.z - s);
    z1 = Math.max(z1, p.z + s);
  }
  if (z1 - z0 < 1) { z0 -= 0.5; z1 += 0.5; }
  const dt = Math.max(t1 - t0, 1e-3);
  const X = (t) => L + ((t - t0) / dt) * (w - L - R);
  const Y = (z) => T + (1 - (z - z0) / (z1 - z0)) * (h - T - B);
  // Axes and ticks.
  g.strokeStyle = '#2a3644';
  g.fillStyle = '#8796a8';
  g.lineWidth = 1;
  const zs = niceStep((z1 - z0) / 4);
  for (let z = Math.ceil(z0 / zs) * zs; z <= z1; z += zs) {
    g.beginPath(); g.moveTo(L, Y(z)); g.lineTo(w - R, Y(z)); g.stroke();
    g.fillText(`${+z.toFixed(2)} m`, 2, Y(z) + 3);
  }
  const ts = niceStep(dt / 5);
  for (let a = 0; a <= dt; a += ts) {
    const x = X(t1 - a);
    g.beginPath(); g.moveTo(x, T); g.lineTo(x, h - B); g.stroke();
    g.fillText(a === 0 ? 'now' : `-${+a.toFixed(1)} s`, x - 10, h - 5);
  }
  // ±2σ band.
  g.fillStyle = color;
  g.globalAlpha = 0.15;
  g.beginPath();
  points.forEach((p, i) => {
    const s = Number.isFinite(p.szz) && p.szz > 0 ? 2 * Math.sqrt(p.szz) : 0;
    if (i === 0) g.moveTo(X(p.t), Y(p.z + s)); else g.lineTo(X(p.t), Y(p.z + s));
  });
  for (let i = points.length - 1; i >= 0; i--) {
    const p = points[i];
    const s = Number.isFinite(p.szz) && p.szz > 0 ? 2 * Math.sqrt(p.szz) : 0;
    g.lineTo(X(p.t), Y(p.z - s));
  }
  g.closePath();
  g.fill();
  g.globalAlpha = 1;
  g.strokeStyle = color;
  g.lineWidth = 1.5;
  g.beginPath();
  points.forEach((p, i) => {
    if (i === 0) g.moveTo(X(p.t), Y(p.z)); else g.lineTo(X(p.t), Y(p.z));
  });
  g.stroke();
}
