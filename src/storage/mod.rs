//! Persistence of actuators, jobs, results and voltage models: domain
//! values in, domain values out. Storage decides how a value is kept, never
//! what a client sees (reports are the service's business).
//!
//! [`Store`] is the one seam between the service and SQL, written once for
//! both backends through sqlx's `Any` driver: SQLite (the default —
//! embedded, one file, nothing to install) and PostgreSQL (several replicas
//! sharing the work). Both accept `$n` placeholders, so every statement is
//! shared except what truly differs, which [`dialect`] keeps: connecting,
//! the column types of the schema (`migrations/<backend>/`), taking a job,
//! replica locks, and JSON (JSONB on PostgreSQL).
//!
//! Jobs are claimed with a *lease*: a worker marks a job `running` with
//! its id and a deadline, and renews the deadline as it makes progress. A
//! job whose lease ran out (its worker died with the process) is claimable
//! again, so a restart resumes everything; a worker whose lease was lost
//! (cancelled, or taken over) finds out on its next renewal and stops, and
//! only the lease holder can complete a job, so every job completes once.
//!
//! A voltage model is kept as rows — one per model version, one per
//! calibrated voltage (its validity window and fit quality), one per
//! coefficient (`axis` `x` for `A_k`, `y` for `B_k`, `power` k) — so a lab
//! can ask SQL for "A_3 of actuator 7 at 0.75 V".

pub mod codec;
pub mod dialect;

use std::collections::HashMap;
use std::str::FromStr;

use sqlx::any::AnyRow;
use sqlx::{AnyPool, AssertSqlSafe, Row};

pub use codec::EncodedResult;
pub use dialect::Dialect;

use crate::actuator::{Actuator, StoredModel};
use crate::job::{JobInfo, JobStatus, Progress, ResolvedJob};
use crate::model::quintic::Quintic;
use crate::model::{Calibration, StepFit, VoltageModel};
use crate::tenant::{KeyInfo, Tenant};
use crate::track::{TipTrack, TipTrackJson};

/// A failure of the database itself (not of the caller's input).
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The driver reported an error.
    #[error("database error: {0}")]
    Database(#[from] sqlx::Error),
    /// The schema could not be brought up to date.
    #[error("migrating the database: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// A stored value could not be read back.
    #[error("corrupt stored value: {0}")]
    Corrupt(String),
    /// The database URL names no backend this build has.
    #[error("{0}")]
    Url(String),
}

impl StoreError {
    /// Whether this is an outage — the database unreachable, or unable to
    /// write (a full disk, a read-only file or server) — that clears by
    /// itself, so callers should retry later rather than give up.
    pub fn is_outage(&self) -> bool {
        match self {
            StoreError::Database(e) => Dialect::is_outage(e),
            StoreError::Migrate(sqlx::migrate::MigrateError::Execute(e)) => Dialect::is_outage(e),
            _ => false,
        }
    }
}

/// A job to insert.
#[derive(Debug, Clone)]
pub struct NewJob {
    /// UUID v7.
    pub id: String,
    /// Whose job it is.
    pub tenant: Tenant,
    /// What to solve.
    pub job: ResolvedJob,
    /// The client's idempotency key, if any.
    pub idempotency_key: Option<String>,
    /// A hash of the request body, to tell a retry from a reuse of a key.
    pub request_hash: String,
}

/// How many queued jobs a server takes: in all, and of one tenant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct QueueLimits {
    /// Queued jobs of every tenant at most.
    pub total: u64,
    /// Queued jobs of one tenant at most.
    pub per_tenant: u64,
}

/// What inserting a job did.
#[derive(Debug, Clone, PartialEq)]
pub enum Inserted {
    /// A new job was stored.
    New(JobInfo),
    /// The idempotency key was seen before: the earlier job, and the hash
    /// of the request that created it.
    Existing(JobInfo, String),
    /// The queue holds its limit of queued jobs.
    QueueFull,
    /// The job's tenant holds its limit of queued jobs.
    TenantQueueFull,
}

