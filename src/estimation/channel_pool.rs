//! The channels of the undeclared nodes of one deployment, estimated together (docs/METHOD.md,
//! "Nodes that share a site"): a two-level Gaussian model.
//!
//! ```text
//!   θ̄   ~ N(μ₀, Σ₀)          the site's channel [P0, γ] (the undeclared prior, ChannelPrior)
//!   θ_j ~ N(θ̄, Σ_s)          node j's, spread about it (ChannelPrior::node_*_spread)
//!   y   = h(d)ᵀ θ_j + e       a report at known distance d, h = [1, −10·log10 d], e ~ N(0, r)
//! ```
//!
//! Why: a GPS period of seconds sees each node over a narrow span of ranges, which fixes the RSS
//! at that range but not P0 and γ apart; alone, each node's estimate slides along that ridge to
//! wherever the prior's mean pulls it, and every node slides the same way — a common error that no
//! number of nodes averages out (measured: README, "Self-calibration"). Nodes of one deployment
//! are heard from different ranges, so together they separate P0 from γ, and the site's mean
//! replaces a prior mean that was a guess.
//!
//! Everything is in information form and exact for the linear model: node j keeps the
//! information of its own reports, `Λ_j = Σ h hᵀ/r`, `η_j = Σ h y/r`. Marginalising θ_j, its
//! reports say about θ̄: `Λ̃_j = S − S B S`, `η̃_j = S B η_j` with `S = Σ_s⁻¹`, `B = (Λ_j + S)⁻¹`.
//! The site: `Λ̄ = Σ₀⁻¹ + Σ_j Λ̃_j`. Node j's posterior takes the site from the *other* nodes
//! (leave-one-out: `Λ̄ − Λ̃_j`, so its own reports are not counted twice) as its prior, widened by
//! the spread, and adds its own reports. All 2 × 2.

use nalgebra::{Matrix2, Vector2};

/// One node's own evidence and what it contributes to the site.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NodeEvidence {
    lambda: Matrix2<f64>,
    eta: Vector2<f64>,
    marg_info: Matrix2<f64>,
    marg_vec: Vector2<f64>,
}

impl Default for NodeEvidence {
    fn default() -> Self {
        Self {
            lambda: Matrix2::zeros(),
            eta: Vector2::zeros(),
            marg_info: Matrix2::zeros(),
            marg_vec: Vector2::zeros(),
        }
    }
}

/// The site model: prior of the site's channel, the nodes' spread, and the sum of the nodes'
/// contributions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SitePool {
    prior_info: Matrix2<f64>,
    prior_vec: Vector2<f64>,
    spread: Matrix2<f64>,
    spread_info: Matrix2<f64>,
    sum_info: Matrix2<f64>,
    sum_vec: Vector2<f64>,
}

impl SitePool {
    /// A site whose channel is `mean` ± `sigma` ([P0 dB, γ]) a priori, its nodes spread about it
    /// by `spread` (σ per parameter). `None` unless every σ is finite and positive.
    pub fn new(mean: Vector2<f64>, sigma: Vector2<f64>, spread: Vector2<f64>) -> Option<Self> {
        if !(mean.iter().chain(sigma.iter()).chain(spread.iter()).all(|v| v.is_finite())
            && sigma.iter().chain(spread.iter()).all(|v| *v > 0.0))
        {
            return None;
        }
        let prior_info = Matrix2::from_diagonal(&sigma.map(|s| 1.0 / (s * s)));
        let spread_m = Matrix2::from_diagonal(&spread.map(|s| s * s));
        Some(Self {
            prior_info,
            prior_vec: prior_info * mean,
            spread: spread_m,
            spread_info: Matrix2::from_diagonal(&spread.map(|s| 1.0 / (s * s))),
            sum_info: Matrix2::zeros(),
            sum_vec: Vector2::zeros(),
        })
    }

    /// Add one report (`y` dBm at `lg = log10 d`, error variance `r` dB²) to node `ev`'s evidence
    /// and the site's sums. `false` (nothing changed) for a non-finite or non-positive input.
    pub fn add(&mut self, ev: &mut NodeEvidence, lg: f64, y: f64, r: f64) -> bool {
        if !(lg.is_finite() && y.is_finite() && r.is_finite() && r > 0.0) {
            return false;
        }
        let h = Vector2::new(1.0, -10.0 * lg);
        let lambda = ev.lambda + h * h.transpose() / r;
        let eta = ev.eta + h * (y / r);
        let Some((mi, mv)) = self.marginal(&lambda, &eta) else { return false };
        self.sum_info += mi - ev.marg_info;
        self.sum_vec += mv - ev.marg_vec;
        *ev = NodeEvidence { lambda, eta, marg_info: mi, marg_vec: mv };
        true
    }

