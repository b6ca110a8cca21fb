//! Tests of `multilat.rs`: exactness, covariance against Monte Carlo, mirror, degenerate geometry.

use super::*;
use approx::assert_relative_eq;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

fn ground_nodes() -> [Vector3<f64>; 5] {
    [
        Vector3::new(0.0, 0.0, 0.0),
        Vector3::new(50.0, 0.0, 0.5),
        Vector3::new(50.0, 40.0, 0.0),
        Vector3::new(0.0, 40.0, 1.0),
        Vector3::new(25.0, 20.0, 0.2),
    ]
}

fn exact(nodes: &[Vector3<f64>], x: &Vector3<f64>, sigma: f64) -> Vec<RangeObs> {
    nodes.iter().map(|n| RangeObs { node: *n, d: (x - n).norm(), sigma }).collect()
}

#[test]
fn noiseless_is_exact_with_and_without_altitude() {
    let truth = Vector3::new(12.0, 31.0, 18.0);
    let obs = exact(&ground_nodes(), &truth, 1.0);
    let opt = MultilatOptions::default();
    let s = solve(&obs, None, None, &opt).unwrap();
    assert_relative_eq!(s.pos, truth, epsilon = 1e-6);
    assert!(s.chi2 < 1e-10);
    let s = solve(&obs[..3], Some(AltConstraint { alt: 18.0, sigma: 0.5 }), None, &opt).unwrap();
    assert_relative_eq!(s.pos, truth, epsilon = 1e-6);
    // From a far, wrong guess too.
    let s = solve(&obs, None, Some(Vector3::new(-80.0, 90.0, 60.0)), &opt).unwrap();
    assert_relative_eq!(s.pos, truth, epsilon = 1e-6);
}

#[test]
fn mirror_below_the_nodes_is_rejected() {
    // Exactly coplanar nodes: the mirror (z = −18) fits equally; the upper one must win, even from
    // a guess below the plane.
    let nodes = [
        Vector3::new(0.0, 0.0, 0.0),
        Vector3::new(50.0, 0.0, 0.0),
        Vector3::new(50.0, 40.0, 0.0),
        Vector3::new(0.0, 40.0, 0.0),
    ];
    let truth = Vector3::new(20.0, 10.0, 18.0);
    let obs = exact(&nodes, &truth, 1.0);
    let s = solve(&obs, None, Some(Vector3::new(20.0, 10.0, -15.0)), &MultilatOptions::default()).unwrap();
    assert_relative_eq!(s.pos, truth, epsilon = 1e-5);
}

#[test]
fn covariance_matches_monte_carlo_within_10_percent() {
    let nodes = [
        Vector3::new(0.0, 0.0, 0.0),
        Vector3::new(60.0, 0.0, 2.0),
        Vector3::new(60.0, 50.0, 0.0),
        Vector3::new(0.0, 50.0, 8.0),
        Vector3::new(30.0, 25.0, 15.0),
        Vector3::new(-10.0, 20.0, 3.0),
    ];
    let sig = [0.3, 0.5, 0.8, 0.4, 0.6, 1.0];
    let truth = Vector3::new(25.0, 18.0, 22.0);
    let base: Vec<RangeObs> =
        nodes.iter().zip(sig).map(|(n, s)| RangeObs { node: *n, d: (truth - n).norm(), sigma: s }).collect();
    let opt = MultilatOptions::default();
    let formal = solve(&base, None, None, &opt).unwrap().cov;
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let runs = 2000;
    let mut xs = Vec::with_capacity(runs);
    let mut obs = base.clone();
    for _ in 0..runs {
        for (o, b) in obs.iter_mut().zip(&base) {
            let z: f64 = StandardNormal.sample(&mut rng);
            o.d = b.d + b.sigma * z;
        }
        xs.push(solve(&obs, None, Some(truth), &opt).unwrap().pos);
    }
    let mean = xs.iter().fold(Vector3::zeros(), |a, x| a + x) / runs as f64;
    let mut c = Matrix3::zeros();
    for x in &xs {
        c += (x - mean) * (x - mean).transpose();
    }
    c /= (runs - 1) as f64;
    for i in 0..3 {
        let r = c[(i, i)] / formal[(i, i)];
        assert!((r - 1.0).abs() < 0.10, "axis {i}: MC {} vs formal {} (ratio {r})", c[(i, i)], formal[(i, i)]);
    }
    // Off-diagonals: correlation coefficients agree within 0.1.
    for (i, j) in [(0, 1), (0, 2), (1, 2)] {
        let rm = c[(i, j)] / (c[(i, i)] * c[(j, j)]).sqrt();
        let rf = formal[(i, j)] / (formal[(i, i)] * formal[(j, j)]).sqrt();
        assert!((rm - rf).abs() < 0.1, "corr {i}{j}: MC {rm} vs formal {rf}");
    }
}

