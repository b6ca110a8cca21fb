//! The paper's least-squares ranging baseline and the plain moving-mean baseline, per link
//! (docs/METHOD.md eq. 4–5 inverted over a window; the paper's "least squares ranging" row).
//!
//! * [`LsRanging`]: the distance that best fits the last M seconds of samples through the channel
//!   model. `Σ (y_k − P0 + 10γ·log10 d)²` is minimised in closed form at
//!   `log10 d = (P0 − ȳ)/(10γ)`, ȳ the window mean. Its σ propagates the variance of ȳ under the
//!   noise model (white σv plus Gauss–Markov σφ, T; see [`mean_variance_db2`]) through the model.
//! * [`BaselineMean`]: invert each sample, then the moving mean of the *distances* (the plain
//!   yardstick of issue 3; biased upward by Jensen's inequality, which is the point of a yardstick).
//!
//! Both keep their samples in a fixed-capacity [`Ring`] (no heap): when more than its capacity of
//! samples fall inside the window, the oldest are overwritten, so the window is then the last
//! `CAPACITY` samples (6.4 s at 10 Hz with the default 64 — longer than any sensible window).

use super::NumError;
use super::channel::{Channel, LN10, MIN_DISTANCE_M};
use super::params::NoiseParams;

/// Default ring capacity (samples per link window).
pub const WINDOW_CAPACITY: usize = 64;

/// Fixed-capacity ring buffer; pushing into a full ring overwrites the oldest element.
#[derive(Debug, Clone, Copy)]
pub struct Ring<T: Copy + Default, const N: usize> {
    buf: [T; N],
    head: usize,
    len: usize,
}

impl<T: Copy + Default, const N: usize> Default for Ring<T, N> {
    fn default() -> Self {
        Self { buf: [T::default(); N], head: 0, len: 0 }
    }
}

impl<T: Copy + Default, const N: usize> Ring<T, N> {
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn is_full(&self) -> bool {
        self.len == N
    }

    pub fn clear(&mut self) {
        self.len = 0;
        self.head = 0;
    }

    /// Append; returns `true` when the oldest element was overwritten.
    pub fn push(&mut self, v: T) -> bool {
        let tail = (self.head + self.len) % N;
        self.buf[tail] = v;
        if self.len == N {
            self.head = (self.head + 1) % N;
            true
        } else {
            self.len += 1;
            false
        }
    }

    /// The oldest element.
    pub fn front(&self) -> Option<&T> {
        (self.len > 0).then(|| &self.buf[self.head])
    }

    /// Drop the oldest element.
    pub fn pop_front(&mut self) -> Option<T> {
        if self.len == 0 {
            return None;
        }
        let v = self.buf[self.head];
        self.head = (self.head + 1) % N;
        self.len -= 1;
        Some(v)
    }

    /// Drop oldest elements while `old` holds for them.
    pub fn drop_while(&mut self, mut old: impl FnMut(&T) -> bool) {
        while let Some(v) = self.front() {
            if !old(v) {
                break;
            }
            self.pop_front();
        }
    }

    /// Oldest to newest.
    pub fn iter(&self) -> impl Iterator<Item = &T> + Clone + '_ {
        (0..self.len).map(move |i| &self.buf[(self.head + i) % N])
    }
}

/// Variance (dB²) of the mean of `n` samples spaced `dt` apart, of white noise σv plus a
/// Gauss–Markov process (σφ, T): `σv²/n + σφ²/n²·Σ_ij a^|i−j|`, `a = e^{−dt/T}`.
pub fn mean_variance_db2(noise: &NoiseParams, n: usize, dt: f64) -> f64 {
    let nf = n.max(1) as f64;
    let (a, _) = noise.gauss_markov_step(dt);
    // Σ_ij a^|i−j| = n + 2·Σ_{k=1}^{n−1} (n−k)·a^k = n + 2a·(n(1−a) − (1 − a^n)) / (1−a)².
    let pairs = if (1.0 - a) < 1e-9 {
        nf * nf
    } else {
        nf + 2.0 * a * (nf * (1.0 - a) - (1.0 - a.powi(n as i32))) / ((1.0 - a) * (1.0 - a))
    };
    let sv2 = noise.sigma_v_db * noise.sigma_v_db;
    let sp2 = noise.sigma_phi_db * noise.sigma_phi_db;
    sv2 / nf + sp2 * pairs / (nf * nf)
}

/// Mean spacing of the samples in a window of `n` spanning `span` seconds (0 for one sample).
fn spacing(span: f64, n: usize) -> f64 {
    if n > 1 { span / (n - 1) as f64 } else { 0.0 }
}

/// The paper's least-squares ranging over the last `window_s` seconds of one link.
#[derive(Debug, Clone, Copy)]
pub struct LsRanging {
    win: Ring<(f64, f64), WINDOW_CAPACITY>,
    window_s: f64,
}

impl LsRanging {
    pub fn new(window_s: f64) -> Self {
        Self { win: Ring::default(), window_s }
    }

    /// Add sample `y` at `t`; samples older than `t − window_s` leave the window.
    pub fn push(&mut self, t: f64, y: f64) -> Result<(), NumError> {
        if !(t.is_finite() && y.is_finite()) {
            return Err(NumError::NonFinite("LS ranging sample"));
        }
        let cut = t - self.window_s;
        self.win.drop_while(|&(tk, _)| tk <= cut);
        self.win.push((t, y));
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.win.len()
    }

    pub fn is_empty(&self) -> bool {
        self.win.is_empty()
    }

    /// Time of the newest sample.
    pub fn t_last(&self) -> Option<f64> {
        self.win.iter().last().map(|s| s.0)
    }

