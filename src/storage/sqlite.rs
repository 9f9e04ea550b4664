//! The SQLite backend: one file, WAL journal, created with its schema on
//! first start.
//!
//! SQLite has no `SELECT … FOR UPDATE SKIP LOCKED`; a claim is one
//! `UPDATE … WHERE id = (SELECT … LIMIT 1) RETURNING …` statement, which
//! SQLite runs under its single-writer lock, so two workers can never take
//! the same job.

use std::collections::HashMap;
use std::str::FromStr;
use std::time::Duration;

use async_trait::async_trait;
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteRow, SqliteSynchronous,
};
use sqlx::{Row, SqlitePool};

use super::{
    now_ms, ActuatorRecord, ClaimedJob, Inserted, JobRecord, JobStatus, ModelRecord, NewJob, Store,
    StoreError,
};

/// The SQLite store.
#[derive(Debug, Clone)]
pub struct SqliteStore {
    pool: SqlitePool,
}

const JOB_COLUMNS: &str =
    "id, status, kind, actuator_id, frames_done, frames_total, error, created_at_ms, updated_at_ms";

impl SqliteStore {
    /// Opens (creating if needed) the database at `url` (`sqlite://path`
    /// or `sqlite:path`) and brings its schema up to date.
    pub async fn open(url: &str) -> Result<Self, StoreError> {
        let options = SqliteConnectOptions::from_str(url)?
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Normal)
            .busy_timeout(Duration::from_secs(10))
            .foreign_keys(true);
        let pool = SqlitePoolOptions::new()
            .max_connections(8)
            .connect_with(options)
            .await?;
        super::migrate::run_sqlite(&pool).await?;
        Ok(Self { pool })
    }
}

super::row_mappers!(SqliteRow);

#[async_trait]
impl Store for SqliteStore {
    async fn ping(&self) -> Result<(), StoreError> {
        sqlx::query("SELECT 1").execute(&self.pool).await?;
        Ok(())
    }

