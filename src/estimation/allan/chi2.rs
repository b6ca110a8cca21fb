//! χ² quantiles for the Allan-variance confidence interval of docs/METHOD.md eq. 7.
//!
//! `χ²_p(F)` solves `P(F/2, x/2) = p`, P the regularised lower incomplete gamma function, computed
//! by its series (x < a + 1) or its continued fraction (Numerical Recipes §6.2), with ln Γ from a
//! Lanczos approximation. The start is the Wilson–Hilferty approximation, refined by safeguarded
//! Newton steps; for F > 10⁵ Wilson–Hilferty alone is accurate to far better than the CI needs.

use crate::estimation::NumError;

/// ln Γ(x) for x > 0 (Lanczos, g = 7, 9 terms; relative error ~1e-15).
pub(crate) fn ln_gamma(x: f64) -> f64 {
    const G: f64 = 7.0;
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        // Reflection: Γ(x)Γ(1−x) = π / sin(πx).
        let pi = std::f64::consts::PI;
        return (pi / (pi * x).sin()).abs().ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = C[0];
    let t = x + G + 0.5;
    for (i, c) in C.iter().enumerate().skip(1) {
        a += c / (x + i as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// Regularised lower incomplete gamma P(a, x), a > 0, x ≥ 0.
pub(crate) fn gamma_p(a: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    let ln_pre = a * x.ln() - x - ln_gamma(a);
    if x < a + 1.0 {
        // Series: P = e^{−x} x^a / Γ(a+1) · Σ x^n / ((a+1)…(a+n)).
        let mut term = 1.0 / a;
        let mut sum = term;
        let mut ap = a;
        for _ in 0..10_000 {
            ap += 1.0;
            term *= x / ap;
            sum += term;
            if term.abs() < sum.abs() * 1e-16 {
                break;
            }
        }
        (sum.ln() + ln_pre).exp().min(1.0)
    } else {
        // Continued fraction for Q = 1 − P (modified Lentz).
        let tiny = 1e-300;
        let mut b = x + 1.0 - a;
        let mut c = 1.0 / tiny;
        let mut d = 1.0 / b;
        let mut h = d;
        for i in 1..10_000 {
            let an = -(i as f64) * (i as f64 - a);
            b += 2.0;
            d = an * d + b;
            if d.abs() < tiny {
                d = tiny;
            }
            c = b + an / c;
            if c.abs() < tiny {
                c = tiny;
            }
            d = 1.0 / d;
            let del = d * c;
            h *= del;
            if (del - 1.0).abs() < 1e-16 {
                break;
            }
        }
        (1.0 - (ln_pre + h.ln()).exp()).max(0.0)
    }
}

/// Standard normal quantile (Acklam's rational approximation, refined by one Halley step).
pub(crate) fn normal_quantile(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969683028665376e1,
        2.209460984245205e2,
        -2.759285104469687e2,
        1.383_577_518_672_69e2,
        -3.066479806614716e1,
        2.506628277459239,
    ];
    const B: [f64; 5] =
        [-5.447609879822406e1, 1.615858368580409e2, -1.556989798598866e2, 6.680131188771972e1, -1.328068155288572e1];
    const C: [f64; 6] = [
        -7.784894002430293e-3,
        -3.223964580411365e-1,
        -2.400758277161838,
        -2.549732539343734,
        4.374664141464968,
        2.938163982698783,
    ];
    const D: [f64; 4] = [7.784695709041462e-3, 3.224671290700398e-1, 2.445134137142996, 3.754408661907416];
    let pl = 0.02425;
    let x = if p < pl {
        let q = (-2.0 * p.ln()).sqrt();
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    } else if p <= 1.0 - pl {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    } else {
        let q = (-2.0 * (1.0 - p).ln()).sqrt();
        -(((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    // One Halley step against Φ computed from the incomplete gamma: Φ(x) = (1 ± P(1/2, x²/2))/2.
    let phi = if x >= 0.0 { 0.5 * (1.0 + gamma_p(0.5, x * x / 2.0)) } else { 0.5 * (1.0 - gamma_p(0.5, x * x / 2.0)) };
    let e = phi - p;
    let u = e * (2.0 * std::f64::consts::PI).sqrt() * (x * x / 2.0).exp();
    x - u / (1.0 + x * u / 2.0)
}

/// Wilson–Hilferty approximation of the χ² quantile.
pub(crate) fn chi2_quantile_wh(p: f64, dof: f64) -> f64 {
    let z = normal_quantile(p);
    let k = 2.0 / (9.0 * dof);
    (dof * (1.0 - k + z * k.sqrt()).powi(3)).max(0.0)
}

/// The quantile `χ²_p(F)`: the x with `P(χ²_F ≤ x) = p`, for 0 < p < 1 and F > 0.
pub(crate) fn chi2_quantile(p: f64, dof: f64) -> Result<f64, NumError> {
    let p_ok = p > 0.0 && p < 1.0;
    let dof_ok = dof > 0.0 && dof.is_finite();
    if !(p_ok && dof_ok) {
        return Err(NumError::NonFinite("χ² quantile arguments (need 0 < p < 1, F > 0)"));
    }
    let wh = chi2_quantile_wh(p, dof);
    if dof > 1e5 {
        return Ok(wh);
    }
    let a = dof / 2.0;
    let cdf = |x: f64| gamma_p(a, x / 2.0);
    // Bracket the root, then Newton steps kept inside the bracket (bisection when they leave it).
    let (mut lo, mut hi) = (0.0_f64, wh.max(1.0));
    while cdf(hi) < p {
        lo = hi;
        hi *= 2.0;
        if hi > 1e12 {
            return Err(NumError::NotConverged(0));
        }
    }
    let mut x = if wh > lo && wh < hi { wh } else { 0.5 * (lo + hi) };
    for i in 0..200 {
        let f = cdf(x) - p;
        if f.abs() < 1e-14 {
            return Ok(x);
        }
        if f < 0.0 {
            lo = x;
        } else {
            hi = x;
        }
        // Density of χ²_F at x.
        let ln_pdf = (a - 1.0) * x.ln() - x / 2.0 - a * 2f64.ln() - ln_gamma(a);
        let step = f / ln_pdf.exp();
        let mut next = x - step;
        let inside = next > lo && next < hi && next.is_finite();
        if !inside {
            next = 0.5 * (lo + hi);
        }
        if (next - x).abs() <= 1e-15 * x.max(1e-300) || hi - lo <= 1e-15 * hi {
            return Ok(next);
        }
        x = next;
        if i == 199 {
            return Err(NumError::NotConverged(200));
        }
    }
    Err(NumError::NotConverged(200))
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn ln_gamma_known_values() {
        assert_relative_eq!(ln_gamma(1.0), 0.0, epsilon = 1e-13);
        assert_relative_eq!(ln_gamma(5.0), 24f64.ln(), epsilon = 1e-12);
        assert_relative_eq!(ln_gamma(0.5), std::f64::consts::PI.sqrt().ln(), epsilon = 1e-12);
    }

    #[test]
    fn chi2_quantiles_match_tables() {
        // (p, F, tabulated χ²_p(F)) from standard tables (e.g. NIST/SEMATECH e-Handbook 1.3.6.7.4).
        let table = [
            (0.025, 1.0, 0.000982),
            (0.975, 1.0, 5.024),
            (0.005, 2.0, 0.010025),
            (0.05, 10.0, 3.940),
            (0.95, 10.0, 18.307),
            (0.99, 5.0, 15.086),
            (0.025, 30.0, 16.791),
            (0.975, 30.0, 46.979),
            (0.005, 100.0, 67.328),
            (0.995, 100.0, 140.169),
        ];
        for (p, f, want) in table {
            let got = chi2_quantile(p, f).unwrap();
            let tol = if want < 0.1 { 2e-3 * want } else { 6e-4 + 1e-5 * want };
            assert!((got - want).abs() <= tol, "χ²_{p}({f}) = {got}, table {want}");
        }
    }

    #[test]
    fn wilson_hilferty_is_close_for_large_dof() {
        for p in [0.025, 0.5, 0.975] {
            let exact = chi2_quantile(p, 500.0).unwrap();
            assert_relative_eq!(chi2_quantile_wh(p, 500.0), exact, max_relative = 1e-4);
        }
    }

    #[test]
    fn normal_quantile_known_values() {
        assert_relative_eq!(normal_quantile(0.975), 1.959_963_984_540_054, epsilon = 1e-9);
        assert_relative_eq!(normal_quantile(0.5), 0.0, epsilon = 1e-12);
        assert_relative_eq!(normal_quantile(0.001), -3.090_232_306_167_813_5, epsilon = 1e-9);
    }

    #[test]
    fn bad_arguments_are_errors() {
        assert!(chi2_quantile(0.0, 3.0).is_err());
        assert!(chi2_quantile(0.5, 0.0).is_err());
        assert!(chi2_quantile(f64::NAN, 3.0).is_err());
    }
}
