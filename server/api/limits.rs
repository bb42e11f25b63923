//! Rate limits: a token bucket per key (a source address for calls without a valid token, a
//! token's name for the rest). Over the limit a call is answered 429 with `Retry-After`. The
//! e-stop is never limited. The table is bounded: past [`MAX_KEYS`] keys, buckets that have
//! refilled (idle callers) are dropped.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Most keys kept before idle ones are dropped.
pub const MAX_KEYS: usize = 10_000;

/// One limit: `rate_per_s` sustained, bursts of twice that.
#[derive(Debug)]
pub struct RateLimiter {
    rate_per_s: f64,
    burst: f64,
    buckets: Mutex<HashMap<String, (f64, Instant)>>,
}

impl RateLimiter {
    pub fn new(rate_per_s: f64) -> RateLimiter {
        RateLimiter {
            rate_per_s,
            burst: (2.0 * rate_per_s).max(1.0),
            buckets: Mutex::new(HashMap::new()),
        }
    }

    /// Takes one call from `key`'s bucket; `Err(wait)` when it is empty (retry after `wait`).
    pub fn check(&self, key: &str) -> Result<(), Duration> {
        self.check_at(key, Instant::now())
    }

    fn check_at(&self, key: &str, now: Instant) -> Result<(), Duration> {
        let mut buckets = self.buckets.lock().unwrap_or_else(|p| p.into_inner());
        if buckets.len() >= MAX_KEYS && !buckets.contains_key(key) {
            let (rate, burst) = (self.rate_per_s, self.burst);
            buckets.retain(|_, (level, at)| {
                *level + now.saturating_duration_since(*at).as_secs_f64() * rate < burst
            });
            if buckets.len() >= MAX_KEYS {
                // Every key is busy: the newcomer shares one bucket with the others over the cap.
                return self.take(&mut buckets, "(overflow)", now);
            }
        }
        self.take(&mut buckets, key, now)
    }

    fn take(
        &self,
        buckets: &mut HashMap<String, (f64, Instant)>,
        key: &str,
        now: Instant,
    ) -> Result<(), Duration> {
        let (level, at) = buckets.entry(key.to_string()).or_insert((self.burst, now));
        let refilled = (*level
            + now.saturating_duration_since(*at).as_secs_f64() * self.rate_per_s)
            .min(self.burst);
        *at = now;
        if refilled >= 1.0 {
            *level = refilled - 1.0;
            Ok(())
        } else {
            *level = refilled;
            Err(Duration::from_secs_f64((1.0 - refilled) / self.rate_per_s))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_burst_then_the_sustained_rate() {
        let limiter = RateLimiter::new(10.0);
        let t0 = Instant::now();
        let allowed = (0..100)
            .filter(|_| limiter.check_at("a", t0).is_ok())
            .count();
        assert_eq!(allowed, 20, "the burst is twice the rate");
        let wait = limiter.check_at("a", t0).unwrap_err();
        assert!(
            wait > Duration::ZERO && wait <= Duration::from_millis(100),
            "{wait:?}"
        );
        // One second later, ten more.
        let t1 = t0 + Duration::from_secs(1);
        let allowed = (0..100)
            .filter(|_| limiter.check_at("a", t1).is_ok())
            .count();
        assert_eq!(allowed, 10);
        // Another key has its own bucket.
        assert!(limiter.check_at("b", t1).is_ok());
    }

    #[test]
    fn the_table_stays_bounded() {
        let limiter = RateLimiter::new(1.0);
        let t0 = Instant::now();
        for i in 0..(MAX_KEYS + 500) {
            let _ = limiter.check_at(&format!("k{i}"), t0);
        }
        assert!(limiter.buckets.lock().unwrap().len() <= MAX_KEYS + 1);
    }
}
