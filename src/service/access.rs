//! Who a request is: the tenant its API key names (see [`crate::tenant`]),
//! checked once for both front ends, which hand over the raw header or
//! metadata value and get a [`Tenant`] or the refusal to answer with.

use super::{Service, ServiceError};
use crate::tenant::{key_hash, Tenant};

impl Service {
    /// Who a request is, from the API key it sent (`None`: none). A valid
    /// key names its tenant (and counts against the tenant's request rate);
    /// no key is the open tenant, as long as the server has no keys at
    /// all. Everything else is refused.
    pub async fn authenticate(&self, key: Option<&str>) -> Result<Tenant, ServiceError> {
        match key {
            Some(key) => {
                let tenant = self
                    .store
                    .key_tenant(&key_hash(key))
                    .await?
                    .ok_or_else(|| {
                        ServiceError::Unauthenticated("the API key is not valid (unknown or revoked)".into())
                    })?;
                self.rates.take(&tenant, self.limits.tenant_rate_per_s)?;
                Ok(tenant)
            }
            None if self.store.has_keys().await? => Err(ServiceError::Unauthenticated(
                "this server needs an API key: send it as `Authorization: Bearer KEY` (gRPC: `authorization` metadata)".into(),
            )),
            None => Ok(Tenant::open()),
        }
    }

    /// [`Self::authenticate`] from the raw value of an `Authorization`
    /// header (HTTP) or `authorization` metadata (gRPC): `Bearer KEY`, the
    /// scheme in any case.
    pub async fn authenticate_bearer(
        &self,
        authorization: Option<&[u8]>,
    ) -> Result<Tenant, ServiceError> {
        let key = match authorization {
            None => None,
            Some(value) => Some(
                std::str::from_utf8(value)
                    .ok()
                    .and_then(|v| {
                        let (scheme, key) = v.trim().split_once(' ')?;
                        scheme.eq_ignore_ascii_case("bearer").then(|| key.trim())
                    })
                    .ok_or_else(|| {
                        ServiceError::Unauthenticated("authorization must be `Bearer KEY`".into())
                    })?,
            ),
        };
        self.authenticate(key).await
    }
}
