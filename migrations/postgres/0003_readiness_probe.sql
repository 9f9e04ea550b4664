-- One row that `/readyz` rewrites: readiness means the database takes a
-- write (a PostgreSQL standby, a read-only file or a full disk answers
-- reads but not jobs), not only that it answers `SELECT 1`.
CREATE TABLE readiness_probe (
    id             INTEGER PRIMARY KEY,
    probed_at_ms   BIGINT NOT NULL
);
