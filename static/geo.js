// WGS84 ↔ local ENU (tangent plane at the origin) and slippy-map tiles (Web Mercator), for the
// optional tile layer. The tangent-plane approximation is exact to a few centimetres over the
// few kilometres a swarm covers, far below a tile pixel.

const R = 6378137.0; // WGS84 equatorial radius (m)
const DEG = Math.PI / 180;

/** ENU metres (x east, y north) → {lat, lon} in degrees, around `origin` {lat, lon}. */
export function enuToLatLon(origin, x, y) {
  return {
    lat: origin.lat + (y / R) / DEG,
    lon: origin.lon + (x / (R * Math.cos(origin.lat * DEG))) / DEG,
  };
}

/** {lat, lon} → ENU metres [x, y] around `origin`. */
export function latLonToEnu(origin, lat, lon) {
  return [
    (lon - origin.lon) * DEG * R * Math.cos(origin.lat * DEG),
    (lat - origin.lat) * DEG * R,
  ];
}

/**
 * The origin implied by one fix that carries both ENU and WGS84 coordinates (the server adds
 * `lat`/`lon` beside `x`/`y` when it has an origin): invert the tangent-plane map. Null when the
 * fix has no usable lat/lon.
 */
export function originFromFix(f) {
  if (!Number.isFinite(f.lat) || !Number.isFinite(f.lon) || !Number.isFinite(f.x) || !Number.isFinite(f.y)) {
    return null;
  }
  const lat = f.lat - (f.y / R) / DEG;
  const lon = f.lon - (f.x / (R * Math.cos(lat * DEG))) / DEG;
  return { lat, lon };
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
