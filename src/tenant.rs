//! Tenants and their API keys.
//!
//! A tenant is a lab sharing the server with others: every actuator and job
//! (and through them every model, calibration and result) belongs to one,
//! and no request of another tenant can see or change it. A request names
//! its tenant by an API key (`Authorization: Bearer KEY`); a server with no
//! keys runs open, every request in the open tenant, as it did before
//! tenants existed.
//!
//! A key is `eap_` + a public id + `_` + a 122-bit random secret; only the
//! SHA-256 hash of the whole key is stored, so the database cannot give a
//! key away. (A fast hash is right for random high-entropy secrets; slow
//! password hashes are for the guessable kind.)

use sha2::{Digest, Sha256};

/// Whose resources a request may touch.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Tenant(String);

impl Tenant {
    /// The tenant of a server run without keys (and owner of everything
    /// stored before tenants existed).
    pub fn open() -> Self {
        Tenant(String::new())
    }

    /// A named tenant.
    pub fn named(name: &str) -> Self {
        Tenant(name.to_string())
    }

    /// The name, `""` for the open tenant (as stored).
    pub fn name(&self) -> &str {
        &self.0
    }

    /// Whether this is the open tenant (no key).
    pub fn is_open(&self) -> bool {
        self.0.is_empty()
    }

    /// An idempotency key as stored: scoped to this tenant, so two tenants
    /// may use the same key for different jobs. The separator is a
    /// character keys cannot hold (they are printable ASCII), and the open
    /// tenant's keys are stored as they were before tenants.
    pub fn scoped_key(&self, key: &str) -> String {
        if self.is_open() {
            key.to_string()
        } else {
            format!("{}\n{key}", self.0)
        }
    }
}

/// Longest tenant name, characters.
pub const MAX_TENANT_NAME: usize = 64;

/// Checks a tenant name: 1-64 letters, digits, `-`, `_` or `.`, so it is
/// safe in logs and on a command line.
pub fn check_tenant_name(name: &str) -> Result<(), String> {
    let ok = !name.is_empty()
        && name.chars().count() <= MAX_TENANT_NAME
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
    if ok {
        Ok(())
    } else {
        Err(format!(
            "tenant name {name:?}: use 1-{MAX_TENANT_NAME} letters, digits, '-', '_' or '.'"
        ))
    }
}

/// A newly made API key: the secret is shown once, to the operator who
/// made it, and stored only as [`key_hash`].
#[derive(Debug, Clone)]
pub struct NewKey {
    /// The key's public id (listed, used to revoke it).
    pub id: String,
    /// The whole key, as clients send it.
    pub key: String,
}

impl NewKey {
    /// A fresh random key.
    pub fn generate() -> Self {
        // 64 random bits: ids of keys made in the same millisecond differ.
        let id = uuid::Uuid::new_v4().simple().to_string()[..16].to_string();
        let secret = uuid::Uuid::new_v4().simple().to_string();
        Self {
            key: format!("eap_{id}_{secret}"),
            id,
        }
    }
}

/// The stored form of a key: SHA-256, hex.
pub fn key_hash(key: &str) -> String {
    Sha256::digest(key.as_bytes())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// A stored key as listed (never its secret).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KeyInfo {
    /// The public id.
    pub id: String,
    /// Its tenant.
    pub tenant: String,
    /// When it was made, ms since the epoch.
    pub created_at_ms: i64,
    /// When it was revoked, if it was.
    pub revoked_at_ms: Option<i64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_random_and_hashed() {
        let (a, b) = (NewKey::generate(), NewKey::generate());
        assert_ne!(a.key, b.key);
        assert!(a.key.starts_with(&format!("eap_{}_", a.id)));
        assert_eq!(key_hash(&a.key), key_hash(&a.key));
        assert_ne!(key_hash(&a.key), key_hash(&b.key));
        assert_eq!(key_hash(&a.key).len(), 64);
        // SHA-256 of "abc", the FIPS 180-2 example.
        assert_eq!(
            key_hash("abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }

    #[test]
    fn idempotency_keys_are_scoped() {
        assert_eq!(Tenant::open().scoped_key("k"), "k");
        assert_ne!(
            Tenant::named("a").scoped_key("k"),
            Tenant::named("b").scoped_key("k")
        );
        assert!(check_tenant_name("lab-7.physics_dept").is_ok());
        for bad in ["", "a b", "x\n", &"a".repeat(65)] {
            assert!(check_tenant_name(bad).is_err(), "{bad:?}");
        }
    }
}