    /// Take node `ev`'s contribution out of the site (the node was re-declared).
    pub fn remove(&mut self, ev: &NodeEvidence) {
        self.sum_info -= ev.marg_info;
        self.sum_vec -= ev.marg_vec;
    }

    /// What reports of information `(lambda, eta)` about one node say about the site.
    fn marginal(&self, lambda: &Matrix2<f64>, eta: &Vector2<f64>) -> Option<(Matrix2<f64>, Vector2<f64>)> {
        let s = self.spread_info;
        let b = (lambda + s).try_inverse()?;
        let info = s - s * b * s;
        Some((0.5 * (info + info.transpose()), s * b * eta))
    }

    /// The site's channel and its covariance, from every node's reports.
    pub fn site(&self) -> Option<(Vector2<f64>, Matrix2<f64>)> {
        let cov = (self.prior_info + self.sum_info).try_inverse()?;
        Some((cov * (self.prior_vec + self.sum_vec), cov))
    }

    /// The covariance of two different nodes' channels: they share the site's, so with
    /// `θ_j | θ̄ ~ N(B_j (S θ̄ + η_j), B_j)`, `Cov(θ_a, θ_b) = K_a Σ̄ K_bᵀ`, `K_j = B_j S`, `Σ̄` the
    /// site's covariance (and `Var θ_j = B_j + K_j Σ̄ K_jᵀ`, what [`Self::node`] gives).
    pub fn cross(&self, a: &NodeEvidence, b: &NodeEvidence) -> Option<Matrix2<f64>> {
        let (_, site_cov) = self.site()?;
        let gain = |ev: &NodeEvidence| (ev.lambda + self.spread_info).try_inverse().map(|b| b * self.spread_info);
        let c = gain(a)? * site_cov * gain(b)?.transpose();
        c.iter().all(|v| v.is_finite()).then_some(c)
    }

