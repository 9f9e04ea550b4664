//! Persistence of actuators, jobs, results and voltage models.
//!
//! [`Store`] is the seam between the service and SQL: the service never
//! writes SQL, and each backend keeps its own dialect and migrations
//! (`migrations/<backend>/`). SQLite ([`sqlite::SqliteStore`]) is the
//! default: embedded, one file, nothing to install.
//!
//! Jobs are claimed with a *lease*: a worker marks a job `running` with
//! its id and a deadline, and renews the deadline as it makes progress. A
//! job whose lease ran out (its worker died with the process) is claimable
//! again, so a restart resumes everything; a worker whose lease was lost
//! (cancelled, or taken over) finds out on its next renewal and stops, and
//! only the lease holder can complete a job, so every job completes once.

pub mod codec;
mod migrate;
pub mod postgres;
pub mod sqlite;

/// The row-to-record mappings, one copy for every backend's row type (the
/// column names and value types are the same in both schemas).
macro_rules! row_mappers {
    ($row:ty) => {
        fn job_from_row(row: &$row) -> Result<JobRecord, StoreError> {
            let status: String = row.try_get("status")?;
            Ok(JobRecord {
                id: row.try_get("id")?,
                status: JobStatus::from_str(&status).map_err(StoreError::Corrupt)?,
                kind: row.try_get("kind")?,
                actuator_id: row.try_get("actuator_id")?,
                frames_done: row.try_get::<i64, _>("frames_done")? as u64,
                frames_total: row.try_get::<i64, _>("frames_total")? as u64,
                error: row.try_get("error")?,
                created_at_ms: row.try_get("created_at_ms")?,
                updated_at_ms: row.try_get("updated_at_ms")?,
            })
        }

        fn actuator_from_row(row: &$row) -> Result<ActuatorRecord, StoreError> {
            Ok(ActuatorRecord {
                id: row.try_get("id")?,
                name: row.try_get("name")?,
                length_mm: row.try_get("length_mm")?,
                width_mm: row.try_get("width_mm")?,
                thickness_mm: row.try_get("thickness_mm")?,
                links: row.try_get::<i64, _>("links")? as u32,
                options: row.try_get("options")?,
                created_at_ms: row.try_get("created_at_ms")?,
            })
        }

        fn model_from_row(row: &$row) -> Result<ModelRecord, StoreError> {
            Ok(ModelRecord {
                version: row.try_get::<i64, _>("version")? as u32,
                model: row.try_get("model")?,
                created_at_ms: row.try_get("created_at_ms")?,
            })
        }
    };
}
pub(crate) use row_mappers;

use std::collections::HashMap;
use std::str::FromStr;

use async_trait::async_trait;
use serde::{Deserialize, Serialize};

/// A failure of the database itself (not of the caller's input).
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The driver reported an error.
    #[error("database error: {0}")]
    Database(#[from] sqlx::Error),
    /// A stored value could not be read back.
    #[error("corrupt stored value: {0}")]
    Corrupt(String),
}

/// The life of a job.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JobStatus {
    /// Stored, waiting for a worker.
    Queued,
    /// A worker holds its lease and is solving.
    Running,
    /// Solved; the result is stored.
    Succeeded,
    /// The solve could not run (the error says why).
    Failed,
    /// Cancelled by a client.
    Cancelled,
}

impl JobStatus {
    /// Every status, in life order.
    pub const ALL: [JobStatus; 5] = [
        JobStatus::Queued,
        JobStatus::Running,
        JobStatus::Succeeded,
        JobStatus::Failed,
        JobStatus::Cancelled,
    ];

    /// The stored and public name.
    pub fn name(self) -> &'static str {
        match self {
            JobStatus::Queued => "queued",
            JobStatus::Running => "running",
            JobStatus::Succeeded => "succeeded",
            JobStatus::Failed => "failed",
            JobStatus::Cancelled => "cancelled",
        }
    }

    /// True once the job can no longer change.
    pub fn is_final(self) -> bool {
        matches!(
            self,
            JobStatus::Succeeded | JobStatus::Failed | JobStatus::Cancelled
        )
    }
}

impl FromStr for JobStatus {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        JobStatus::ALL
            .into_iter()
            .find(|j| j.name() == s)
            .ok_or_else(|| format!("unknown job status \"{s}\"; expected queued, running, succeeded, failed or cancelled"))
    }
}

/// A registered actuator.
#[derive(Debug, Clone, PartialEq)]
pub struct ActuatorRecord {
    /// UUID v7.
    pub id: String,
    /// The lab's name for it.
    pub name: String,
    /// Length L, mm.
    pub length_mm: f64,
    /// Width, mm.
    pub width_mm: f64,
    /// Thickness, mm.
    pub thickness_mm: f64,
    /// Links of its chain model.
    pub links: u32,
    /// Default solve options, JSON.
    pub options: String,
    /// Creation time, ms since the epoch.
    pub created_at_ms: i64,
}

/// A job as stored, without its (possibly large) spec.
#[derive(Debug, Clone, PartialEq)]
pub struct JobRecord {
    /// UUID v7.
    pub id: String,
    /// Where it is in its life.
    pub status: JobStatus,
    /// `track` or `schedule`.
    pub kind: String,
    /// The actuator it was submitted for, if any.
    pub actuator_id: Option<String>,
    /// Frames solved so far.
    pub frames_done: u64,
    /// Frames in all.
    pub frames_total: u64,
    /// Why it failed.
    pub error: Option<String>,
    /// ms since the epoch.
    pub created_at_ms: i64,
    /// ms since the epoch.
    pub updated_at_ms: i64,
}

