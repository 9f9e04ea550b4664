-- Results in pieces: `results.body` becomes a header (format
-- eapshape.v2.StoredResult) and the frames are stored here in chunks of
-- consecutive frames, so a range of a long result is read, decoded and sent
-- without the rest (see proto StoredSolution). Results stored before keep
-- their whole body in `results` (format eapshape.v1.StoredSolution).
CREATE TABLE result_chunks (
    job_id        TEXT NOT NULL REFERENCES jobs (id),
    first_frame   BIGINT NOT NULL,
    frames        BIGINT NOT NULL,
    body          BLOB NOT NULL,
    PRIMARY KEY (job_id, first_frame)
);