    /// `(d, σ_d)`: the least-squares distance of the window and its standard deviation.
    pub fn estimate(&self, ch: &Channel, noise: &NoiseParams) -> Result<(f64, f64), NumError> {
        let n = self.win.len();
        if n == 0 {
            return Err(NumError::TooFew { have: 0, need: 1 });
        }
        let mean = self.win.iter().map(|s| s.1).sum::<f64>() / n as f64;
        let (t0, t1) = (self.win.front().map_or(0.0, |s| s.0), self.t_last().unwrap_or(0.0));
        let d = ch.distance(mean);
        let var_mean = mean_variance_db2(noise, n, spacing(t1 - t0, n));
        let sigma = ch.distance_sigma(d, var_mean.sqrt());
        if !(d.is_finite() && sigma.is_finite()) {
            return Err(NumError::NonFinite("LS ranging estimate"));
        }
        Ok((d, sigma))
    }
}

/// The plain baseline: moving mean of per-sample inverted distances over `window_s` seconds.
#[derive(Debug, Clone, Copy)]
pub struct BaselineMean {
    win: Ring<(f64, f64), WINDOW_CAPACITY>,
    window_s: f64,
}

impl BaselineMean {
    pub fn new(window_s: f64) -> Self {
        Self { win: Ring::default(), window_s }
    }

    /// Invert `y` through `ch` and add the distance at `t`.
    pub fn push(&mut self, t: f64, y: f64, ch: &Channel) -> Result<(), NumError> {
        if !(t.is_finite() && y.is_finite()) {
            return Err(NumError::NonFinite("baseline sample"));
        }
        let cut = t - self.window_s;
        self.win.drop_while(|&(tk, _)| tk <= cut);
        self.win.push((t, ch.distance(y)));
        Ok(())
    }

    pub fn t_last(&self) -> Option<f64> {
        self.win.iter().last().map(|s| s.0)
    }

    /// `(d, σ_d)`: the mean distance, σ = sample standard deviation / √n (with one sample, the
    /// model's per-sample σ of `σv² + σφ²` propagated through the inverse).
    pub fn estimate(&self, ch: &Channel, noise: &NoiseParams) -> Result<(f64, f64), NumError> {
        let n = self.win.len();
        if n == 0 {
            return Err(NumError::TooFew { have: 0, need: 1 });
        }
        let nf = n as f64;
        let mean = self.win.iter().map(|s| s.1).sum::<f64>() / nf;
        let sigma = if n >= 2 {
            let ss = self.win.iter().map(|s| (s.1 - mean) * (s.1 - mean)).sum::<f64>();
            (ss / (nf - 1.0) / nf).sqrt()
        } else {
            ch.distance_sigma(mean, noise.folded_variance_db2().sqrt())
        };
        // A constant RSS gives σ = 0; floor at the quantisation of 1 dB so weights stay finite.
        let floor = mean * LN10 * 0.29 / (10.0 * ch.gamma) / nf.sqrt();
        Ok((mean.max(MIN_DISTANCE_M), sigma.max(floor).max(1e-3)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn ring_overwrites_oldest_when_full() {
        let mut r: Ring<u32, 4> = Ring::default();
        for i in 0..4 {
            assert!(!r.push(i));
        }
        assert!(r.push(4));
        assert_eq!(r.iter().copied().collect::<Vec<_>>(), vec![1, 2, 3, 4]);
        r.drop_while(|&v| v < 3);
        assert_eq!(r.iter().copied().collect::<Vec<_>>(), vec![3, 4]);
    }

    #[test]
    fn ls_is_exact_on_noiseless_samples_and_windows_by_time() {
        let ch = Channel::new(-40.0, 2.5);
        let noise = NoiseParams::default();
        let mut ls = LsRanging::new(1.0);
        for k in 0..30 {
            let t = k as f64 * 0.1;
            ls.push(t, ch.rssi(if t < 1.95 { 5.0 } else { 20.0 })).unwrap();
        }
        // Window (1.9, 2.9]: samples at 2.0..2.9, all at 20 m.
        assert_eq!(ls.len(), 10);
        let (d, s) = ls.estimate(&ch, &noise).unwrap();
        assert_relative_eq!(d, 20.0, max_relative = 1e-12);
        assert!(s > 0.0 && s.is_finite());
    }

    #[test]
    fn mean_variance_matches_brute_force() {
        let noise = NoiseParams { sigma_v_db: 2.0, sigma_phi_db: 3.0, tau_s: 1.5, q_d: 1.0 };
        for n in [1usize, 2, 7, 40] {
            let dt = 0.1;
            let a = (-dt / noise.tau_s).exp();
            let mut s = 0.0;
            for i in 0..n {
                for j in 0..n {
                    s += a.powi((i as i32 - j as i32).abs());
                }
            }
            let want = 4.0 / n as f64 + 9.0 * s / (n * n) as f64;
            assert_relative_eq!(mean_variance_db2(&noise, n, dt), want, max_relative = 1e-10);
        }
    }

    #[test]
    fn baseline_averages_distances_not_rss() {
        let ch = Channel::new(-40.0, 2.0);
        let noise = NoiseParams::default();
        let mut b = BaselineMean::new(1.0);
        b.push(0.0, ch.rssi(10.0), &ch).unwrap();
        b.push(0.1, ch.rssi(30.0), &ch).unwrap();
        let (d, _) = b.estimate(&ch, &noise).unwrap();
        assert_relative_eq!(d, 20.0, max_relative = 1e-12);
        assert!(b.push(0.2, f64::NAN, &ch).is_err());
    }
}
