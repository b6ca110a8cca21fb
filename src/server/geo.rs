//! Local ENU metres → WGS84 latitude, longitude, ellipsoidal altitude, for servers configured with
//! an origin (`--origin lat,lon,alt`). Exact conversion through ECEF (WGS84 ellipsoid), with
//! Bowring's iteration back to geodetic coordinates; no approximation of a flat earth.

use crate::model::Origin;

const A: f64 = 6_378_137.0;
const F: f64 = 1.0 / 298.257_223_563;
const E2: f64 = F * (2.0 - F);

fn to_ecef(lat: f64, lon: f64, alt: f64) -> [f64; 3] {
    let (sl, cl) = lat.to_radians().sin_cos();
    let (so, co) = lon.to_radians().sin_cos();
    let n = A / (1.0 - E2 * sl * sl).sqrt();
    [(n + alt) * cl * co, (n + alt) * cl * so, (n * (1.0 - E2) + alt) * sl]
}

/// WGS84 (lat °, lon °, alt m) of the ENU point `enu` (m) in the frame of `origin`.
pub fn enu_to_wgs84(origin: &Origin, enu: [f64; 3]) -> (f64, f64, f64) {
    let [e, n, u] = enu;
    let (sl, cl) = origin.lat.to_radians().sin_cos();
    let (so, co) = origin.lon.to_radians().sin_cos();
    let o = to_ecef(origin.lat, origin.lon, origin.alt);
    let x = o[0] - so * e - sl * co * n + cl * co * u;
    let y = o[1] + co * e - sl * so * n + cl * so * u;
    let z = o[2] + cl * n + sl * u;
    let lon = y.atan2(x);
    let p = x.hypot(y);
    let mut lat = z.atan2(p * (1.0 - E2));
    let mut alt = 0.0;
    for _ in 0..5 {
        let s = lat.sin();
        let nn = A / (1.0 - E2 * s * s).sqrt();
        alt = p / lat.cos() - nn;
        lat = z.atan2(p * (1.0 - E2 * nn / (nn + alt)));
    }
    (lat.to_degrees(), lon.to_degrees(), alt)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn origin_maps_to_itself_and_north_is_north() {
        let o = Origin { lat: 52.2297, lon: 21.0122, alt: 100.0 };
        let (lat, lon, alt) = enu_to_wgs84(&o, [0.0, 0.0, 0.0]);
        assert!((lat - o.lat).abs() < 1e-9 && (lon - o.lon).abs() < 1e-9 && (alt - o.alt).abs() < 1e-6);
        // 1 km north is about 0.008 99° of latitude at 52°.
        let (lat, lon, alt) = enu_to_wgs84(&o, [0.0, 1000.0, 0.0]);
        assert!((lat - o.lat - 0.008_99).abs() < 2e-5, "{lat}");
        assert!((lon - o.lon).abs() < 1e-9);
        assert!((alt - o.alt).abs() < 0.2, "{alt}");
        let (_, lon, _) = enu_to_wgs84(&o, [1000.0, 0.0, 0.0]);
        assert!(lon > o.lon);
    }
}
