//! The one WGS84 ↔ ECEF ↔ local ENU / NED implementation of the crate (the server's fixes in
//! latitude and longitude, nodes declared by latitude and longitude, GeoJSON and GPX tracks,
//! MAVLink's NED frames). Exact formulas on the WGS84 ellipsoid — no spherical or flat-earth
//! approximation:
//!
//! - geodetic → ECEF: the closed form (EPSG method 9602, IOGP Guidance Note 7-2 §4.1.1):
//!   X = (ν + h) cos φ cos λ, Y = (ν + h) cos φ sin λ, Z = ((1 − e²) ν + h) sin φ,
//!   ν = a / √(1 − e² sin² φ);
//! - ECEF → geodetic: the same relations solved by fixed-point iteration on φ (converges to
//!   below 1e-12 rad within a handful of steps at any height a UAV reaches), with the height from
//!   h = p cos φ + Z sin φ − a √(1 − e² sin² φ), which stays exact at the poles;
//! - ECEF ↔ ENU (EPSG method 9836): the rotation of the tangent plane at the origin;
//!   NED = (N, E, −U).
//!
//! Tested against the IOGP worked examples to the millimetre (below).

use nalgebra::{Matrix3, Vector3};

use crate::model::Origin;

/// WGS84 semi-major axis (m).
pub const WGS84_A: f64 = 6_378_137.0;
/// WGS84 flattening.
pub const WGS84_F: f64 = 1.0 / 298.257_223_563;
/// First eccentricity squared, e² = f (2 − f).
pub const WGS84_E2: f64 = WGS84_F * (2.0 - WGS84_F);

/// ECEF (m) of the geodetic point `lat`, `lon` (degrees), ellipsoidal height `h` (m).
pub fn geodetic_to_ecef(lat: f64, lon: f64, h: f64) -> [f64; 3] {
    let (sl, cl) = lat.to_radians().sin_cos();
    let (so, co) = lon.to_radians().sin_cos();
    let nu = WGS84_A / (1.0 - WGS84_E2 * sl * sl).sqrt();
    [(nu + h) * cl * co, (nu + h) * cl * so, (nu * (1.0 - WGS84_E2) + h) * sl]
}

/// Geodetic (lat °, lon °, ellipsoidal height m) of the ECEF point `p` (m).
pub fn ecef_to_geodetic(p: [f64; 3]) -> (f64, f64, f64) {
    let [x, y, z] = p;
    let lon = y.atan2(x);
    let r = x.hypot(y);
    // Start from the latitude at h = 0 and iterate φ = atan2(Z + e² ν sin φ, p).
    let mut lat = z.atan2(r * (1.0 - WGS84_E2));
    for _ in 0..10 {
        let s = lat.sin();
        let nu = WGS84_A / (1.0 - WGS84_E2 * s * s).sqrt();
        let next = (z + WGS84_E2 * nu * s).atan2(r);
        let done = (next - lat).abs() < 1e-14;
        lat = next;
        if done {
            break;
        }
    }
    let (s, c) = lat.sin_cos();
    let h = r * c + z * s - WGS84_A * (1.0 - WGS84_E2 * s * s).sqrt();
    (lat.to_degrees(), lon.to_degrees(), h)
}

/// The rotation from ECEF to the ENU axes at `origin`: rows are the unit east, north and up
/// vectors in ECEF.
pub fn ecef_to_enu_rotation(origin: &Origin) -> Matrix3<f64> {
    let (sl, cl) = origin.lat.to_radians().sin_cos();
    let (so, co) = origin.lon.to_radians().sin_cos();
    Matrix3::new(-so, co, 0.0, -sl * co, -sl * so, cl, cl * co, cl * so, sl)
}

/// ENU (m) in the frame of `origin` of the ECEF point `p`.
pub fn ecef_to_enu(origin: &Origin, p: [f64; 3]) -> [f64; 3] {
    let o = geodetic_to_ecef(origin.lat, origin.lon, origin.alt);
    let d = Vector3::new(p[0] - o[0], p[1] - o[1], p[2] - o[2]);
    let v = ecef_to_enu_rotation(origin) * d;
    [v[0], v[1], v[2]]
}

/// ECEF (m) of the ENU point `enu` (m) in the frame of `origin`.
pub fn enu_to_ecef(origin: &Origin, enu: [f64; 3]) -> [f64; 3] {
    let o = geodetic_to_ecef(origin.lat, origin.lon, origin.alt);
    let v = ecef_to_enu_rotation(origin).transpose() * Vector3::from(enu);
    [o[0] + v[0], o[1] + v[1], o[2] + v[2]]
}

/// WGS84 (lat °, lon °, ellipsoidal altitude m) of the ENU point `enu` (m) in the frame of `origin`.
pub fn enu_to_wgs84(origin: &Origin, enu: [f64; 3]) -> (f64, f64, f64) {
    ecef_to_geodetic(enu_to_ecef(origin, enu))
}

