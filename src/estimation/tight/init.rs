//! Initialisation of the `tight` filter: a small Levenberg–Marquardt multilateration in the RSS
//! domain (docs/METHOD.md eq. 4–5 inverted jointly over the links, not link by link), with a weak prior
//! on the node centroid that keeps the normal matrix invertible for any geometry (one node,
//! collinear nodes), and a choice between the solution above and the mirror solution below the
//! nodes (docs/METHOD.md "pitfalls": UAVs fly above the nodes; a barometric altitude removes the mirror).

use nalgebra::{Matrix3, Vector3};

use crate::estimation::NumError;
use crate::estimation::channel::{Channel, LN10};

/// One link's evidence for initialisation: the node position, its channel, the mean RSS over the
/// initialisation window and the σ of that mean (dB).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InitLink {
    pub node: Vector3<f64>,
    pub channel: Channel,
    pub rssi_dbm: f64,
    pub sigma_db: f64,
}

/// An initial position and its covariance (inverse of the normal matrix at the solution).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InitSolution {
    pub pos: Vector3<f64>,
    pub cov: Matrix3<f64>,
    /// Weighted sum of squared residuals (dimensionless, prior included).
    pub cost: f64,
}

const MAX_ITER: usize = 60;

/// Multilaterate from `links` (≥ 1). `alt` is a barometric altitude with its σ, used as an extra
/// measurement when present. `prior_sigma_m`: σ of the weak prior on the node centroid (and the
/// height `prior_z`, the node mean unless an altitude is given). `min_d`: distance floor.
///
/// Without an altitude, the descent starts from the node plane and from above and below it; the
/// lowest cost wins. (An earlier rule took the highest of two solutions within 2 % of each other;
/// with nodes and target near one plane that biased the height upward by metres, and the ground
/// floor already removes the mirror below nodes on the ground.)
/// Solutions below `floor` (the ground) are discarded; if every one is below, the best is lifted
/// to the floor.
pub fn multilaterate(
    links: &[InitLink],
    alt: Option<(f64, f64)>,
    prior_sigma_m: f64,
    min_d: f64,
    floor: Option<f64>,
) -> Result<InitSolution, NumError> {
    if links.is_empty() {
        return Err(NumError::TooFew { have: 0, need: 1 });
    }
    let n = links.len() as f64;
    let centroid = links.iter().fold(Vector3::zeros(), |a, l| a + l.node) / n;
    let mean_range = links.iter().map(|l| l.channel.distance(l.rssi_dbm)).sum::<f64>() / n;
    if !(centroid.iter().all(|v| v.is_finite()) && mean_range.is_finite() && prior_sigma_m > 0.0) {
        return Err(NumError::NonFinite("initialisation input"));
    }
    let lift = (0.5 * mean_range).max(1.0);
    let starts: [Option<f64>; 3] = match alt {
        Some((z, _)) => [Some(z), None, None],
        None => [Some(centroid.z), Some(centroid.z + lift), Some(centroid.z - lift)],
    };
    let floor = floor.unwrap_or(f64::NEG_INFINITY);
    let mut best: Option<InitSolution> = None;
    let mut below: Option<InitSolution> = None;
    for z0 in starts.into_iter().flatten() {
        let start = Vector3::new(centroid.x, centroid.y, z0.max(floor));
        let Ok(sol) = descend(links, alt, &centroid, prior_sigma_m, min_d, start) else {
            continue;
        };
        if sol.pos.z < floor {
            if below.is_none_or(|b| sol.cost < b.cost) {
                below = Some(sol);
            }
            continue;
        }
        best = Some(match best {
            None => sol,
            Some(b) => {
                if sol.cost < b.cost {
                    sol
                } else {
                    b
                }
            }
        });
    }
    best.or_else(|| below.map(|b| InitSolution { pos: Vector3::new(b.pos.x, b.pos.y, floor), ..b }))
        .ok_or(NumError::NotConverged(MAX_ITER))
}

/// Cost, gradient-side vector Jᵀ W r and normal matrix Jᵀ W J (prior included) at `p`.
fn normal(
    links: &[InitLink],
    alt: Option<(f64, f64)>,
    centroid: &Vector3<f64>,
    prior_sigma: f64,
    min_d: f64,
    p: &Vector3<f64>,
) -> (f64, Vector3<f64>, Matrix3<f64>) {
    let w0 = 1.0 / (prior_sigma * prior_sigma);
    let dp = p - centroid;
    let mut cost = w0 * dp.norm_squared();
    let mut b = -dp * w0;
    let mut a = Matrix3::identity() * w0;
    for l in links {
        let diff = p - l.node;
        let d = diff.norm().max(min_d);
        let ch = &l.channel;
        let r = l.rssi_dbm - (ch.p0_dbm - 10.0 * ch.gamma * d.log10());
        let j = diff * (-10.0 * ch.gamma / (LN10 * d * d));
        let w = 1.0 / (l.sigma_db * l.sigma_db);
        cost += w * r * r;
        b += j * (w * r);
        a += j * j.transpose() * w;
    }
    if let Some((z, s)) = alt {
        let w = 1.0 / (s * s);
        let r = z - p.z;
        cost += w * r * r;
        b.z += w * r;
        a[(2, 2)] += w;
    }
    (cost, b, a)
}

fn descend(
    links: &[InitLink],
    alt: Option<(f64, f64)>,
    centroid: &Vector3<f64>,
    prior_sigma: f64,
    min_d: f64,
    start: Vector3<f64>,
) -> Result<InitSolution, NumError> {
    let mut p = start;
    let mut lambda = 1e-3;
    let (mut cost, mut b, mut a) = normal(links, alt, centroid, prior_sigma, min_d, &p);
    for _ in 0..MAX_ITER {
        let mut damped = a;
        for i in 0..3 {
            damped[(i, i)] *= 1.0 + lambda;
        }
        let step = damped.cholesky().ok_or(NumError::NotPositiveDefinite("initial normal matrix"))?.solve(&b);
        let cand = p + step;
        let (c2, b2, a2) = normal(links, alt, centroid, prior_sigma, min_d, &cand);
        if c2.is_finite() && c2 <= cost {
            let done = cost - c2 <= 1e-9 * cost.max(1.0) && step.norm() < 1e-6;
            p = cand;
            cost = c2;
            b = b2;
            a = a2;
            lambda = (lambda * 0.3).max(1e-9);
            if done {
                break;
            }
        } else {
            lambda *= 10.0;
            if lambda > 1e8 {
                break;
            }
        }
    }
    let cov = a.try_inverse().ok_or(NumError::Singular("initial normal matrix"))?;
    if !(p.iter().all(|v| v.is_finite()) && cov.iter().all(|v| v.is_finite())) {
        return Err(NumError::NonFinite("initial solution"));
    }
    Ok(InitSolution { pos: p, cov: 0.5 * (cov + cov.transpose()), cost })
}
