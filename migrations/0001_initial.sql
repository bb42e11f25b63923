-- 0001: the tables every later capability fills.
-- Times are integer milliseconds since the Unix epoch (UTC); JSON columns hold UTF-8 JSON text.
-- Never edit this file once landed: add a new numbered migration instead.

-- Jobs: one row per submitted job (calibrate, autodock, dock, undock, move, ...).
CREATE TABLE jobs (
    id              INTEGER PRIMARY KEY,
    kind            TEXT    NOT NULL,
    state           TEXT    NOT NULL CHECK (state IN ('queued', 'running', 'waiting_for_operator',
                                                      'succeeded', 'failed', 'cancelled', 'interrupted')),
    params          TEXT    NOT NULL DEFAULT '{}',
    reason          TEXT,                      -- why it did not succeed
    result          TEXT,                      -- JSON summary on success
    submitted_by    TEXT    NOT NULL,          -- token name (or 'cli', 'system')
    idempotency_key TEXT    UNIQUE,
    model_version   INTEGER,                   -- the model version the job used
    calibration_id  INTEGER REFERENCES calibrations (id),
    scenario_seed   INTEGER,
    created_ms      INTEGER NOT NULL,
    started_ms      INTEGER,
    finished_ms     INTEGER
);
CREATE INDEX jobs_state ON jobs (state);
CREATE INDEX jobs_created ON jobs (created_ms);

-- Every step of a job, in order.
CREATE TABLE job_events (
    id      INTEGER PRIMARY KEY,
    job_id  INTEGER NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    t_ms    INTEGER NOT NULL,
    phase   TEXT    NOT NULL,
    message TEXT    NOT NULL,
    data    TEXT    NOT NULL DEFAULT '{}'
);
CREATE INDEX job_events_job ON job_events (job_id, id);

-- Camera calibrations with all their inputs, so any one can be re-examined later.
CREATE TABLE calibrations (
    id          INTEGER PRIMARY KEY,
    model       TEXT    NOT NULL,              -- e.g. 'tsai'
    params      TEXT    NOT NULL,              -- JSON parameters
    covariance  TEXT,                          -- JSON matrix
    residuals   TEXT,                          -- JSON per-point residuals and summaries
    points      TEXT,                          -- JSON input points
    images      TEXT,                          -- JSON references to the images used
    created_by  TEXT    NOT NULL,
    created_ms  INTEGER NOT NULL,
    accepted_by TEXT,
    accepted_ms INTEGER,
    is_active   INTEGER NOT NULL DEFAULT 0 CHECK (is_active IN (0, 1))
);
-- At most one active calibration.
CREATE UNIQUE INDEX calibrations_one_active ON calibrations (is_active) WHERE is_active = 1;

-- Numbered versions of the tubesheet model: what changed, from which measurement.
CREATE TABLE model_versions (
    version    INTEGER PRIMARY KEY,
    parent     INTEGER REFERENCES model_versions (version),
    change     TEXT    NOT NULL,               -- 'nominal', 'plane', 'hole', ...
    source     TEXT,                           -- the measurement (job id, reading) it came from
    details    TEXT    NOT NULL DEFAULT '{}',  -- JSON: the update with its covariance
    model      TEXT    NOT NULL,               -- JSON: the full model state after the change
    created_ms INTEGER NOT NULL
);

-- The audit log: every state-changing action, and every refused one.
CREATE TABLE audit_log (
    id      INTEGER PRIMARY KEY,
    t_ms    INTEGER NOT NULL,
    actor   TEXT    NOT NULL,                  -- token name, 'cli' or 'system'
    role    TEXT,                              -- the actor's role, when it has one
    action  TEXT    NOT NULL,                  -- e.g. 'server.start', 'job.submit'
    target  TEXT,                              -- what it acted on, e.g. 'job/12'
    outcome TEXT    NOT NULL DEFAULT 'ok',     -- 'ok', or why it was refused
    details TEXT    NOT NULL DEFAULT '{}'
);
CREATE INDEX audit_log_t ON audit_log (t_ms);
CREATE INDEX audit_log_actor ON audit_log (actor, t_ms);
CREATE INDEX audit_log_action ON audit_log (action, t_ms);

-- API bearer tokens, stored only as a hash.
CREATE TABLE api_tokens (
    id         INTEGER PRIMARY KEY,
    name       TEXT    NOT NULL UNIQUE,
    role       TEXT    NOT NULL CHECK (role IN ('viewer', 'scheduler', 'operator', 'admin')),
    token_hash TEXT    NOT NULL UNIQUE,
    created_ms INTEGER NOT NULL,
    revoked_ms INTEGER,
    last_used_ms INTEGER
);

-- MCAP recordings, one row per file.
CREATE TABLE recordings (
    id         INTEGER PRIMARY KEY,
    path       TEXT    NOT NULL UNIQUE,        -- relative to the recordings folder
    started_ms INTEGER NOT NULL,
    ended_ms   INTEGER,
    size_bytes INTEGER,
    sha256     TEXT,
    jobs       TEXT    NOT NULL DEFAULT '[]',  -- JSON array of job ids inside
    status     TEXT    NOT NULL DEFAULT 'open' CHECK (status IN ('open', 'closed', 'recovered'))
);
