//! Token-bucket rate limits: one bucket per token, or per client IP when no token is configured.
//!
//! A bucket holds up to `burst` requests and refills at `requests_per_s`; a request takes one. An
//! empty bucket answers with the whole seconds until one request is available again (at least 1),
//! which becomes the `Retry-After` header of the 429.

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::Mutex;
use std::time::Instant;

use super::AuthError;

/// Requests per second and burst size of one bucket.
///
/// The default, 1000 requests/s with a burst of 2000, is far above what a reference node or a
/// browser sends, and above the load generator's 200 batches/s at 100 000 reports/s with batches
/// of 500. [`RateLimit::UNLIMITED`] (`requests_per_s = inf`) turns the limit off.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateLimit {
    pub requests_per_s: f64,
    pub burst: u32,
    /// Failed authentications (401) from one address within [`AUTH_FAILURE_WINDOW_S`] after
    /// which every further attempt from it is answered 429 until the window ends.
    pub auth_failures_per_min: u32,
}

impl Default for RateLimit {
    fn default() -> Self {
        RateLimit { requests_per_s: 1000.0, burst: 2000, auth_failures_per_min: AUTH_FAILURES_PER_WINDOW }
    }
}

impl RateLimit {
    /// No limit at all.
    pub const UNLIMITED: RateLimit =
        RateLimit { requests_per_s: f64::INFINITY, burst: u32::MAX, auth_failures_per_min: AUTH_FAILURES_PER_WINDOW };

    /// Whether this limit lets everything through.
    pub fn is_unlimited(&self) -> bool {
        self.requests_per_s == f64::INFINITY
    }

    pub(super) fn validate(&self) -> Result<(), AuthError> {
        if self.requests_per_s.is_nan() || self.requests_per_s <= 0.0 {
            return Err(AuthError::RateLimit(format!(
                "requests per second must be a number above 0 (or inf for no limit), got {}",
                self.requests_per_s
            )));
        }
        if self.burst == 0 {
            return Err(AuthError::RateLimit("the burst must be at least 1 request".to_string()));
        }
        if self.auth_failures_per_min == 0 {
            return Err(AuthError::RateLimit("the failed authentications allowed must be at least 1".to_string()));
        }
        Ok(())
    }
}

/// One token bucket; starts full at its first use.
#[derive(Debug, Default, Clone)]
pub(super) struct Bucket {
    tokens: f64,
    last: Option<Instant>,
}

impl Bucket {
    /// Takes one request at `now`, or says how many whole seconds (≥ 1) until one is available.
    pub(super) fn take(&mut self, limit: &RateLimit, now: Instant) -> Result<(), u64> {
        if limit.is_unlimited() {
            return Ok(());
        }
        let burst = f64::from(limit.burst);
        self.tokens = match self.last {
            None => burst,
            Some(last) => {
                (self.tokens + now.saturating_duration_since(last).as_secs_f64() * limit.requests_per_s).min(burst)
            }
        };
        self.last = Some(now);
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            Ok(())
        } else {
            let wait = (1.0 - self.tokens) / limit.requests_per_s;
            Err((wait.ceil() as u64).max(1))
        }
    }

    /// Whether the bucket would be full at `now` (its client has been idle long enough).
    fn is_full(&self, limit: &RateLimit, now: Instant) -> bool {
        match self.last {
            None => true,
            Some(last) => {
                self.tokens + now.saturating_duration_since(last).as_secs_f64() * limit.requests_per_s
                    >= f64::from(limit.burst)
            }
        }
    }
}

/// Most client IPs tracked at once; beyond this, new IPs share one overflow bucket.
pub(super) const MAX_TRACKED_IPS: usize = 4096;

/// Per-IP buckets for a server without tokens (bounded memory).
#[derive(Debug, Default)]
pub(super) struct IpBuckets {
    state: Mutex<IpState>,
}

#[derive(Debug, Default)]
struct IpState {
    by_ip: HashMap<IpAddr, Bucket>,
    overflow: Bucket,
}

