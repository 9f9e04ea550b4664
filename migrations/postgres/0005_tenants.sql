-- Tenants: every actuator and job (and through them every model, result
-- and calibration) belongs to one; '' is the open tenant of a server run
-- without keys, which owns everything stored before tenants existed.
-- API keys are kept only as SHA-256 hashes of the secret.
ALTER TABLE actuators ADD COLUMN tenant TEXT NOT NULL DEFAULT '';
ALTER TABLE jobs ADD COLUMN tenant TEXT NOT NULL DEFAULT '';
CREATE INDEX jobs_tenant_status ON jobs (tenant, status);

CREATE TABLE api_keys (
    id              TEXT PRIMARY KEY,
    tenant          TEXT NOT NULL,
    key_hash        TEXT NOT NULL UNIQUE,
    created_at_ms   BIGINT NOT NULL,
    revoked_at_ms   BIGINT
);