    async fn insert_actuator(&self, a: &ActuatorRecord) -> Result<(), StoreError> {
        sqlx::query(
            "INSERT INTO actuators (id, name, length_mm, width_mm, thickness_mm, links, options, created_at_ms)
             VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(&a.id)
        .bind(&a.name)
        .bind(a.length_mm)
        .bind(a.width_mm)
        .bind(a.thickness_mm)
        .bind(a.links as i64)
        .bind(&a.options)
        .bind(a.created_at_ms)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    async fn actuator(&self, id: &str) -> Result<Option<ActuatorRecord>, StoreError> {
        sqlx::query("SELECT * FROM actuators WHERE id = ?")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?
            .as_ref()
            .map(actuator_from_row)
            .transpose()
    }

    async fn actuators(
        &self,
        after: Option<&str>,
        limit: u32,
    ) -> Result<Vec<ActuatorRecord>, StoreError> {
        sqlx::query("SELECT * FROM actuators WHERE id > ? ORDER BY id LIMIT ?")
            .bind(after.unwrap_or(""))
            .bind(limit as i64)
            .fetch_all(&self.pool)
            .await?
            .iter()
            .map(actuator_from_row)
            .collect()
    }

    async fn insert_job(&self, job: &NewJob, queue_limit: u64) -> Result<Inserted, StoreError> {
        if let Some(key) = &job.idempotency_key {
            if let Some(found) = self.job_by_key(key).await? {
                return Ok(found);
            }
        }
        let now = now_ms();
        // One statement: the queue check and the insert are atomic.
        let inserted = sqlx::query(
            "INSERT INTO jobs (id, status, kind, actuator_id, spec, idempotency_key, request_hash,
                               frames_total, created_at_ms, updated_at_ms)
             SELECT ?, 'queued', ?, ?, ?, ?, ?, ?, ?, ?
             WHERE (SELECT COUNT(*) FROM jobs WHERE status = 'queued') < ?
             ON CONFLICT (idempotency_key) DO NOTHING",
        )
        .bind(&job.id)
        .bind(&job.kind)
        .bind(&job.actuator_id)
        .bind(&job.spec)
        .bind(&job.idempotency_key)
        .bind(&job.request_hash)
        .bind(job.frames_total as i64)
        .bind(now)
        .bind(now)
        .bind(queue_limit as i64)
        .execute(&self.pool)
        .await?
        .rows_affected();
        if inserted == 1 {
            let record = self
                .job(&job.id)
                .await?
                .ok_or_else(|| StoreError::Corrupt("inserted job vanished".into()))?;
            return Ok(Inserted::New(record));
        }
        // Either a concurrent retry took the key, or the queue is full.
        if let Some(key) = &job.idempotency_key {
            if let Some(found) = self.job_by_key(key).await? {
                return Ok(found);
            }
        }
        Ok(Inserted::QueueFull)
    }

    async fn job(&self, id: &str) -> Result<Option<JobRecord>, StoreError> {
        sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE id = ?"
        )))
        .bind(id)
        .fetch_optional(&self.pool)
        .await?
        .as_ref()
        .map(job_from_row)
        .transpose()
    }

    async fn jobs(
        &self,
        status: Option<JobStatus>,
        after: Option<&str>,
        limit: u32,
    ) -> Result<Vec<JobRecord>, StoreError> {
        sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE id > ? AND (? IS NULL OR status = ?) ORDER BY id LIMIT ?"
        )))
        .bind(after.unwrap_or(""))
        .bind(status.map(JobStatus::name))
        .bind(status.map(JobStatus::name))
        .bind(limit as i64)
        .fetch_all(&self.pool)
        .await?
        .iter()
        .map(job_from_row)
        .collect()
    }

    async fn claim(&self, worker: &str, lease_ms: i64) -> Result<Option<ClaimedJob>, StoreError> {
        let now = now_ms();
        let row = sqlx::query(
            "UPDATE jobs SET status = 'running', worker = ?, lease_until_ms = ?, attempts = attempts + 1,
                             frames_done = 0, updated_at_ms = ?
             WHERE id = (SELECT id FROM jobs
                         WHERE status = 'queued' OR (status = 'running' AND lease_until_ms < ?)
                         ORDER BY id LIMIT 1)
             RETURNING id, spec, attempts",
        )
        .bind(worker)
        .bind(now + lease_ms)
        .bind(now)
        .bind(now)
        .fetch_optional(&self.pool)
        .await?;
        row.map(|r| {
            Ok(ClaimedJob {
                id: r.try_get("id")?,
                spec: r.try_get("spec")?,
                attempts: r.try_get::<i64, _>("attempts")? as u32,
            })
        })
        .transpose()
    }

    async fn heartbeat(
        &self,
        id: &str,
        worker: &str,
        done: u64,
        lease_ms: i64,
    ) -> Result<bool, StoreError> {
        let now = now_ms();
        let n = sqlx::query(
            "UPDATE jobs SET frames_done = ?, lease_until_ms = ?, updated_at_ms = ?
             WHERE id = ? AND worker = ? AND status = 'running'",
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

    async fn complete(
        &self,
        id: &str,
        worker: &str,
        done: u64,
        result: &[u8],
    ) -> Result<bool, StoreError> {
        let mut tx = self.pool.begin().await?;
        let n = sqlx::query(
            "UPDATE jobs SET status = 'succeeded', frames_done = ?, worker = NULL, lease_until_ms = NULL,
                             updated_at_ms = ?
             WHERE id = ? AND worker = ? AND status = 'running'",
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
        sqlx::query("INSERT INTO results (job_id, format, body) VALUES (?, ?, ?)")
            .bind(id)
            .bind(super::codec::FORMAT)
            .bind(result)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(true)
    }

    async fn fail(&self, id: &str, worker: &str, error: &str) -> Result<bool, StoreError> {
        let n = sqlx::query(
            "UPDATE jobs SET status = 'failed', error = ?, worker = NULL, lease_until_ms = NULL, updated_at_ms = ?
             WHERE id = ? AND worker = ? AND status = 'running'",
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

    async fn release(&self, id: &str, worker: &str) -> Result<(), StoreError> {
        sqlx::query(
            "UPDATE jobs SET status = 'queued', worker = NULL, lease_until_ms = NULL, frames_done = 0, updated_at_ms = ?
             WHERE id = ? AND worker = ? AND status = 'running'",
        )
        .bind(now_ms())
        .bind(id)
        .bind(worker)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    async fn cancel(&self, id: &str) -> Result<Option<JobRecord>, StoreError> {
        sqlx::query(
            "UPDATE jobs SET status = 'cancelled', worker = NULL, lease_until_ms = NULL, updated_at_ms = ?
             WHERE id = ? AND status IN ('queued', 'running')",
        )
        .bind(now_ms())
        .bind(id)
        .execute(&self.pool)
        .await?;
        self.job(id).await
    }

    async fn result(&self, id: &str) -> Result<Option<Vec<u8>>, StoreError> {
        Ok(sqlx::query("SELECT body FROM results WHERE job_id = ?")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?
            .map(|r| r.try_get("body"))
            .transpose()?)
    }

    async fn job_counts(&self) -> Result<HashMap<JobStatus, u64>, StoreError> {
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
        Ok(counts)
    }

    async fn insert_model(&self, actuator_id: &str, model: &str) -> Result<u32, StoreError> {
        let row = sqlx::query(
            "INSERT INTO models (actuator_id, version, model, created_at_ms)
             SELECT ?, COALESCE(MAX(version), 0) + 1, ?, ? FROM models WHERE actuator_id = ?
             RETURNING version",
        )
        .bind(actuator_id)
        .bind(model)
        .bind(now_ms())
        .bind(actuator_id)
        .fetch_one(&self.pool)
        .await?;
        Ok(row.try_get::<i64, _>("version")? as u32)
    }

    async fn model(&self, actuator_id: &str) -> Result<Option<ModelRecord>, StoreError> {
        sqlx::query("SELECT version, model, created_at_ms FROM models WHERE actuator_id = ? ORDER BY version DESC LIMIT 1")
            .bind(actuator_id)
            .fetch_optional(&self.pool)
            .await?
            .as_ref()
            .map(model_from_row)
            .transpose()
    }

    async fn model_history(&self, actuator_id: &str) -> Result<Vec<ModelRecord>, StoreError> {
        sqlx::query("SELECT version, model, created_at_ms FROM models WHERE actuator_id = ? ORDER BY version")
            .bind(actuator_id)
            .fetch_all(&self.pool)
            .await?
            .iter()
            .map(model_from_row)
            .collect()
    }
}

impl SqliteStore {
    async fn job_by_key(&self, key: &str) -> Result<Option<Inserted>, StoreError> {
        let row = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {JOB_COLUMNS}, request_hash FROM jobs WHERE idempotency_key = ?"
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
}
