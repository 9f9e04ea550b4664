-- eapshape schema, version 1 ("IF NOT EXISTS": a database made before
-- sqlx ran the migrations adopts this one as applied).
-- Portable SQL: TEXT ids (UUID v7, so they
-- sort by creation), BIGINT milliseconds since the Unix epoch for times,
-- JSON documents in TEXT, binary results in BLOB (BYTEA on PostgreSQL).

CREATE TABLE IF NOT EXISTS actuators (
    id            TEXT PRIMARY KEY,
    name          TEXT NOT NULL,
    length_mm     DOUBLE PRECISION NOT NULL,
    width_mm      DOUBLE PRECISION NOT NULL,
    thickness_mm  DOUBLE PRECISION NOT NULL,
    links         INTEGER NOT NULL,
    -- Default solve options, the JSON of SolveOptions.
    options       TEXT NOT NULL,
    created_at_ms BIGINT NOT NULL
);

CREATE TABLE IF NOT EXISTS jobs (
    id              TEXT PRIMARY KEY,
    status          TEXT NOT NULL,
    kind            TEXT NOT NULL,
    actuator_id     TEXT REFERENCES actuators (id),
    -- The resolved job (geometry, options, the track to solve) as JSON.
    spec            TEXT NOT NULL,
    idempotency_key TEXT UNIQUE,
    request_hash    TEXT,
    frames_total    BIGINT NOT NULL,
    frames_done     BIGINT NOT NULL DEFAULT 0,
    error           TEXT,
    worker          TEXT,
    lease_until_ms  BIGINT,
    attempts        INTEGER NOT NULL DEFAULT 0,
    created_at_ms   BIGINT NOT NULL,
    updated_at_ms   BIGINT NOT NULL
);

CREATE INDEX IF NOT EXISTS jobs_by_status ON jobs (status, id);

CREATE TABLE IF NOT EXISTS results (
    job_id TEXT PRIMARY KEY REFERENCES jobs (id),
    -- The encoding of `body`: eapshape.v1.StoredSolution in protobuf.
    format TEXT NOT NULL,
    body   BLOB NOT NULL
);

CREATE TABLE IF NOT EXISTS models (
    actuator_id   TEXT NOT NULL REFERENCES actuators (id),
    version       INTEGER NOT NULL,
    -- The VoltageModel document as JSON.
    model         TEXT NOT NULL,
    created_at_ms BIGINT NOT NULL,
    PRIMARY KEY (actuator_id, version)
);