/// A job to insert.
#[derive(Debug, Clone)]
pub struct NewJob {
    /// UUID v7.
    pub id: String,
    /// `track` or `schedule`.
    pub kind: String,
    /// The actuator, if any.
    pub actuator_id: Option<String>,
    /// The resolved job, JSON.
    pub spec: String,
    /// The client's idempotency key, if any.
    pub idempotency_key: Option<String>,
    /// A hash of the request body, to tell a retry from a reuse of a key.
    pub request_hash: String,
    /// Frames in all.
    pub frames_total: u64,
}

/// What inserting a job did.
#[derive(Debug, Clone, PartialEq)]
pub enum Inserted {
    /// A new job was stored.
    New(JobRecord),
    /// The idempotency key was seen before: the earlier job, and the hash
    /// of the request that created it.
    Existing(JobRecord, String),
    /// The queue holds its limit of queued jobs.
    QueueFull,
}

/// A job a worker now holds the lease of.
#[derive(Debug, Clone)]
pub struct ClaimedJob {
    /// The job.
    pub id: String,
    /// The resolved job, JSON.
    pub spec: String,
    /// How many times it has been claimed (1 on the first run).
    pub attempts: u32,
}

/// A stored voltage model of an actuator.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelRecord {
    /// 1 for the first calibration, +1 per refit.
    pub version: u32,
    /// The model document, JSON.
    pub model: String,
    /// ms since the epoch.
    pub created_at_ms: i64,
}

/// The storage operations the service needs.
#[async_trait]
pub trait Store: Send + Sync + 'static {
    /// Whether the database answers.
    async fn ping(&self) -> Result<(), StoreError>;

    /// Stores a new actuator.
    async fn insert_actuator(&self, actuator: &ActuatorRecord) -> Result<(), StoreError>;
    /// One actuator.
    async fn actuator(&self, id: &str) -> Result<Option<ActuatorRecord>, StoreError>;
    /// Actuators by id (creation order), after a cursor.
    async fn actuators(
        &self,
        after: Option<&str>,
        limit: u32,
    ) -> Result<Vec<ActuatorRecord>, StoreError>;

    /// Stores a job unless its idempotency key is known or the queue is full.
    async fn insert_job(&self, job: &NewJob, queue_limit: u64) -> Result<Inserted, StoreError>;
    /// One job.
    async fn job(&self, id: &str) -> Result<Option<JobRecord>, StoreError>;
    /// Jobs by id (creation order), optionally of one status, after a cursor.
    async fn jobs(
        &self,
        status: Option<JobStatus>,
        after: Option<&str>,
        limit: u32,
    ) -> Result<Vec<JobRecord>, StoreError>;
    /// Takes the oldest queued job (or one whose lease ran out) for `worker`.
    async fn claim(&self, worker: &str, lease_ms: i64) -> Result<Option<ClaimedJob>, StoreError>;
    /// Records progress and renews the lease; false when the lease is lost
    /// (the job was cancelled or taken over) and the worker must stop.
    async fn heartbeat(
        &self,
        id: &str,
        worker: &str,
        done: u64,
        lease_ms: i64,
    ) -> Result<bool, StoreError>;
    /// Stores the result and marks the job succeeded, if `worker` still
    /// holds it; false otherwise (nothing is written).
    async fn complete(
        &self,
        id: &str,
        worker: &str,
        done: u64,
        result: &[u8],
    ) -> Result<bool, StoreError>;
    /// Marks the job failed, if `worker` still holds it.
    async fn fail(&self, id: &str, worker: &str, error: &str) -> Result<bool, StoreError>;
    /// Gives a held job back to the queue (a worker shutting down).
    async fn release(&self, id: &str, worker: &str) -> Result<(), StoreError>;
    /// Cancels a queued or running job; the job after it, or `None` if
    /// there is no such job.
    async fn cancel(&self, id: &str) -> Result<Option<JobRecord>, StoreError>;
    /// The stored result of a succeeded job.
    async fn result(&self, id: &str) -> Result<Option<Vec<u8>>, StoreError>;
    /// How many jobs are in each status.
    async fn job_counts(&self) -> Result<HashMap<JobStatus, u64>, StoreError>;

    /// Stores a new model version for an actuator; returns the version.
    async fn insert_model(&self, actuator_id: &str, model: &str) -> Result<u32, StoreError>;
    /// The current (latest) model of an actuator.
    async fn model(&self, actuator_id: &str) -> Result<Option<ModelRecord>, StoreError>;
    /// Every model version of an actuator, oldest first.
    async fn model_history(&self, actuator_id: &str) -> Result<Vec<ModelRecord>, StoreError>;
}

/// Milliseconds since the Unix epoch, now.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

/// Jobs counted by status, every status present.
pub fn full_counts(partial: HashMap<JobStatus, u64>) -> Vec<(JobStatus, u64)> {
    JobStatus::ALL
        .iter()
        .map(|s| (*s, partial.get(s).copied().unwrap_or(0)))
        .collect()
}