#[test]
fn degenerate_geometry_is_an_error_not_nan() {
    let opt = MultilatOptions::default();
    // Collinear nodes.
    let line = [
        Vector3::new(0.0, 0.0, 0.0),
        Vector3::new(10.0, 0.0, 0.0),
        Vector3::new(30.0, 0.0, 0.0),
        Vector3::new(45.0, 0.0, 0.0),
    ];
    let obs = exact(&line, &Vector3::new(12.0, 9.0, 14.0), 1.0);
    assert!(matches!(solve(&obs, None, None, &opt), Err(NumError::Singular(_))), "{:?}", solve(&obs, None, None, &opt));
    // Coplanar nodes with the UAV in their plane, no altitude.
    let flat = [
        Vector3::new(0.0, 0.0, 0.0),
        Vector3::new(50.0, 0.0, 0.0),
        Vector3::new(50.0, 40.0, 0.0),
        Vector3::new(0.0, 40.0, 0.0),
    ];
    let obs = exact(&flat, &Vector3::new(20.0, 10.0, 0.0), 1.0);
    let r = solve(&obs, None, Some(Vector3::new(20.0, 10.0, 0.0)), &opt);
    assert!(matches!(r, Err(NumError::Singular(_))), "{r:?}");
    // ... which an altitude makes solvable.
    let r = solve(&obs, Some(AltConstraint { alt: 0.0, sigma: 1.0 }), None, &opt).unwrap();
    assert_relative_eq!(r.pos, Vector3::new(20.0, 10.0, 0.0), epsilon = 1e-5);
    // Too few, and non-finite.
    assert_eq!(solve(&obs[..2], None, None, &opt), Err(NumError::TooFew { have: 2, need: 3 }));
    let mut bad = obs.clone();
    bad[1].d = f64::NAN;
    assert!(matches!(solve(&bad, None, None, &opt), Err(NumError::NonFinite(_))));
    bad[1].d = 5.0;
    bad[1].sigma = 0.0;
    assert!(matches!(solve(&bad, None, None, &opt), Err(NumError::NonFinite(_))));
}

#[test]
fn deterministic_and_gdop_sane() {
    let truth = Vector3::new(12.0, 31.0, 18.0);
    let mut obs = exact(&ground_nodes(), &truth, 0.7);
    obs[2].d += 1.3;
    let opt = MultilatOptions::default();
    let a = solve(&obs, None, None, &opt).unwrap();
    let b = solve(&obs, None, None, &opt).unwrap();
    assert_eq!(a, b);
    assert!(a.gdop >= 1.0 && a.gdop < 10.0, "gdop {}", a.gdop);
    // σ scales the covariance, not the GDOP.
    let obs2: Vec<_> = obs.iter().map(|o| RangeObs { sigma: 2.0 * o.sigma, ..*o }).collect();
    let c = solve(&obs2, None, None, &opt).unwrap();
    assert_relative_eq!(c.cov, a.cov * 4.0, max_relative = 1e-4);
    assert_relative_eq!(c.gdop, a.gdop, max_relative = 1e-4);
}

#[test]
fn closed_form_eigenvalues_match_nalgebra() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for _ in 0..200 {
        let mut m = Matrix3::<f64>::zeros();
        for i in 0..3 {
            for j in 0..3 {
                m[(i, j)] = StandardNormal.sample(&mut rng);
            }
        }
        let a = m * m.transpose();
        let mut want: Vec<f64> = a.symmetric_eigenvalues().iter().copied().collect();
        want.sort_by(f64::total_cmp);
        let got = sym3_eigenvalues(&a);
        for k in 0..3 {
            assert!((got[k] - want[k]).abs() < 1e-9 * (1.0 + want[2]), "{got:?} vs {want:?}");
        }
    }
    assert_eq!(sym3_eigenvalues(&Matrix3::from_diagonal(&Vector3::new(3.0, 1.0, 2.0))), [1.0, 2.0, 3.0]);
}
