-- The calibration tracks a model was fitted to, one per calibrated voltage,
-- kept beside the model so that its picture (GET .../plots/model.svg) can
-- draw the measurements under the fitted curves. Models fitted before this
-- migration have none.
CREATE TABLE model_calibrations (
    actuator_id TEXT NOT NULL,
    version     INTEGER NOT NULL,
    voltage_v   DOUBLE PRECISION NOT NULL,
    -- The track as JSON: {"t": [...], "x": [...], "y": [...]}.
    track       TEXT NOT NULL,
    PRIMARY KEY (actuator_id, version, voltage_v),
    FOREIGN KEY (actuator_id, version) REFERENCES voltage_models (actuator_id, version)
);