    /// Node `ev`'s channel and its covariance: the site from the other nodes, widened by the
    /// spread, as its prior; its own reports on top.
    pub fn node(&self, ev: &NodeEvidence) -> Option<(Vector2<f64>, Matrix2<f64>)> {
        let others_info = self.prior_info + self.sum_info - ev.marg_info;
        let others_cov = others_info.try_inverse()?;
        let others_mean = others_cov * (self.prior_vec + self.sum_vec - ev.marg_vec);
        let prior_info = (others_cov + self.spread).try_inverse()?;
        let cov = (prior_info + ev.lambda).try_inverse()?;
        let mean = cov * (prior_info * others_mean + ev.eta);
        let cov = 0.5 * (cov + cov.transpose());
        (mean.iter().chain(cov.iter()).all(|v| v.is_finite()) && cov[(0, 0)] > 0.0 && cov[(1, 1)] > 0.0)
            .then_some((mean, cov))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    fn pool() -> SitePool {
        SitePool::new(Vector2::new(-40.0, 2.0), Vector2::new(10.0, 0.6), Vector2::new(4.0, 0.3)).unwrap()
    }

    /// One node heard over a narrow span of ranges cannot separate P0 from γ; twelve nodes heard
    /// from different ranges can: each node's pooled estimate is consistent and closer to its own
    /// channel than the same node estimated alone from the same reports and prior.
    #[test]
    fn nodes_heard_from_different_ranges_separate_p0_from_gamma() {
        let (site_p0, site_gamma) = (-58.0, 1.7);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut misses = 0;
        let (mut err2_pooled, mut err2_alone) = (0.0, 0.0);
        let prior = crate::estimation::channel_est::ChannelPrior::default();
        for trial in 0..30 {
            let mut alone =
                [crate::estimation::channel_est::ChannelEstimate::from_prior(None, None, -40.0, 2.0, &prior); 12];
            let mut p = pool();
            let mut ev = [NodeEvidence::default(); 12];
            let truth: Vec<Vector2<f64>> = (0..12)
                .map(|_| {
                    Vector2::new(
                        site_p0 + 2.0 * rng.sample::<f64, _>(StandardNormal),
                        site_gamma + 0.15 * rng.sample::<f64, _>(StandardNormal),
                    )
                })
                .collect();
            for (j, e) in ev.iter_mut().enumerate() {
                // Node j is heard around 3 + 1.2 j m, ± 10 %.
                for _ in 0..40 {
                    let d: f64 = (3.0 + 1.2 * j as f64) * rng.random_range(0.9..1.1);
                    let lg = d.log10();
                    let y = truth[j].x - 10.0 * truth[j].y * lg + 3.0 * rng.sample::<f64, _>(StandardNormal);
                    assert!(p.add(e, lg, y, 9.0));
                    alone[j].update(d, y, 9.0).unwrap();
                }
            }
            let (site, site_cov) = p.site().unwrap();
            assert!((site.y - site_gamma).abs() < 4.0 * site_cov[(1, 1)].sqrt() + 0.05, "trial {trial}: {site}");
            for ((e, th), a) in ev.iter().zip(&truth).zip(&alone) {
                let (m, c) = p.node(e).unwrap();
                let err = m - th;
                err2_pooled += err.y * err.y;
                err2_alone += (a.theta.y - th.y).powi(2);
                let nees = (err.transpose() * c.try_inverse().unwrap() * err)[0];
                if nees > 9.21 {
                    misses += 1;
                }
            }
        }
        assert!(misses <= 12, "{misses} of 360 node estimates outside their 99 % region");
        let (rms_pooled, rms_alone) = ((err2_pooled / 360.0).sqrt(), (err2_alone / 360.0).sqrt());
        assert!(rms_pooled < 0.6 * rms_alone, "γ error RMS pooled {rms_pooled} vs alone {rms_alone}");
    }

    /// The leave-one-out posterior of a node is the marginal of the joint one: its covariance is
    /// `B_j + K_j Σ̄ K_jᵀ`, the diagonal block whose off-diagonal blocks [`SitePool::cross`] gives;
    /// and the joint covariance of the nodes is positive definite.
    #[test]
    fn the_cross_covariance_completes_the_nodes_joint_posterior() {
        let mut p = pool();
        let mut ev = [NodeEvidence::default(); 4];
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for (j, e) in ev.iter_mut().enumerate() {
            for _ in 0..30 {
                let d: f64 = (2.0 + 3.0 * j as f64) * rng.random_range(0.9..1.1);
                assert!(p.add(
                    e,
                    d.log10(),
                    -50.0 - 22.0 * d.log10() + 3.0 * rng.sample::<f64, _>(StandardNormal),
                    9.0
                ));
            }
        }
        let (_, site_cov) = p.site().unwrap();
        let mut joint = nalgebra::SMatrix::<f64, 8, 8>::zeros();
        for a in 0..4 {
            let (_, c) = p.node(&ev[a]).unwrap();
            let k = (ev[a].lambda + p.spread_info).try_inverse().unwrap() * p.spread_info;
            let b = (ev[a].lambda + p.spread_info).try_inverse().unwrap();
            let want = b + k * site_cov * k.transpose();
            assert!((c - want).norm() < 1e-9 * c.norm(), "node {a}: {c} vs {want}");
            for bb in 0..4 {
                let blk = if a == bb { c } else { p.cross(&ev[a], &ev[bb]).unwrap() };
                joint.fixed_view_mut::<2, 2>(2 * a, 2 * bb).copy_from(&blk);
            }
        }
        assert!((joint - joint.transpose()).norm() < 1e-9 * joint.norm());
        assert!(joint.cholesky().is_some(), "the joint covariance is positive definite");
        // Nodes share the site: their errors are positively correlated.
        let c01 = p.cross(&ev[0], &ev[1]).unwrap();
        assert!(c01[(0, 0)] > 0.0 && c01[(1, 1)] > 0.0);
    }

    /// Without reports a node's estimate is the site's prior widened by the spread; adding and
    /// removing a node's evidence leaves the site as it was.
    #[test]
    fn no_evidence_is_the_prior_and_removal_undoes_a_node() {
        let mut p = pool();
        let (m, c) = p.node(&NodeEvidence::default()).unwrap();
        assert!((m - Vector2::new(-40.0, 2.0)).norm() < 1e-9);
        assert!((c[(0, 0)] - (100.0 + 16.0)).abs() < 1e-9 && (c[(1, 1)] - (0.36 + 0.09)).abs() < 1e-9);
        let before = p.site().unwrap();
        let mut e = NodeEvidence::default();
        assert!(p.add(&mut e, 1.0, -70.0, 9.0));
        assert!(!p.add(&mut e, f64::NAN, -70.0, 9.0));
        assert_ne!(p.site().unwrap().0, before.0);
        p.remove(&e);
        let after = p.site().unwrap();
        assert!((after.0 - before.0).norm() < 1e-9 && (after.1 - before.1).norm() < 1e-9);
    }
}