/// ENU (m) in the frame of `origin` of the WGS84 point `lat`, `lon` (°), ellipsoidal `alt` (m).
pub fn wgs84_to_enu(origin: &Origin, lat: f64, lon: f64, alt: f64) -> [f64; 3] {
    ecef_to_enu(origin, geodetic_to_ecef(lat, lon, alt))
}

/// The ENU → NED axis change (N = E_y, E = E_x, D = −U): its own inverse.
pub const ENU_TO_NED: Matrix3<f64> = Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0);

/// A vector in ENU as NED.
pub fn enu_to_ned(v: [f64; 3]) -> [f64; 3] {
    [v[1], v[0], -v[2]]
}

/// A covariance in ENU axes as NED axes: T C Tᵀ with T = [`ENU_TO_NED`].
pub fn enu_cov_to_ned(c: &Matrix3<f64>) -> Matrix3<f64> {
    ENU_TO_NED * c * ENU_TO_NED.transpose()
}

/// The accepted ranges of latitude, longitude (degrees) and ellipsoidal altitude (m).
pub const WGS84_BOUNDS: ((f64, f64), (f64, f64), (f64, f64)) = ((-90.0, 90.0), (-180.0, 180.0), (-12_000.0, 100_000.0));

/// Why `lat`, `lon`, `alt` are not a usable WGS84 position, if they are not (the field and why).
pub fn check_wgs84(lat: f64, lon: f64, alt: f64) -> Result<(), (&'static str, String)> {
    let ((lat0, lat1), (lon0, lon1), (alt0, alt1)) = WGS84_BOUNDS;
    if !(lat.is_finite() && (lat0..=lat1).contains(&lat)) {
        return Err(("lat", format!("{lat} must be a latitude in degrees, −90…90")));
    }
    if !(lon.is_finite() && (lon0..=lon1).contains(&lon)) {
        return Err(("lon", format!("{lon} must be a longitude in degrees, −180…180")));
    }
    if !(alt.is_finite() && (alt0..=alt1).contains(&alt)) {
        return Err(("alt", format!("{alt} must be an ellipsoidal altitude in metres, −12 000…100 000")));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dms(d: f64, m: f64, s: f64) -> f64 {
        d + m / 60.0 + s / 3600.0
    }

    /// IOGP Guidance Note 7-2, EPSG method 9602 worked example: 53°48'33.820"N, 2°07'46.380"E,
    /// h 73.0 m is X 3 771 793.968, Y 140 253.342, Z 5 124 304.349 m.
    #[test]
    fn geographic_to_geocentric_iogp_example_to_the_millimetre() {
        let (lat, lon) = (dms(53.0, 48.0, 33.82), dms(2.0, 7.0, 46.38));
        let p = geodetic_to_ecef(lat, lon, 73.0);
        for (got, want) in p.iter().zip([3_771_793.968, 140_253.342, 5_124_304.349]) {
            assert!((got - want).abs() < 0.5e-3, "{got} vs {want}");
        }
        let (la, lo, h) = ecef_to_geodetic([3_771_793.968, 140_253.342, 5_124_304.349]);
        // 1 mm is 9e-9° of latitude; the published ECEF is rounded to the millimetre.
        assert!((la - lat).abs() < 1e-8 && (lo - lon).abs() < 1e-8, "{la} {lo}");
        assert!((h - 73.0).abs() < 1e-3, "{h}");
    }

    /// The closed form's special points: the equator at Greenwich is (a, 0, 0); the pole is
    /// (0, 0, b) with b = a (1 − f) = 6 356 752.314 245 m.
    #[test]
    fn equator_and_pole() {
        let e = geodetic_to_ecef(0.0, 0.0, 0.0);
        assert!((e[0] - WGS84_A).abs() < 1e-9 && e[1].abs() < 1e-9 && e[2].abs() < 1e-9);
        let p = geodetic_to_ecef(90.0, 0.0, 0.0);
        assert!(p[0].abs() < 1e-6 && (p[2] - 6_356_752.314_245).abs() < 1e-6, "{p:?}");
        let (lat, _, h) = ecef_to_geodetic([0.0, 0.0, 6_356_752.314_245 + 10.0]);
        assert!((lat - 90.0).abs() < 1e-12 && (h - 10.0).abs() < 1e-6, "{lat} {h}");
        let (lat, lon, h) = ecef_to_geodetic([0.0, -WGS84_A - 5.0, 0.0]);
        assert!(lat.abs() < 1e-12 && (lon + 90.0).abs() < 1e-12 && (h - 5.0).abs() < 1e-6);
    }

    /// IOGP Guidance Note 7-2, EPSG method 9836 worked example: from the topocentric origin
    /// 55°N, 5°E, h 200 m (ECEF 3 652 755.3058, 319 574.6799, 5 201 547.3536) the point above is
    /// E −189 013.869, N −128 642.040, U −4 220.171 m.
    #[test]
    fn geocentric_to_topocentric_iogp_example_to_the_millimetre() {
        let o = Origin { lat: 55.0, lon: 5.0, alt: 200.0 };
        let oe = geodetic_to_ecef(o.lat, o.lon, o.alt);
        for (got, want) in oe.iter().zip([3_652_755.305_8, 319_574.679_9, 5_201_547.353_6]) {
            assert!((got - want).abs() < 0.5e-4, "{got} vs {want}");
        }
        let enu = ecef_to_enu(&o, [3_771_793.968, 140_253.342, 5_124_304.349]);
        for (got, want) in enu.iter().zip([-189_013.869, -128_642.040, -4_220.171]) {
            assert!((got - want).abs() < 0.5e-3, "{got} vs {want}");
        }
        // And the same point given in latitude and longitude.
        let enu = wgs84_to_enu(&o, dms(53.0, 48.0, 33.82), dms(2.0, 7.0, 46.38), 73.0);
        for (got, want) in enu.iter().zip([-189_013.869, -128_642.040, -4_220.171]) {
            assert!((got - want).abs() < 1e-3, "{got} vs {want}");
        }
    }

    /// 1 km east at 52°N: the point stays on the tangent plane, so its longitude grows by
    /// atan(1000 / ((ν + h) cos φ)) exactly, its latitude drops (the plane leaves the parallel)
    /// and its height rises by about d²/(2 R) = 7.8 cm.
    #[test]
    fn one_km_east_at_52_north() {
        let o = Origin { lat: 52.0, lon: 21.0, alt: 100.0 };
        let (lat, lon, alt) = enu_to_wgs84(&o, [1000.0, 0.0, 0.0]);
        let s = o.lat.to_radians().sin();
        let nu = WGS84_A / (1.0 - WGS84_E2 * s * s).sqrt();
        let r = (nu + o.alt) * o.lat.to_radians().cos();
        let want_lon = o.lon + (1000.0 / r).atan().to_degrees();
        assert!((lon - want_lon).abs() < 1e-10, "{lon} vs {want_lon}");
        assert!(lat < o.lat && o.lat - lat < 1e-5, "{lat}");
        assert!((alt - o.alt - 0.0786).abs() < 0.002, "{alt}");
        // Back: exactly 1000 m east.
        let enu = wgs84_to_enu(&o, lat, lon, alt);
        assert!((enu[0] - 1000.0).abs() < 1e-6 && enu[1].abs() < 1e-6 && enu[2].abs() < 1e-6, "{enu:?}");
        // A spherical tangent-plane shortcut (R = a, dlon = x / (R cos φ)) is 2 m off here.
        let sphere = o.lon + (1000.0 / (WGS84_A * o.lat.to_radians().cos())).to_degrees();
        let off_m = (sphere - lon).to_radians() * r;
        assert!(off_m.abs() > 1.0, "{off_m}");
    }

    #[test]
    fn round_trips_to_a_tenth_of_a_millimetre() {
        for &(lat, lon) in &[(0.0, 0.0), (52.2297, 21.0122), (-33.86, 151.21), (89.9, -120.0), (-89.99, 179.9)] {
            let o = Origin { lat, lon, alt: 120.0 };
            for enu in [[0.0, 0.0, 0.0], [1234.5, -987.6, 55.5], [-20_000.0, 15_000.0, -300.0], [3.0, 4.0, 5_000.0]] {
                let (la, lo, h) = enu_to_wgs84(&o, enu);
                let back = wgs84_to_enu(&o, la, lo, h);
                for k in 0..3 {
                    assert!((back[k] - enu[k]).abs() < 1e-4, "{lat},{lon} {enu:?} -> {back:?}");
                }
            }
            let (la, lo, h) = ecef_to_geodetic(geodetic_to_ecef(lat, lon, 120.0));
            assert!((la - lat).abs() < 1e-11 && (lo - lon).abs() < 1e-11 && (h - 120.0).abs() < 1e-6);
        }
    }

    #[test]
    fn ned_is_north_east_down() {
        assert_eq!(enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0]);
        let c = Matrix3::new(4.0, 0.5, 0.1, 0.5, 9.0, 0.2, 0.1, 0.2, 16.0);
        let n = enu_cov_to_ned(&c);
        assert_eq!((n[(0, 0)], n[(1, 1)], n[(2, 2)]), (9.0, 4.0, 16.0));
        assert_eq!((n[(0, 1)], n[(0, 2)], n[(1, 2)]), (0.5, -0.2, -0.1));
        assert_eq!(n, n.transpose());
    }

    #[test]
    fn wgs84_ranges_are_checked() {
        assert!(check_wgs84(52.0, 21.0, 100.0).is_ok());
        assert_eq!(check_wgs84(91.0, 0.0, 0.0).unwrap_err().0, "lat");
        assert_eq!(check_wgs84(0.0, f64::NAN, 0.0).unwrap_err().0, "lon");
        assert_eq!(check_wgs84(0.0, 0.0, 1e9).unwrap_err().0, "alt");
    }
}
