-- Voltage models as rows instead of one JSON document, so SQL can answer
-- "A_3 of actuator 7 at 0.75 V":
--
--   SELECT value FROM model_coefficients
--   WHERE actuator_id = '…' AND voltage_v = 0.75 AND axis = 'x' AND power = 3
--     AND version = (SELECT MAX(version) FROM voltage_models WHERE actuator_id = '…');
--
-- axis 'x' holds A_0..A_5 of X(t), axis 'y' B_0..B_5 of Y(t), in mm/s^power.
-- Existing models are moved over and the old table dropped. The JSON that
-- stays (solve options, resolved jobs) becomes JSONB.

CREATE TABLE voltage_models (
    actuator_id       TEXT NOT NULL REFERENCES actuators (id),
    version           BIGINT NOT NULL,
    format            TEXT NOT NULL,
    length_mm         DOUBLE PRECISION NOT NULL,
    links             BIGINT NOT NULL,
    -- Times every calibration covers, s: predictions are valid inside.
    window_start_s    DOUBLE PRECISION NOT NULL,
    window_end_s      DOUBLE PRECISION NOT NULL,
    -- 1 when the fits were pinned to the neutral tip at t = 0 (an integer,
    -- as on SQLite, so both backends read it alike).
    starts_at_neutral BIGINT NOT NULL CHECK (starts_at_neutral IN (0, 1)),
    created_at_ms     BIGINT NOT NULL,
    PRIMARY KEY (actuator_id, version)
);

-- One calibrated voltage of a model: where its fit is valid and how good it is.
CREATE TABLE model_steps (
    actuator_id    TEXT NOT NULL,
    version        BIGINT NOT NULL,
    voltage_v      DOUBLE PRECISION NOT NULL,
    window_start_s DOUBLE PRECISION NOT NULL,
    window_end_s   DOUBLE PRECISION NOT NULL,
    rms_x_mm       DOUBLE PRECISION NOT NULL,
    rms_y_mm       DOUBLE PRECISION NOT NULL,
    samples        BIGINT NOT NULL,
    PRIMARY KEY (actuator_id, version, voltage_v),
    FOREIGN KEY (actuator_id, version) REFERENCES voltage_models (actuator_id, version)
);

CREATE TABLE model_coefficients (
    actuator_id TEXT NOT NULL,
    version     BIGINT NOT NULL,
    voltage_v   DOUBLE PRECISION NOT NULL,
    axis        TEXT NOT NULL CHECK (axis IN ('x', 'y')),
    power       BIGINT NOT NULL CHECK (power BETWEEN 0 AND 5),
    value       DOUBLE PRECISION NOT NULL,
    PRIMARY KEY (actuator_id, version, voltage_v, axis, power),
    FOREIGN KEY (actuator_id, version, voltage_v)
        REFERENCES model_steps (actuator_id, version, voltage_v)
);

INSERT INTO voltage_models
SELECT actuator_id, version,
       m ->> 'format',
       (m ->> 'length_mm')::float8,
       (m ->> 'links')::bigint,
       (m -> 'window_s' ->> 0)::float8,
       (m -> 'window_s' ->> 1)::float8,
       CASE WHEN (m ->> 'starts_at_neutral')::boolean THEN 1 ELSE 0 END,
       created_at_ms
FROM (SELECT actuator_id, version, model::jsonb AS m, created_at_ms FROM models) old;

INSERT INTO model_steps
SELECT old.actuator_id, old.version,
       (s ->> 'voltage')::float8,
       (s -> 'window_s' ->> 0)::float8,
       (s -> 'window_s' ->> 1)::float8,
       (s ->> 'rms_x_mm')::float8,
       (s ->> 'rms_y_mm')::float8,
       (s ->> 'samples')::bigint
FROM (SELECT actuator_id, version, model::jsonb AS m FROM models) old,
     jsonb_array_elements(old.m -> 'steps') s;

INSERT INTO model_coefficients
SELECT old.actuator_id, old.version, (s ->> 'voltage')::float8, axis.name,
       c.power - 1, c.value::float8
FROM (SELECT actuator_id, version, model::jsonb AS m FROM models) old,
     jsonb_array_elements(old.m -> 'steps') s,
     (VALUES ('x', 'a'), ('y', 'b')) AS axis (name, field),
     jsonb_array_elements_text(s -> axis.field) WITH ORDINALITY AS c (value, power);

DROP TABLE models;

ALTER TABLE actuators ALTER COLUMN options TYPE JSONB USING options::jsonb;
ALTER TABLE jobs ALTER COLUMN spec TYPE JSONB USING spec::jsonb;

-- The hand-written migration runner's bookkeeping, replaced by sqlx's.
DROP TABLE IF EXISTS schema_migrations;
