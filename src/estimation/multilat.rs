//! Weighted multilateration by Levenberg–Marquardt (docs/METHOD.md "Problem": from ≥ 3 distances, or 3
//! plus an altitude, solve the position).
//!
//! Minimises `Σ_j w_j·(d_j − ‖x − r_j‖)² + w_a·(alt − x_z)²` with `w = 1/σ²`. The normal matrix
//! `JᵀWJ` is accumulated row by row (no Jacobian is stored: the caller's slice is the only
//! storage, nothing is allocated). At the solution: covariance `(JᵀWJ)⁻¹` (formal, from the given
//! σ; not rescaled by the residual), GDOP `√tr((GᵀG)⁻¹)` with G the unit line-of-sight rows (plus
//! `e_z` for the altitude), χ² of the weighted residuals.
//!
//! **Mirror.** Ground nodes are nearly coplanar, and a solution mirrored through their plane fits
//! the ranges as well. The first guess is the previous fix, or the nodes' centroid raised by the
//! mean range (the UAVs fly above the nodes), or at the barometric altitude when given. If the
//! residual is poor (χ²/dof above `mirror_chi2`) or, without altitude, the solution lies below the
//! nodes' plane, the mirror image is solved too and the better one kept (ties: the upper one).
//!
//! **Failures** are errors, never NaN: fewer than 3 constraints (`TooFew`), non-finite input
//! (`NonFinite`), degenerate geometry — collinear nodes, or coplanar nodes with the UAV in their
//! plane and no altitude (`Singular`, from `λ_min/λ_max` of GᵀG) —, no convergence
//! (`NotConverged`), covariance not positive definite (`NotPositiveDefinite`).

use nalgebra::{Matrix3, Vector3};

use super::NumError;

/// Capacity of link arrays the engine hands to [`solve`] (a caller-provided slice of any length
/// works; the engine keeps the best-σ `MAX_LINKS` fresh links).
pub(crate) const MAX_LINKS: usize = 16;

/// One range to one reference node.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub(crate) struct RangeObs {
    pub node: Vector3<f64>,
    pub d: f64,
    pub sigma: f64,
}

/// A barometric altitude constraint `x_z = alt ± sigma`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct AltConstraint {
    pub alt: f64,
    pub sigma: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct MultilatOptions {
    pub max_iter: usize,
    /// Stop when the step is below this (m) ...
    pub tol_m: f64,
    /// ... or below this many standard deviations of the solution (Mahalanobis length).
    pub tol_sigma: f64,
    /// Try the mirror image when χ²/dof exceeds this.
    pub mirror_chi2: f64,
    /// Singular when λ_min/λ_max of GᵀG is below this.
    pub min_conditioning: f64,
}

