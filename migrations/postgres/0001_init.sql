-- eapshape schema, version 1, PostgreSQL ("IF NOT EXISTS": a database made
-- before sqlx ran the migrations adopts this one as applied): the SQLite schema's tables and
-- columns, with BYTEA for binary results and BIGINT for every integer (so
-- both backends read them as 64-bit).

CREATE TABLE IF NOT EXISTS actuators (
    id            TEXT PRIMARY KEY,
    name          TEXT NOT NULL,
    length_mm     DOUBLE PRECISION NOT NULL,
    width_mm      DOUBLE PRECISION NOT NULL,
    thickness_mm  DOUBLE PRECISION NOT NULL,
    links         BIGINT NOT NULL,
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
    attempts        BIGINT NOT NULL DEFAULT 0,
    created_at_ms   BIGINT NOT NULL,
    updated_at_ms   BIGINT NOT NULL
);

CREATE INDEX IF NOT EXISTS jobs_by_status ON jobs (status, id);

CREATE TABLE IF NOT EXISTS results (
    job_id TEXT PRIMARY KEY REFERENCES jobs (id),
    -- The encoding of `body`: eapshape.v1.StoredSolution in protobuf.
    format TEXT NOT NULL,
    body   BYTEA NOT NULL
);

CREATE TABLE IF NOT EXISTS models (
    actuator_id   TEXT NOT NULL REFERENCES actuators (id),
    version       BIGINT NOT NULL,
    -- The VoltageModel document as JSON.
    model         TEXT NOT NULL,
    created_at_ms BIGINT NOT NULL,
    PRIMARY KEY (actuator_id, version)
);