/// A job a worker now holds the lease of.
#[derive(Debug, Clone)]
pub struct ClaimedJob {
    /// The job.
    pub id: String,
    /// What to solve, or why the stored input could not be read (the
    /// worker then fails the job rather than retry it forever).
    pub job: Result<ResolvedJob, String>,
    /// How many times it has been claimed (1 on the first run).
    pub attempts: u32,
}

/// The database: every statement the service and the pool need.
#[derive(Clone)]
pub struct Store {
    pool: AnyPool,
    dialect: Dialect,
    /// For the listener connection of [`Store::queue_events`].
    url: String,
}

impl std::fmt::Debug for Store {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // The URL may hold a password.
        f.debug_struct("Store")
            .field("dialect", &self.dialect)
            .field("url", &redact(&self.url))
            .finish_non_exhaustive()
    }
}

const JOB_COLUMNS: &str =
    "id, status, kind, actuator_id, frames_done, frames_total, error, created_at_ms, updated_at_ms";

impl Store {
    /// Opens the database `url` names (`sqlite://FILE`, created if missing,
    /// or `postgres://USER@HOST:PORT/DATABASE`) and brings its schema up to
    /// date; replicas starting together migrate one at a time.
    pub async fn open(url: &str) -> Result<Self, StoreError> {
        let dialect = Dialect::of(url)?;
        let pool = dialect.connect(url).await?;
        dialect.migrator().run(&pool).await?;
        Ok(Self {
            pool,
            dialect,
            url: url.to_string(),
        })
    }

    /// Which backend this is.
    pub fn dialect(&self) -> Dialect {
        self.dialect
    }