impl Default for MultilatOptions {
    /// 200 iterations, 1 mm or 0.01σ or a χ² change below 1e-9·(1+χ²), χ²/dof 4 (2σ per link on average), conditioning 1e-8.
    fn default() -> Self {
        Self { max_iter: 200, tol_m: 1e-3, tol_sigma: 1e-2, mirror_chi2: 4.0, min_conditioning: 1e-8 }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Solution {
    pub pos: Vector3<f64>,
    /// `(JᵀWJ)⁻¹` (m²).
    pub cov: Matrix3<f64>,
    pub gdop: f64,
    /// Weighted residual sum of squares.
    pub chi2: f64,
    /// Constraints minus 3.
    pub dof: usize,
    pub iterations: usize,
}

#[derive(Clone, Copy)]
struct Normal {
    jtwj: Matrix3<f64>,
    jtwr: Vector3<f64>,
    chi2: f64,
}

/// `JᵀWJ`, `JᵀWr` and χ² at `x`. Only the upper triangle of `JᵀWJ` is accumulated (each term
/// `(u_i·u_j)·w` is the same number for `(i, j)` and `(j, i)`) and then mirrored: bit for bit the
/// matrix of `Σ u·uᵀ·w`, for 6 products per link instead of 9.
fn normal(obs: &[RangeObs], alt: Option<AltConstraint>, x: &Vector3<f64>) -> Normal {
    let [mut a00, mut a01, mut a02, mut a11, mut a12, mut a22] = [0.0f64; 6];
    let [mut b0, mut b1, mut b2] = [0.0f64; 3];
    let mut chi2 = 0.0;
    for o in obs {
        let diff = x - o.node;
        let r = diff.norm().max(1e-9);
        let u = diff / r;
        let w = 1.0 / (o.sigma * o.sigma);
        let res = o.d - r;
        a00 += u.x * u.x * w;
        a01 += u.x * u.y * w;
        a02 += u.x * u.z * w;
        a11 += u.y * u.y * w;
        a12 += u.y * u.z * w;
        a22 += u.z * u.z * w;
        let wr = w * res;
        b0 += u.x * wr;
        b1 += u.y * wr;
        b2 += u.z * wr;
        chi2 += wr * res;
    }
    if let Some(a) = alt {
        let w = 1.0 / (a.sigma * a.sigma);
        let res = a.alt - x.z;
        a22 += w;
        b2 += w * res;
        chi2 += w * res * res;
    }
    let jtwj = Matrix3::new(a00, a01, a02, a01, a11, a12, a02, a12, a22);
    Normal { jtwj, jtwr: Vector3::new(b0, b1, b2), chi2 }
}

fn lm(
    obs: &[RangeObs],
    alt: Option<AltConstraint>,
    x0: Vector3<f64>,
    opt: &MultilatOptions,
) -> Result<(Vector3<f64>, Normal, usize), NumError> {
    // `ne` is always `normal(obs, alt, &x)`: it is returned with `x` so callers need not recompute it.
    let mut x = x0;
    let mut ne = normal(obs, alt, &x);
    let mut lambda = 1e-3;
    for it in 1..=opt.max_iter {
        let mut a = ne.jtwj;
        let scale = a.diagonal().max().max(1e-12);
        for i in 0..3 {
            a[(i, i)] += lambda * (a[(i, i)] + 1e-9 * scale);
        }
        let Some(ch) = a.cholesky() else {
            lambda *= 10.0;
            continue;
        };
        let step = ch.solve(&ne.jtwr);
        let xn = x + step;
        let nn = normal(obs, alt, &xn);
        // Converged when the step is below `tol_m`, or below `tol_sigma` standard deviations of the
        // solution (large-residual problems creep along a flat valley far below the noise).
        let small = step.norm() < opt.tol_m || step.dot(&(ne.jtwj * step)) < opt.tol_sigma * opt.tol_sigma;
        if nn.chi2.is_finite() && nn.chi2 <= ne.chi2 {
            // ... or when χ² no longer decreases measurably.
            let small = small || ne.chi2 - nn.chi2 <= 1e-9 * (1.0 + ne.chi2);
            x = xn;
            ne = nn;
            lambda = (lambda / 3.0).max(1e-9);
            if small {
                return Ok((x, ne, it));
            }
        } else if small || lambda > 1e12 {
            // No descent even by a step below the tolerance: x is the minimum to that precision.
            return Ok((x, ne, it));
        } else {
            lambda *= 4.0;
        }
    }
    Err(NumError::NotConverged(opt.max_iter))
}

/// Eigenvalues of a symmetric 3×3 matrix, ascending, in closed form (Smith 1961): no iteration,
/// no allocation. Absolute accuracy ~1e-15·‖A‖, enough for the conditioning test.
pub(crate) fn sym3_eigenvalues(a: &Matrix3<f64>) -> [f64; 3] {
    let p1 = a[(0, 1)] * a[(0, 1)] + a[(0, 2)] * a[(0, 2)] + a[(1, 2)] * a[(1, 2)];
    let q = a.trace() / 3.0;
    if p1 <= f64::MIN_POSITIVE {
        let mut e = [a[(0, 0)], a[(1, 1)], a[(2, 2)]];
        e.sort_by(f64::total_cmp);
        return e;
    }
    let p2 = (a[(0, 0)] - q).powi(2) + (a[(1, 1)] - q).powi(2) + (a[(2, 2)] - q).powi(2) + 2.0 * p1;
    let p = (p2 / 6.0).sqrt();
    let b = (a - Matrix3::identity() * q) / p;
    let r = (b.determinant() / 2.0).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    let hi = q + 2.0 * p * phi.cos();
    let lo = q + 2.0 * p * (phi + 2.0 * std::f64::consts::FRAC_PI_3).cos();
    [lo, 3.0 * q - hi - lo, hi]
}

/// The unit normal (pointing up) and a point of the nodes' best-fit plane; `+z` when the nodes are
/// not close to a plane or are collinear (no unique plane).
fn node_plane(obs: &[RangeObs]) -> (Vector3<f64>, Vector3<f64>) {
    let n = obs.len() as f64;
    let c = obs.iter().fold(Vector3::zeros(), |a, o| a + o.node) / n;
    let mut s = Matrix3::zeros();
    for o in obs {
        let e = o.node - c;
        s += e * e.transpose();
    }
    let ev = sym3_eigenvalues(&s);
    if ev[0] > 0.1 * ev[2] || ev[1] <= 1e-9 * ev[2] {
        return (Vector3::z(), c);
    }
    // Eigenvector of the smallest eigenvalue: the largest cross product of two rows of S − λI.
    let m = s - Matrix3::identity() * ev[0];
    let (r0, r1, r2) = (m.row(0).transpose(), m.row(1).transpose(), m.row(2).transpose());
    let cands = [r0.cross(&r1), r0.cross(&r2), r1.cross(&r2)];
    let best =
        cands.iter().copied().max_by(|a, b| a.norm_squared().total_cmp(&b.norm_squared())).unwrap_or(Vector3::z());
    let norm = best.norm();
    if !(norm > 0.0 && norm.is_finite()) {
        return (Vector3::z(), c);
    }
    let nrm = best / norm;
    (if nrm.z < 0.0 { -nrm } else { nrm }, c)
}

/// Solve the position from `obs` (and `alt`), starting at `guess` when given.
pub(crate) fn solve(
    obs: &[RangeObs],
    alt: Option<AltConstraint>,
    guess: Option<Vector3<f64>>,
    opt: &MultilatOptions,
) -> Result<Solution, NumError> {
    let m = obs.len() + usize::from(alt.is_some());
    if m < 3 || obs.is_empty() {
        return Err(NumError::TooFew { have: m, need: 3 });
    }
    for o in obs {
        if !(o.node.iter().all(|v| v.is_finite()) && o.d.is_finite() && o.sigma.is_finite() && o.sigma > 0.0) {
            return Err(NumError::NonFinite("multilateration range or node"));
        }
    }
    if let Some(a) = alt
        && !(a.alt.is_finite() && a.sigma.is_finite() && a.sigma > 0.0)
    {
        return Err(NumError::NonFinite("multilateration altitude"));
    }
    let mean_d = obs.iter().map(|o| o.d).sum::<f64>() / obs.len() as f64;
    let x0 = match (guess.filter(|g| g.iter().all(|v| v.is_finite())), alt) {
        (Some(g), _) => g,
        (None, Some(a)) => {
            let c = obs.iter().fold(Vector3::zeros(), |a, o| a + o.node) / obs.len() as f64;
            Vector3::new(c.x, c.y, a.alt)
        }
        (None, None) => {
            let (nrm, c) = node_plane(obs);
            c + nrm * mean_d.max(1.0)
        }
    };
    let (mut x, mut ne, mut iters) = lm(obs, alt, x0, opt)?;
    let dof = m - 3;
    let mut chi2 = ne.chi2;
    let poor = dof > 0 && chi2 / dof as f64 > opt.mirror_chi2;
    if poor || alt.is_none() {
        let (nrm, c) = node_plane(obs);
        let below = (x - c).dot(&nrm) < 0.0;
        if poor || below {
            let mirror = x - nrm * (2.0 * (x - c).dot(&nrm));
            if let Ok((xm, nem, im)) = lm(obs, alt, mirror, opt) {
                let chi2m = nem.chi2;
                let tie = (chi2m - chi2).abs() <= 1e-9 * (1.0 + chi2);
                if chi2m < chi2 && !tie || tie && (xm - c).dot(&nrm) > (x - c).dot(&nrm) {
                    x = xm;
                    ne = nem;
                    chi2 = chi2m;
                }
                iters += im;
            }
        }
    }
    // Geometry and covariance at the solution.
    let mut g = Matrix3::zeros();
    for o in obs {
        let diff = x - o.node;
        let u = diff / diff.norm().max(1e-9);
        g += u * u.transpose();
    }
    if alt.is_some() {
        g[(2, 2)] += 1.0;
    }
    let ev = sym3_eigenvalues(&g);
    let (lmin, lmax) = (ev[0], ev[2]);
    if !(lmax > 0.0 && lmin / lmax >= opt.min_conditioning) {
        return Err(NumError::Singular("multilateration geometry"));
    }
    let gdop = g.cholesky().ok_or(NumError::Singular("multilateration geometry"))?.inverse().trace().sqrt();
    let cov = ne.jtwj.cholesky().ok_or(NumError::NotPositiveDefinite("multilateration covariance"))?.inverse();
    if !(x.iter().all(|v| v.is_finite()) && cov.iter().all(|v| v.is_finite()) && gdop.is_finite() && chi2.is_finite()) {
        return Err(NumError::NonFinite("multilateration solution"));
    }
    Ok(Solution { pos: x, cov: 0.5 * (cov + cov.transpose()), gdop, chi2, dof, iterations: iters })
}

#[cfg(test)]
#[path = "multilat_tests.rs"]
mod tests;

#[cfg(test)]
mod normal_tests {
    use super::*;

    /// The textbook accumulation `Σ u·uᵀ·w` that [`normal`] must reproduce bit for bit.
    fn reference(obs: &[RangeObs], alt: Option<AltConstraint>, x: &Vector3<f64>) -> Normal {
        let mut jtwj = Matrix3::zeros();
        let mut jtwr = Vector3::zeros();
        let mut chi2 = 0.0;
        for o in obs {
            let diff = x - o.node;
            let r = diff.norm().max(1e-9);
            let u = diff / r;
            let w = 1.0 / (o.sigma * o.sigma);
            let res = o.d - r;
            jtwj += u * u.transpose() * w;
            jtwr += u * (w * res);
            chi2 += w * res * res;
        }
        if let Some(a) = alt {
            let w = 1.0 / (a.sigma * a.sigma);
            let res = a.alt - x.z;
            jtwj[(2, 2)] += w;
            jtwr.z += w * res;
            chi2 += w * res * res;
        }
        Normal { jtwj, jtwr, chi2 }
    }

    #[test]
    fn normal_equals_the_textbook_accumulation_bit_for_bit() {
        let mut s = 0x2545f4914f6cdd1du64;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s % 2_000_001) as f64 / 1000.0 - 1000.0
        };
        for case in 0..2000 {
            let n = 1 + case % 12;
            let obs: Vec<RangeObs> = (0..n)
                .map(|_| RangeObs {
                    node: Vector3::new(next(), next(), next() * 0.01),
                    d: next().abs(),
                    sigma: 0.1 + next().abs() * 0.01,
                })
                .collect();
            let alt = (case % 3 == 0).then(|| AltConstraint { alt: next(), sigma: 2.0 });
            // Include the node itself (r clamped) and points on the axes (zero components).
            let x = match case % 5 {
                0 => obs[0].node,
                1 => Vector3::new(0.0, next(), 0.0),
                _ => Vector3::new(next(), next(), next()),
            };
            let (a, b) = (normal(&obs, alt, &x), reference(&obs, alt, &x));
            let bits = |m: &[f64]| m.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(a.jtwj.as_slice()), bits(b.jtwj.as_slice()), "case {case}");
            assert_eq!(bits(a.jtwr.as_slice()), bits(b.jtwr.as_slice()), "case {case}");
            assert_eq!(a.chi2.to_bits(), b.chi2.to_bits(), "case {case}");
        }
    }
}
