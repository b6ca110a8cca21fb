//! Sorting error samples for the quantiles and RMSE of `score` (`docs/TRACE_FORMAT.md`, "Scoring"):
//! an LSD radix sort of `f64` in the order of [`f64::total_cmp`].
//!
//! The result is exactly that of `v.sort_by(f64::total_cmp)`: `total_cmp` is a total order under
//! which equal elements have equal bits, so any correct sort gives the same slice. Each value is
//! mapped to a `u64` key whose unsigned order is `total_cmp`'s order, the keys are sorted by 8
//! passes of one byte each (a pass whose byte is the same for every key is skipped), and mapped
//! back. About 10× fewer instructions than the comparison sort on the 10⁵–10⁶ errors of a trace.

/// Below this length the comparison sort is used (the histograms would dominate).
const MIN_RADIX_LEN: usize = 512;

const SIGN: u64 = 1 << 63;

/// `total_cmp`'s key (`bits ^ (sign-extended mask >> 1)` compared as `i64`), as unsigned order.
#[inline]
fn to_key(x: f64) -> u64 {
    let b = x.to_bits();
    (b ^ ((((b as i64) >> 63) as u64) >> 1)) ^ SIGN
}

#[inline]
fn from_key(k: u64) -> f64 {
    let s = k ^ SIGN;
    f64::from_bits(s ^ ((((s as i64) >> 63) as u64) >> 1))
}

/// Sort `v` ascending by [`f64::total_cmp`] (same result as `v.sort_by(f64::total_cmp)`).
pub(super) fn sort_total(v: &mut [f64]) {
    let n = v.len();
    if n < MIN_RADIX_LEN {
        v.sort_by(f64::total_cmp);
        return;
    }
    let mut keys: Vec<u64> = v.iter().map(|&x| to_key(x)).collect();
    let mut hist = [[0usize; 256]; 8];
    for &k in &keys {
        for (d, h) in hist.iter_mut().enumerate() {
            h[((k >> (8 * d)) & 0xff) as usize] += 1;
        }
    }
    let mut tmp = vec![0u64; n];
    for (d, h) in hist.iter().enumerate() {
        if h.contains(&n) {
            continue;
        }
        let mut offset = [0usize; 256];
        let mut sum = 0;
        for (o, &c) in offset.iter_mut().zip(h) {
            *o = sum;
            sum += c;
        }
        for &k in &keys {
            let b = ((k >> (8 * d)) & 0xff) as usize;
            tmp[offset[b]] = k;
            offset[b] += 1;
        }
        std::mem::swap(&mut keys, &mut tmp);
    }
    for (x, &k) in v.iter_mut().zip(&keys) {
        *x = from_key(k);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn equals_the_comparison_sort_bit_for_bit() {
        let mut s = 0x9e3779b97f4a7c15u64;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s
        };
        for n in [0usize, 1, 7, 600, 5000, 70_000] {
            let mut v: Vec<f64> = (0..n)
                .map(|i| match i % 7 {
                    0 => (next() % 10_000) as f64 / 7.0,
                    1 => -((next() % 1000) as f64),
                    2 => f64::from_bits(next()),
                    3 => 0.0,
                    4 => -0.0,
                    5 => (next() % 3) as f64,
                    _ => ((next() % 1_000_000) as f64 * 1e-3).sqrt(),
                })
                .collect();
            let mut want = v.clone();
            want.sort_by(f64::total_cmp);
            sort_total(&mut v);
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&v), bits(&want), "n = {n}");
        }
    }

    #[test]
    fn keys_are_monotone_and_invertible() {
        let xs = [f64::NEG_INFINITY, -1.5, -0.0, 0.0, 1e-300, 2.0, f64::INFINITY, f64::NAN];
        for w in xs.windows(2) {
            assert!(to_key(w[0]) < to_key(w[1]), "{} {}", w[0], w[1]);
        }
        for x in xs {
            assert_eq!(from_key(to_key(x)).to_bits(), x.to_bits());
        }
    }
}