impl IpBuckets {
    /// Takes one request for `ip` at `now`. When [`MAX_TRACKED_IPS`] are tracked, idle (full)
    /// buckets are forgotten first; if none is idle, the new IP uses the shared overflow bucket.
    pub(super) fn take(&self, ip: IpAddr, limit: &RateLimit, now: Instant) -> Result<(), u64> {
        if limit.is_unlimited() {
            return Ok(());
        }
        // A poisoned lock only means another request panicked mid-update; the buckets stay usable.
        let mut state = self.state.lock().unwrap_or_else(|e| e.into_inner());
        let st = &mut *state;
        if !st.by_ip.contains_key(&ip) && st.by_ip.len() >= MAX_TRACKED_IPS {
            st.by_ip.retain(|_, b| !b.is_full(limit, now));
            if st.by_ip.len() >= MAX_TRACKED_IPS {
                return st.overflow.take(limit, now);
            }
        }
        st.by_ip.entry(ip).or_default().take(limit, now)
    }

    #[cfg(test)]
    fn tracked(&self) -> usize {
        self.state.lock().unwrap().by_ip.len()
    }
}

/// The default of [`RateLimit::auth_failures_per_min`].
pub const AUTH_FAILURES_PER_WINDOW: u32 = 20;
/// The window of [`AUTH_FAILURES_PER_WINDOW`], seconds.
pub(super) const AUTH_FAILURE_WINDOW_S: u64 = 60;

/// Failed authentications per client IP: a fixed window per address, opened by its first
/// failure (bounded memory like [`IpBuckets`]).
#[derive(Debug, Default)]
pub(super) struct AuthFailures {
    state: Mutex<FailState>,
}

#[derive(Debug, Default)]
struct FailState {
    by_ip: HashMap<IpAddr, (Instant, u32)>,
    /// Shared by new addresses while [`MAX_TRACKED_IPS`] windows are open.
    overflow: Option<(Instant, u32)>,
}

fn window_open(w: &(Instant, u32), now: Instant) -> bool {
    now.saturating_duration_since(w.0).as_secs() < AUTH_FAILURE_WINDOW_S
}

/// Seconds (≥ 1) until the window `w` ends, if its address is throttled now (`limit` failures
/// per window).
fn throttled(w: &(Instant, u32), now: Instant, limit: u32) -> Option<u64> {
    (window_open(w, now) && w.1 >= limit)
        .then(|| (AUTH_FAILURE_WINDOW_S - now.saturating_duration_since(w.0).as_secs()).max(1))
}

impl AuthFailures {
    /// Whether `ip` has failed too often: the seconds until it may try again.
    pub(super) fn check(&self, ip: IpAddr, now: Instant, limit: u32) -> Result<(), u64> {
        let st = self.state.lock().unwrap_or_else(|e| e.into_inner());
        match st.by_ip.get(&ip).or(st.overflow.as_ref()).and_then(|w| throttled(w, now, limit)) {
            Some(s) => Err(s),
            None => Ok(()),
        }
    }

