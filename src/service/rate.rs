//! Each keyed tenant's request rate: a token bucket per tenant, refilled at
//! the configured rate and holding two seconds' worth, so a lab's bursts
//! pass and a runaway client gets 429 with the wait until its next token
//! instead of crowding out the others. Per replica: N replicas allow N
//! times the rate in all, which is what a per-replica limit protects (the
//! replica's own threads).

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::Instant;

use super::ServiceError;
use crate::tenant::Tenant;

/// Seconds of requests a bucket holds.
const BURST_S: f64 = 2.0;

/// The buckets, by tenant.
#[derive(Debug, Default)]
pub struct TenantRates {
    buckets: Mutex<HashMap<Tenant, Bucket>>,
}

#[derive(Debug)]
struct Bucket {
    tokens: f64,
    at: Instant,
}

impl TenantRates {
    /// Takes one request's token of `tenant`'s bucket (`per_s` tokens a
    /// second; 0: unlimited), or says how long to wait.
    pub fn take(&self, tenant: &Tenant, per_s: f64) -> Result<(), ServiceError> {
        if per_s <= 0.0 {
            return Ok(());
        }
        let capacity = (per_s * BURST_S).max(1.0);
        let now = Instant::now();
        let mut buckets = self.buckets.lock().unwrap_or_else(|e| e.into_inner());
        let bucket = buckets.entry(tenant.clone()).or_insert(Bucket {
            tokens: capacity,
            at: now,
        });
        let refill = now.duration_since(bucket.at).as_secs_f64() * per_s;
        bucket.tokens = (bucket.tokens + refill).min(capacity);
        bucket.at = now;
        if bucket.tokens >= 1.0 {
            bucket.tokens -= 1.0;
            Ok(())
        } else {
            let wait_s = (1.0 - bucket.tokens) / per_s;
            Err(ServiceError::RateLimited {
                per_s,
                retry_after_s: wait_s.ceil().max(1.0) as u64,
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tenant_gets_its_burst_then_waits_and_others_are_untouched() {
        let rates = TenantRates::default();
        let (a, b) = (Tenant::named("a"), Tenant::named("b"));
        for _ in 0..10 {
            rates.take(&a, 5.0).unwrap();
        }
        let e = rates.take(&a, 5.0).unwrap_err();
        assert!(
            matches!(
                e,
                ServiceError::RateLimited {
                    retry_after_s: 1,
                    ..
                }
            ),
            "{e:?}"
        );
        rates.take(&b, 5.0).unwrap();
        rates.take(&a, 0.0).unwrap();
    }
}