    /// Whether the database takes a write: one row rewritten, so a server
    /// that answers reads but cannot write (a standby, a read-only file, a
    /// full disk) is not taken for ready.
    pub async fn ping(&self) -> Result<(), StoreError> {
        sqlx::query(
            "INSERT INTO readiness_probe (id, probed_at_ms) VALUES (1, $1)
             ON CONFLICT (id) DO UPDATE SET probed_at_ms = excluded.probed_at_ms",
        )
        .bind(now_ms())
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// Stores an API key of `tenant` (its hash only).
    pub async fn insert_key(
        &self,
        id: &str,
        tenant: &Tenant,
        key_hash: &str,
    ) -> Result<(), StoreError> {
        sqlx::query(
            "INSERT INTO api_keys (id, tenant, key_hash, created_at_ms) VALUES ($1, $2, $3, $4)",
        )
        .bind(id)
        .bind(tenant.name())
        .bind(key_hash)
        .bind(now_ms())
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// The tenant of the unrevoked key with this hash.
    pub async fn key_tenant(&self, key_hash: &str) -> Result<Option<Tenant>, StoreError> {
        Ok(
            sqlx::query(
                "SELECT tenant FROM api_keys WHERE key_hash = $1 AND revoked_at_ms IS NULL",
            )
            .bind(key_hash)
            .fetch_optional(&self.pool)
            .await?
            .map(|r| r.try_get::<String, _>("tenant"))
            .transpose()?
            .map(|t| Tenant::named(&t)),
        )
    }

    /// Whether any key is in force (then every request needs one).
    pub async fn has_keys(&self) -> Result<bool, StoreError> {
        Ok(
            sqlx::query("SELECT id FROM api_keys WHERE revoked_at_ms IS NULL LIMIT 1")
                .fetch_optional(&self.pool)
                .await?
                .is_some(),
        )
    }

    /// Every key, revoked ones too, oldest first (never a secret).
    pub async fn keys(&self) -> Result<Vec<KeyInfo>, StoreError> {
        sqlx::query(
            "SELECT id, tenant, created_at_ms, revoked_at_ms FROM api_keys ORDER BY created_at_ms, id",
        )
        .fetch_all(&self.pool)
        .await?
        .iter()
        .map(|r| {
            Ok(KeyInfo {
                id: r.try_get("id")?,
                tenant: r.try_get("tenant")?,
                created_at_ms: r.try_get("created_at_ms")?,
                revoked_at_ms: r.try_get("revoked_at_ms")?,
            })
        })
        .collect()
    }

    /// Revokes a key; false if there is no such key in force.
    pub async fn revoke_key(&self, id: &str) -> Result<bool, StoreError> {
        let n = sqlx::query(
            "UPDATE api_keys SET revoked_at_ms = $1 WHERE id = $2 AND revoked_at_ms IS NULL",
        )
        .bind(now_ms())
        .bind(id)
        .execute(&self.pool)
        .await?
        .rows_affected();
        Ok(n == 1)
    }

    /// Closes every connection (the pool waits for those in use).
    pub async fn close(&self) {
        self.pool.close().await;
    }

    /// Stores a new actuator of `tenant`.
    pub async fn insert_actuator(&self, tenant: &Tenant, a: &Actuator) -> Result<(), StoreError> {
        let options = serde_json::to_string(&a.options).expect("options serialise");
        sqlx::query(AssertSqlSafe(format!(
            "INSERT INTO actuators (id, name, length_mm, width_mm, thickness_mm, links, options, created_at_ms, tenant)
             VALUES ($1, $2, $3, $4, $5, $6, {}, $8, $9)",
            self.dialect.json_in(7)
        )))
        .bind(&a.id)
        .bind(&a.name)
        .bind(a.length_mm)
        .bind(a.width_mm)
        .bind(a.thickness_mm)
        .bind(a.links as i64)
        .bind(options)
        .bind(a.created_at_ms)
        .bind(tenant.name())
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    fn actuator_select(&self) -> String {
        format!(
            "SELECT id, name, length_mm, width_mm, thickness_mm, links, {}, created_at_ms FROM actuators",
            self.dialect.json_out("options")
        )
    }

    /// One actuator of `tenant` (another tenant's is not there).
    pub async fn actuator(
        &self,
        tenant: &Tenant,
        id: &str,
    ) -> Result<Option<Actuator>, StoreError> {
        sqlx::query(AssertSqlSafe(format!(
            "{} WHERE id = $1 AND tenant = $2",
            self.actuator_select()
        )))
        .bind(id)
        .bind(tenant.name())
        .fetch_optional(&self.pool)
        .await?
        .as_ref()
        .map(actuator_from_row)
        .transpose()
    }

    /// Actuators of `tenant` by id (creation order), after a cursor.
    pub async fn actuators(
        &self,
        tenant: &Tenant,
        after: Option<&str>,
        limit: u32,
    ) -> Result<Vec<Actuator>, StoreError> {
        sqlx::query(AssertSqlSafe(format!(
            "{} WHERE id > $1 AND tenant = $3 ORDER BY id LIMIT $2",
            self.actuator_select()
        )))
        .bind(after.unwrap_or(""))
        .bind(limit as i64)
        .bind(tenant.name())
        .fetch_all(&self.pool)
        .await?
        .iter()
        .map(actuator_from_row)
        .collect()
    }

    /// Stores a job unless its idempotency key is known or a queue limit
    /// (of all jobs, or of the job's tenant) is reached.
    pub async fn insert_job(
        &self,
        new: &NewJob,
        limits: QueueLimits,
    ) -> Result<Inserted, StoreError> {
        if let Some(key) = &new.idempotency_key {
            if let Some(found) = self.job_by_key(key).await? {
                return Ok(found);
            }
        }
        let spec = serde_json::to_string(&new.job).expect("resolved jobs serialise");
        let now = now_ms();
        let mut tx = self.pool.begin().await?;
        if let Some(lock) = self.dialect.queue_lock() {
            lock.execute(&mut *tx).await?;
        }
        // One statement: the queue check and the insert are atomic.
        let inserted = sqlx::query(AssertSqlSafe(format!(
            "INSERT INTO jobs (id, status, kind, actuator_id, spec, idempotency_key, request_hash,
                               frames_total, created_at_ms, updated_at_ms, tenant)
             SELECT $1, 'queued', $2, $3, {}, $5, $6, $7, $8, $8, $10
             WHERE (SELECT COUNT(*) FROM jobs WHERE status = 'queued') < $9
               AND (SELECT COUNT(*) FROM jobs WHERE status = 'queued' AND tenant = $10) < $11
             ON CONFLICT (idempotency_key) DO NOTHING",
            self.dialect.json_in(4)
        )))
        .bind(&new.id)
        .bind(new.job.kind.name())
        .bind(&new.job.actuator_id)
        .bind(spec)
        .bind(&new.idempotency_key)
        .bind(&new.request_hash)
        .bind(new.job.frames() as i64)
        .bind(now)
        .bind(limits.total as i64)
        .bind(new.tenant.name())
        .bind(limits.per_tenant as i64)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        if inserted == 1 {
            self.dialect.notify_queued(&mut tx).await?;
        }
        tx.commit().await?;
        if inserted == 1 {
            let record = self
                .job(&new.tenant, &new.id)
                .await?
                .ok_or_else(|| StoreError::Corrupt("inserted job vanished".into()))?;
            return Ok(Inserted::New(record));
        }
        // Either a concurrent retry took the key, or a queue is full.
        if let Some(key) = &new.idempotency_key {
            if let Some(found) = self.job_by_key(key).await? {
                return Ok(found);
            }
        }
        let queued: i64 =
            sqlx::query("SELECT COUNT(*) AS n FROM jobs WHERE status = 'queued' AND tenant = $1")
                .bind(new.tenant.name())
                .fetch_one(&self.pool)
                .await?
                .try_get("n")?;
        Ok(if queued as u64 >= limits.per_tenant {
            Inserted::TenantQueueFull
        } else {
            Inserted::QueueFull
        })
    }

    async fn job_by_key(&self, key: &str) -> Result<Option<Inserted>, StoreError> {
        let row = sqlx::query(AssertSqlSafe(format!(
            "SELECT {JOB_COLUMNS}, request_hash FROM jobs WHERE idempotency_key = $1"
        )))
        .bind(key)
        .fetch_optional(&self.pool)
        .await?;
        row.map(|r| {
            Ok(Inserted::Existing(
                job_from_row(&r)?,
                r.try_get::<Option<String>, _>("request_hash")?
                    .unwrap_or_default(),
            ))
        })
        .transpose()
    }

    /// One job of `tenant` (another tenant's is not there).
    pub async fn job(&self, tenant: &Tenant, id: &str) -> Result<Option<JobInfo>, StoreError> {
        sqlx::query(AssertSqlSafe(format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1 AND tenant = $2"
        )))
        .bind(id)
        .bind(tenant.name())
        .fetch_optional(&self.pool)
        .await?
        .as_ref()
        .map(job_from_row)
        .transpose()
    }

    /// Jobs of `tenant` by id (creation order), optionally of one status,
    /// after a cursor.
    pub async fn jobs(
        &self,
        tenant: &Tenant,
        status: Option<JobStatus>,
        after: Option<&str>,
        limit: u32,
    ) -> Result<Vec<JobInfo>, StoreError> {
        sqlx::query(AssertSqlSafe(format!(
            "SELECT {JOB_COLUMNS} FROM jobs
             WHERE id > $1 AND (CAST($2 AS TEXT) IS NULL OR status = $2) AND tenant = $4
             ORDER BY id LIMIT $3"
        )))
        .bind(after.unwrap_or(""))
        .bind(status.map(JobStatus::name))
        .bind(limit as i64)
        .bind(tenant.name())
        .fetch_all(&self.pool)
        .await?
        .iter()
        .map(job_from_row)
        .collect()
    }

    /// Takes the oldest queued job (or one whose lease ran out) for `worker`.
    pub async fn claim(
        &self,
        worker: &str,
        lease_ms: i64,
    ) -> Result<Option<ClaimedJob>, StoreError> {
        let now = now_ms();
        let row = sqlx::query(AssertSqlSafe(self.dialect.claim_sql()))
            .bind(worker)
            .bind(now + lease_ms)
            .bind(now)
            .fetch_optional(&self.pool)
            .await?;
        row.map(|r| {
            let spec: String = r.try_get("spec")?;
            Ok(ClaimedJob {
                id: r.try_get("id")?,
                job: serde_json::from_str(&spec).map_err(|e| e.to_string()),
                attempts: r.try_get::<i64, _>("attempts")? as u32,
            })
        })
        .transpose()
    }

    /// Records progress and renews the lease; false when the lease is lost
    /// (the job was cancelled or taken over) and the worker must stop.
    pub async fn heartbeat(
        &self,
        id: &str,
        worker: &str,
        done: u64,
        lease_ms: i64,
    ) -> Result<bool, StoreError> {
        let now = now_ms();
        let n = sqlx::query(
            "UPDATE jobs SET frames_done = $1, lease_until_ms = $2, updated_at_ms = $3
             WHERE id = $4 AND worker = $5 AND status = 'running'",
        )
        .bind(done as i64)
        .bind(now + lease_ms)
        .bind(now)
        .bind(id)
        .bind(worker)
        .execute(&self.pool)
        .await?
        .rows_affected();
        Ok(n == 1)
    }

    /// Stores the result and marks the job succeeded, if `worker` still
    /// holds it; false otherwise (nothing is written).
    pub async fn complete(
        &self,
        id: &str,
        worker: &str,
        done: u64,
        result: &EncodedResult,
    ) -> Result<bool, StoreError> {
        let mut tx = self.pool.begin().await?;
        let n = sqlx::query(
            "UPDATE jobs SET status = 'succeeded', frames_done = $1, worker = NULL,
                             lease_until_ms = NULL, updated_at_ms = $2
             WHERE id = $3 AND worker = $4 AND status = 'running'",
        )
        .bind(done as i64)
        .bind(now_ms())
        .bind(id)
        .bind(worker)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        if n != 1 {
            tx.rollback().await?;
            return Ok(false);
        }
        sqlx::query("INSERT INTO results (job_id, format, body) VALUES ($1, $2, $3)")
            .bind(id)
            .bind(codec::FORMAT)
            .bind(result.header.clone())
            .execute(&mut *tx)
            .await?;
        for (first, frames, body) in &result.chunks {
            sqlx::query(
                "INSERT INTO result_chunks (job_id, first_frame, frames, body) VALUES ($1, $2, $3, $4)",
            )
            .bind(id)
            .bind(*first as i64)
            .bind(*frames as i64)
            .bind(body.clone())
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        Ok(true)
    }

    /// Marks the job failed, if `worker` still holds it.
    pub async fn fail(&self, id: &str, worker: &str, error: &str) -> Result<bool, StoreError> {
        let n = sqlx::query(
            "UPDATE jobs SET status = 'failed', error = $1, worker = NULL, lease_until_ms = NULL,
                             updated_at_ms = $2
             WHERE id = $3 AND worker = $4 AND status = 'running'",
        )
        .bind(error)
        .bind(now_ms())
        .bind(id)
        .bind(worker)
        .execute(&self.pool)
        .await?
        .rows_affected();
        Ok(n == 1)
    }

    /// Gives a held job back to the queue (a worker shutting down).
    pub async fn release(&self, id: &str, worker: &str) -> Result<(), StoreError> {
        let mut tx = self.pool.begin().await?;
        let n = sqlx::query(
            "UPDATE jobs SET status = 'queued', worker = NULL, lease_until_ms = NULL, frames_done = 0,
                             updated_at_ms = $1
             WHERE id = $2 AND worker = $3 AND status = 'running'",
        )
        .bind(now_ms())
        .bind(id)
        .bind(worker)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        if n == 1 {
            self.dialect.notify_queued(&mut tx).await?;
        }
        tx.commit().await?;
        Ok(())
    }

    /// Cancels a queued or running job of `tenant`; the job after it, or
    /// `None` if `tenant` has no such job.
    pub async fn cancel(&self, tenant: &Tenant, id: &str) -> Result<Option<JobInfo>, StoreError> {
        sqlx::query(
            "UPDATE jobs SET status = 'cancelled', worker = NULL, lease_until_ms = NULL,
                             updated_at_ms = $1
             WHERE id = $2 AND tenant = $3 AND status IN ('queued', 'running')",
        )
        .bind(now_ms())
        .bind(id)
        .bind(tenant.name())
        .execute(&self.pool)
        .await?;
        self.job(tenant, id).await
    }

    /// The stored result of a succeeded job: its format and body (the
    /// header, or the whole result if stored before chunks; see [`codec`]).
    pub async fn result(&self, id: &str) -> Result<Option<(String, Vec<u8>)>, StoreError> {
        Ok(
            sqlx::query("SELECT format, body FROM results WHERE job_id = $1")
                .bind(id)
                .fetch_optional(&self.pool)
                .await?
                .map(|r| Ok::<_, sqlx::Error>((r.try_get("format")?, r.try_get("body")?)))
                .transpose()?,
        )
    }

    /// The chunks of a result that hold any of `frames`, in frame order:
    /// (first frame, body).
    pub async fn result_chunks(
        &self,
        id: &str,
        frames: std::ops::Range<u64>,
    ) -> Result<Vec<(u64, Vec<u8>)>, StoreError> {
        sqlx::query(
            "SELECT first_frame, body FROM result_chunks
             WHERE job_id = $1 AND first_frame < $2 AND first_frame + frames > $3
             ORDER BY first_frame",
        )
        .bind(id)
        .bind(frames.end as i64)
        .bind(frames.start as i64)
        .fetch_all(&self.pool)
        .await?
        .into_iter()
        .map(|r| {
            Ok((
                r.try_get::<i64, _>("first_frame")? as u64,
                r.try_get("body")?,
            ))
        })
        .collect()
    }

    /// How many jobs are in each status (every status present).
    pub async fn job_counts(&self) -> Result<Vec<(JobStatus, u64)>, StoreError> {
        let rows = sqlx::query("SELECT status, COUNT(*) AS n FROM jobs GROUP BY status")
            .fetch_all(&self.pool)
            .await?;
        let mut counts = HashMap::new();
        for r in rows {
            let status: String = r.try_get("status")?;
            let n: i64 = r.try_get("n")?;
            counts.insert(
                JobStatus::from_str(&status).map_err(StoreError::Corrupt)?,
                n as u64,
            );
        }
        Ok(JobStatus::ALL
            .iter()
            .map(|s| (*s, counts.get(s).copied().unwrap_or(0)))
            .collect())
    }

    /// Stores `model` as the next version of an actuator's model.
    pub async fn insert_model(
        &self,
        actuator_id: &str,
        model: VoltageModel,
        calibrations: &[Calibration],
    ) -> Result<StoredModel, StoreError> {
        let created_at_ms = now_ms();
        let mut tx = self.pool.begin().await?;
        if let Some(lock) = self.dialect.model_lock(actuator_id) {
            lock.execute(&mut *tx).await?;
        }
        let version: i64 = sqlx::query(
            "INSERT INTO voltage_models (actuator_id, version, format, length_mm, links,
                                         window_start_s, window_end_s, starts_at_neutral, created_at_ms)
             SELECT $1, COALESCE(MAX(version), 0) + 1, $2, $3, $4, $5, $6, $7, $8
             FROM voltage_models WHERE actuator_id = $1
             RETURNING version",
        )
        .bind(actuator_id)
        .bind(&model.format)
        .bind(model.length_mm)
        .bind(model.links as i64)
        .bind(model.window_s[0])
        .bind(model.window_s[1])
        .bind(model.starts_at_neutral as i64)
        .bind(created_at_ms)
        .fetch_one(&mut *tx)
        .await?
        .try_get("version")?;
        for step in &model.steps {
            sqlx::query(
                "INSERT INTO model_steps (actuator_id, version, voltage_v, window_start_s, window_end_s,
                                          rms_x_mm, rms_y_mm, samples)
                 VALUES ($1, $2, $3, $4, $5, $6, $7, $8)",
            )
            .bind(actuator_id)
            .bind(version)
            .bind(step.voltage)
            .bind(step.window_s[0])
            .bind(step.window_s[1])
            .bind(step.rms_x_mm)
            .bind(step.rms_y_mm)
            .bind(step.samples as i64)
            .execute(&mut *tx)
            .await?;
            for (axis, quintic) in [("x", &step.a), ("y", &step.b)] {
                for (power, value) in quintic.0.iter().enumerate() {
                    sqlx::query(
                        "INSERT INTO model_coefficients (actuator_id, version, voltage_v, axis, power, value)
                         VALUES ($1, $2, $3, $4, $5, $6)",
                    )
                    .bind(actuator_id)
                    .bind(version)
                    .bind(step.voltage)
                    .bind(axis)
                    .bind(power as i64)
                    .bind(*value)
                    .execute(&mut *tx)
                    .await?;
                }
            }
        }
        for c in calibrations {
            let track = TipTrackJson::from(&c.track);
            sqlx::query(
                "INSERT INTO model_calibrations (actuator_id, version, voltage_v, track)
                 VALUES ($1, $2, $3, $4)",
            )
            .bind(actuator_id)
            .bind(version)
            .bind(c.voltage)
            .bind(serde_json::to_string(&track).map_err(|e| StoreError::Corrupt(e.to_string()))?)
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        Ok(StoredModel {
            actuator_id: actuator_id.to_string(),
            version: version as u32,
            created_at_ms,
            model,
        })
    }

    /// The calibration tracks model `version` of an actuator was fitted
    /// to, by increasing voltage (none for models stored before they were
    /// kept).
    pub async fn model_calibrations(
        &self,
        actuator_id: &str,
        version: u32,
    ) -> Result<Vec<Calibration>, StoreError> {
        sqlx::query(
            "SELECT voltage_v, track FROM model_calibrations
             WHERE actuator_id = $1 AND version = $2 ORDER BY voltage_v",
        )
        .bind(actuator_id)
        .bind(version as i64)
        .fetch_all(&self.pool)
        .await?
        .iter()
        .map(|row| {
            let text: String = row.try_get("track")?;
            let corrupt = |e: String| {
                StoreError::Corrupt(format!("calibration of {actuator_id} v{version}: {e}"))
            };
            let json: TipTrackJson =
                serde_json::from_str(&text).map_err(|e| corrupt(e.to_string()))?;
            Ok(Calibration {
                voltage: row.try_get("voltage_v")?,
                track: TipTrack::try_from(json).map_err(|e| corrupt(e.to_string()))?,
            })
        })
        .collect()
    }

    /// The current (latest) model of an actuator.
    pub async fn model(&self, actuator_id: &str) -> Result<Option<StoredModel>, StoreError> {
        let latest: Option<i64> = sqlx::query(
            "SELECT MAX(version) AS version FROM voltage_models WHERE actuator_id = $1",
        )
        .bind(actuator_id)
        .fetch_one(&self.pool)
        .await?
        .try_get("version")?;
        match latest {
            Some(version) => self.model_version(actuator_id, version).await,
            None => Ok(None),
        }
    }

    /// Model `version` of an actuator, rebuilt from its rows.
    pub async fn model_version(
        &self,
        actuator_id: &str,
        version: i64,
    ) -> Result<Option<StoredModel>, StoreError> {
        let Some(head) = sqlx::query(
            "SELECT format, length_mm, links, window_start_s, window_end_s, starts_at_neutral, created_at_ms
             FROM voltage_models WHERE actuator_id = $1 AND version = $2",
        )
        .bind(actuator_id)
        .bind(version)
        .fetch_optional(&self.pool)
        .await?
        else {
            return Ok(None);
        };
        let steps = sqlx::query(
            "SELECT voltage_v, window_start_s, window_end_s, rms_x_mm, rms_y_mm, samples
             FROM model_steps WHERE actuator_id = $1 AND version = $2 ORDER BY voltage_v",
        )
        .bind(actuator_id)
        .bind(version)
        .fetch_all(&self.pool)
        .await?;
        let coefficients = sqlx::query(
            "SELECT voltage_v, axis, power, value FROM model_coefficients
             WHERE actuator_id = $1 AND version = $2",
        )
        .bind(actuator_id)
        .bind(version)
        .fetch_all(&self.pool)
        .await?;
        let corrupt = |m: String| {
            StoreError::Corrupt(format!("model {version} of actuator {actuator_id}: {m}"))
        };
        let mut fits = Vec::with_capacity(steps.len());
        for s in &steps {
            fits.push(StepFit {
                voltage: s.try_get("voltage_v")?,
                a: Quintic([0.0; 6]),
                b: Quintic([0.0; 6]),
                rms_x_mm: s.try_get("rms_x_mm")?,
                rms_y_mm: s.try_get("rms_y_mm")?,
                window_s: [s.try_get("window_start_s")?, s.try_get("window_end_s")?],
                samples: s.try_get::<i64, _>("samples")? as usize,
            });
        }
        let mut seen = 0;
        for c in &coefficients {
            let voltage: f64 = c.try_get("voltage_v")?;
            let axis: String = c.try_get("axis")?;
            let power: i64 = c.try_get("power")?;
            let step = fits
                .iter_mut()
                .find(|s| s.voltage == voltage)
                .ok_or_else(|| corrupt(format!("a coefficient of {voltage} V has no step")))?;
            let quintic = match axis.as_str() {
                "x" => &mut step.a,
                "y" => &mut step.b,
                _ => return Err(corrupt(format!("unknown axis {axis:?}"))),
            };
            *quintic
                .0
                .get_mut(power as usize)
                .ok_or_else(|| corrupt(format!("power {power} is not 0..=5")))? =
                c.try_get("value")?;
            seen += 1;
        }
        if seen != fits.len() * 12 {
            return Err(corrupt(format!(
                "{seen} coefficients for {} voltages (12 each expected)",
                fits.len()
            )));
        }
        let model = VoltageModel {
            format: head.try_get("format")?,
            length_mm: head.try_get("length_mm")?,
            links: head.try_get::<i64, _>("links")? as usize,
            window_s: [
                head.try_get("window_start_s")?,
                head.try_get("window_end_s")?,
            ],
            starts_at_neutral: head.try_get::<i64, _>("starts_at_neutral")? != 0,
            steps: fits,
        };
        model.validate().map_err(|e| corrupt(e.to_string()))?;
        Ok(Some(StoredModel {
            actuator_id: actuator_id.to_string(),
            version: version as u32,
            created_at_ms: head.try_get("created_at_ms")?,
            model,
        }))
    }

    /// The model versions of an actuator, oldest first.
    pub async fn model_versions(&self, actuator_id: &str) -> Result<Vec<u32>, StoreError> {
        sqlx::query("SELECT version FROM voltage_models WHERE actuator_id = $1 ORDER BY version")
            .bind(actuator_id)
            .fetch_all(&self.pool)
            .await?
            .iter()
            .map(|r| Ok(r.try_get::<i64, _>("version")? as u32))
            .collect()
    }

    /// Waits for jobs queued by any replica, where the backend can say so
    /// (PostgreSQL `LISTEN`); `None` where it cannot (SQLite, whose only
    /// writer is this process).
    pub async fn queue_events(&self) -> Option<dialect::QueueEvents> {
        self.dialect.queue_events(&self.url).await
    }
}

fn job_from_row(row: &AnyRow) -> Result<JobInfo, StoreError> {
    let status: String = row.try_get("status")?;
    Ok(JobInfo {
        id: row.try_get("id")?,
        status: JobStatus::from_str(&status).map_err(StoreError::Corrupt)?,
        kind: row.try_get("kind")?,
        actuator_id: row.try_get("actuator_id")?,
        progress: Progress {
            done: row.try_get::<i64, _>("frames_done")? as u64,
            total: row.try_get::<i64, _>("frames_total")? as u64,
        },
        error: row.try_get("error")?,
        created_at_ms: row.try_get("created_at_ms")?,
        updated_at_ms: row.try_get("updated_at_ms")?,
    })
}

fn actuator_from_row(row: &AnyRow) -> Result<Actuator, StoreError> {
    let id: String = row.try_get("id")?;
    let options: String = row.try_get("options")?;
    let options = serde_json::from_str(&options)
        .map_err(|e| StoreError::Corrupt(format!("options of actuator {id}: {e}")))?;
    Ok(Actuator {
        name: row.try_get("name")?,
        length_mm: row.try_get("length_mm")?,
        width_mm: row.try_get("width_mm")?,
        thickness_mm: row.try_get("thickness_mm")?,
        links: row.try_get::<i64, _>("links")? as u32,
        options,
        created_at_ms: row.try_get("created_at_ms")?,
        id,
    })
}

/// Milliseconds since the Unix epoch, now.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

/// A database URL without its password, for logs and errors.
pub fn redact(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(s), Some(at)) if at > s => format!("{}://***@{}", &url[..s], &url[at + 1..]),
        _ => url.to_string(),
    }
}
