-- Voltage models as rows instead of one JSON document, so SQL can answer
-- "A_3 of actuator 7 at 0.75 V":
--
--   SELECT value FROM model_coefficients
--   WHERE actuator_id = '…' AND voltage_v = 0.75 AND axis = 'x' AND power = 3
--     AND version = (SELECT MAX(version) FROM voltage_models WHERE actuator_id = '…');
--
-- axis 'x' holds A_0..A_5 of X(t), axis 'y' B_0..B_5 of Y(t), in mm/s^power.
-- Existing models are moved over and the old table dropped.

CREATE TABLE voltage_models (
    actuator_id       TEXT NOT NULL REFERENCES actuators (id),
    version           INTEGER NOT NULL,
    format            TEXT NOT NULL,
    length_mm         DOUBLE PRECISION NOT NULL,
    links             INTEGER NOT NULL,
    -- Times every calibration covers, s: predictions are valid inside.
    window_start_s    DOUBLE PRECISION NOT NULL,
    window_end_s      DOUBLE PRECISION NOT NULL,
    -- 1 when the fits were pinned to the neutral tip at t = 0.
    starts_at_neutral INTEGER NOT NULL CHECK (starts_at_neutral IN (0, 1)),
    created_at_ms     BIGINT NOT NULL,
    PRIMARY KEY (actuator_id, version)
);

-- One calibrated voltage of a model: where its fit is valid and how good it is.
CREATE TABLE model_steps (
    actuator_id    TEXT NOT NULL,
    version        INTEGER NOT NULL,
    voltage_v      DOUBLE PRECISION NOT NULL,
    window_start_s DOUBLE PRECISION NOT NULL,
    window_end_s   DOUBLE PRECISION NOT NULL,
    rms_x_mm       DOUBLE PRECISION NOT NULL,
    rms_y_mm       DOUBLE PRECISION NOT NULL,
    samples        INTEGER NOT NULL,
    PRIMARY KEY (actuator_id, version, voltage_v),
    FOREIGN KEY (actuator_id, version) REFERENCES voltage_models (actuator_id, version)
);

CREATE TABLE model_coefficients (
    actuator_id TEXT NOT NULL,
    version     INTEGER NOT NULL,
    voltage_v   DOUBLE PRECISION NOT NULL,
    axis        TEXT NOT NULL CHECK (axis IN ('x', 'y')),
    power       INTEGER NOT NULL CHECK (power BETWEEN 0 AND 5),
    value       DOUBLE PRECISION NOT NULL,
    PRIMARY KEY (actuator_id, version, voltage_v, axis, power),
    FOREIGN KEY (actuator_id, version, voltage_v)
        REFERENCES model_steps (actuator_id, version, voltage_v)
);

INSERT INTO voltage_models
SELECT actuator_id, version,
       json_extract(model, '$.format'),
       json_extract(model, '$.length_mm'),
       json_extract(model, '$.links'),
       json_extract(model, '$.window_s[0]'),
       json_extract(model, '$.window_s[1]'),
       json_extract(model, '$.starts_at_neutral'),
       created_at_ms
FROM models;

INSERT INTO model_steps
SELECT m.actuator_id, m.version,
       json_extract(s.value, '$.voltage'),
       json_extract(s.value, '$.window_s[0]'),
       json_extract(s.value, '$.window_s[1]'),
       json_extract(s.value, '$.rms_x_mm'),
       json_extract(s.value, '$.rms_y_mm'),
       json_extract(s.value, '$.samples')
FROM models m, json_each(m.model, '$.steps') s;

INSERT INTO model_coefficients
SELECT m.actuator_id, m.version, json_extract(s.value, '$.voltage'), 'x', c.key, c.value
FROM models m, json_each(m.model, '$.steps') s, json_each(s.value, '$.a') c
UNION ALL
SELECT m.actuator_id, m.version, json_extract(s.value, '$.voltage'), 'y', c.key, c.value
FROM models m, json_each(m.model, '$.steps') s, json_each(s.value, '$.b') c;

DROP TABLE models;

-- The hand-written migration runner's bookkeeping, replaced by sqlx's.
DROP TABLE IF EXISTS schema_migrations;
