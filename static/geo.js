// WGS84 ↔ ECEF ↔ local ENU (the tangent plane at the server's origin) with the exact ellipsoid
// formulas of the server (src/estimation/geodesy.rs: EPSG methods 9602 and 9836), and slippy-map
// tiles (Web Mercator) for the optional tile layer. No spherical shortcut: a sphere of radius a is
// 2 m off per km east at 52° N. Tested in tests/web_geo.rs against the server's conversion.

const A = 6378137.0; // WGS84 semi-major axis (m)
const F = 1 / 298.257223563; // WGS84 flattening
const E2 = F * (2 - F);
const R = A; // Web Mercator's sphere (tiles only)
const DEG = Math.PI / 180;

/** ECEF [X, Y, Z] (m) of latitude, longitude (degrees) and ellipsoidal height h (m). */
export function geodeticToEcef(lat, lon, h) {
  const sl = Math.sin(lat * DEG), cl = Math.cos(lat * DEG);
  const so = Math.sin(lon * DEG), co = Math.cos(lon * DEG);
  const nu = A / Math.sqrt(1 - E2 * sl * sl);
  return [(nu + h) * cl * co, (nu + h) * cl * so, (nu * (1 - E2) + h) * sl];
}

/** {lat, lon, alt} (degrees, m) of the ECEF point [X, Y, Z]. */
export function ecefToGeodetic([x, y, z]) {
  const lon = Math.atan2(y, x);
  const p = Math.hypot(x, y);
  let lat = Math.atan2(z, p * (1 - E2));
  for (let i = 0; i < 10; i++) {
    const s = Math.sin(lat);
    const nu = A / Math.sqrt(1 - E2 * s * s);
    const next = Math.atan2(z + E2 * nu * s, p);
    const done = Math.abs(next - lat) < 1e-14;
    lat = next;
    if (done) break;
  }
  const s = Math.sin(lat), c = Math.cos(lat);
  const alt = p * c + z * s - A * Math.sqrt(1 - E2 * s * s);
  return { lat: lat / DEG, lon: lon / DEG, alt };
}

// Rows: the east, north and up unit vectors at `o` in ECEF.
function axes(o) {
  const sl = Math.sin(o.lat * DEG), cl = Math.cos(o.lat * DEG);
  const so = Math.sin(o.lon * DEG), co = Math.cos(o.lon * DEG);
  return [[-so, co, 0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]];
}

/** ENU metres (x east, y north, z up; z defaults to 0) → {lat, lon, alt} around `origin` {lat, lon, alt}. */
export function enuToLatLon(origin, x, y, z = 0) {
  const o = geodeticToEcef(origin.lat, origin.lon, origin.alt || 0);
  const [e, n, u] = axes(origin);
  const p = [0, 1, 2].map((k) => o[k] + e[k] * x + n[k] * y + u[k] * z);
  return ecefToGeodetic(p);
}

/** {lat, lon, alt} → ENU metres [x, y, z] around `origin` (alt defaults to the origin's). */
export function latLonToEnu(origin, lat, lon, alt = origin.alt || 0) {
  const o = geodeticToEcef(origin.lat, origin.lon, origin.alt || 0);
  const p = geodeticToEcef(lat, lon, alt);
  const d = [p[0] - o[0], p[1] - o[1], p[2] - o[2]];
  return axes(origin).map((r) => r[0] * d[0] + r[1] * d[1] + r[2] * d[2]);
}

/**
 * The origin implied by one fix that carries both ENU and WGS84 coordinates (the server adds
 * `lat`/`lon`/`alt` beside `x`/`y`/`z` when it has an origin): the point whose ENU frame puts the
 * fix at (x, y, z), found by fixed-point iteration (the axes turn by distance / 6 400 km per step,
 * so a few steps reach a micrometre). Null when the fix has no usable lat/lon.
 */
export function originFromFix(f) {
  const ok = (v) => Number.isFinite(v);
  if (!ok(f.lat) || !ok(f.lon) || !ok(f.x) || !ok(f.y)) return null;
  const z = ok(f.z) ? f.z : 0;
  const p = geodeticToEcef(f.lat, f.lon, ok(f.alt) ? f.alt : 0);
  let o = { lat: f.lat, lon: f.lon, alt: (ok(f.alt) ? f.alt : 0) - z };
  for (let i = 0; i < 8; i++) {
    const [e, n, u] = axes(o);
    o = ecefToGeodetic([0, 1, 2].map((k) => p[k] - e[k] * f.x - n[k] * f.y - u[k] * z));
  }
  return o;
}

/** Fractional tile coordinates of {lat, lon} at zoom z. */
export function tileXY(lat, lon, z) {
  const n = 2 ** z;
  const x = ((lon + 180) / 360) * n;
  const s = Math.sin(lat * DEG);
  const y = (0.5 - Math.log((1 + s) / (1 - s)) / (4 * Math.PI)) * n;
  return [x, y];
}

/** {lat, lon} of the north-west corner of tile (x, y) at zoom z. */
export function tileCorner(x, y, z) {
  const n = 2 ** z;
  const lon = (x / n) * 360 - 180;
  const lat = Math.atan(Math.sinh(Math.PI * (1 - (2 * y) / n))) / DEG;
  return { lat, lon };
}

/** The zoom level whose tiles have about `mpp` metres per pixel at latitude `lat` (0..19). */
export function zoomFor(mpp, lat) {
  const z0 = (2 * Math.PI * R * Math.cos(lat * DEG)) / 256; // metres per pixel at zoom 0
  return Math.max(0, Math.min(19, Math.round(Math.log2(z0 / mpp))));
}

/** Fill a `{z}/{x}/{y}` URL template (also accepts `{s}` → `a`). */
export function tileUrl(template, z, x, y) {
  return template.replace('{z}', z).replace('{x}', x).replace('{y}', y).replace('{s}', 'a');
}