    /// One more failed authentication from `ip`.
    pub(super) fn record(&self, ip: IpAddr, now: Instant) {
        let mut state = self.state.lock().unwrap_or_else(|e| e.into_inner());
        let st = &mut *state;
        if !st.by_ip.contains_key(&ip) && st.by_ip.len() >= MAX_TRACKED_IPS {
            st.by_ip.retain(|_, w| window_open(w, now));
        }
        let w = if st.by_ip.contains_key(&ip) || st.by_ip.len() < MAX_TRACKED_IPS {
            st.by_ip.entry(ip).or_insert((now, 0))
        } else {
            st.overflow.get_or_insert((now, 0))
        };
        if !window_open(w, now) {
            *w = (now, 0);
        }
        w.1 = w.1.saturating_add(1);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::net::Ipv4Addr;
    use std::time::Duration;

    #[test]
    fn bucket_allows_burst_then_refills_at_rate() {
        let lim = RateLimit { requests_per_s: 2.0, burst: 3, ..RateLimit::default() };
        let t0 = Instant::now();
        let mut b = Bucket::default();
        for _ in 0..3 {
            assert_eq!(b.take(&lim, t0), Ok(()));
        }
        assert_eq!(b.take(&lim, t0), Err(1), "0.5 s until the next request, rounded up to 1");
        assert_eq!(b.take(&lim, t0 + Duration::from_millis(400)), Err(1));
        assert_eq!(b.take(&lim, t0 + Duration::from_millis(500)), Ok(()));
        // long idle: refills to the burst, not beyond
        let later = t0 + Duration::from_secs(100);
        for _ in 0..3 {
            assert_eq!(b.take(&lim, later), Ok(()));
        }
        assert!(b.take(&lim, later).is_err());
    }

    #[test]
    fn retry_after_is_whole_seconds_until_a_request_is_available() {
        let lim = RateLimit { requests_per_s: 0.25, burst: 1, ..RateLimit::default() };
        let t0 = Instant::now();
        let mut b = Bucket::default();
        assert_eq!(b.take(&lim, t0), Ok(()));
        assert_eq!(b.take(&lim, t0), Err(4));
        assert_eq!(b.take(&lim, t0 + Duration::from_millis(1500)), Err(3), "2.5 s left → 3");
    }

    #[test]
    fn auth_failures_throttle_an_address_for_the_rest_of_its_window() {
        let f = AuthFailures::default();
        let t0 = Instant::now();
        let a = IpAddr::V4(Ipv4Addr::new(10, 0, 0, 1));
        let b = IpAddr::V4(Ipv4Addr::new(10, 0, 0, 2));
        for _ in 0..AUTH_FAILURES_PER_WINDOW {
            assert_eq!(f.check(a, t0, AUTH_FAILURES_PER_WINDOW), Ok(()));
            f.record(a, t0);
        }
        assert_eq!(
            f.check(a, t0 + Duration::from_secs(15), AUTH_FAILURES_PER_WINDOW),
            Err(45),
            "until the window ends"
        );
        assert_eq!(f.check(b, t0, AUTH_FAILURES_PER_WINDOW), Ok(()), "another address is not throttled");
        assert_eq!(
            f.check(a, t0 + Duration::from_secs(AUTH_FAILURE_WINDOW_S), AUTH_FAILURES_PER_WINDOW),
            Ok(()),
            "a new window"
        );
        f.record(a, t0 + Duration::from_secs(AUTH_FAILURE_WINDOW_S));
        assert_eq!(f.check(a, t0 + Duration::from_secs(AUTH_FAILURE_WINDOW_S), AUTH_FAILURES_PER_WINDOW), Ok(()));
    }

    #[test]
    fn unlimited_never_refuses() {
        let mut b = Bucket::default();
        let now = Instant::now();
        assert!((0..100_000).all(|_| b.take(&RateLimit::UNLIMITED, now).is_ok()));
    }

    #[test]
    fn ip_buckets_are_separate_and_bounded() {
        let lim = RateLimit { requests_per_s: 1.0, burst: 1, ..RateLimit::default() };
        let ips = IpBuckets::default();
        let now = Instant::now();
        let a = IpAddr::V4(Ipv4Addr::new(10, 0, 0, 1));
        let b = IpAddr::V4(Ipv4Addr::new(10, 0, 0, 2));
        assert!(ips.take(a, &lim, now).is_ok());
        assert!(ips.take(a, &lim, now).is_err());
        assert!(ips.take(b, &lim, now).is_ok(), "another client has its own bucket");

        for i in 0..(MAX_TRACKED_IPS as u32 + 10) {
            let _ = ips.take(IpAddr::V4(Ipv4Addr::from(0x0b00_0000 + i)), &lim, now);
        }
        assert_eq!(ips.tracked(), MAX_TRACKED_IPS, "busy buckets are kept, newcomers overflow");
        // the overflow bucket is shared: its one request is used up by the newcomers above
        let newcomer = IpAddr::V4(Ipv4Addr::new(12, 0, 0, 1));
        assert!(ips.take(newcomer, &lim, now).is_err());
        // once the tracked clients are idle, their buckets are forgotten and newcomers get their own
        let idle = now + Duration::from_secs(5);
        assert!(ips.take(newcomer, &lim, idle).is_ok());
        assert_eq!(ips.tracked(), 1);
    }
}
