//! The PostgreSQL backend, for several replicas sharing the work.
//!
//! Workers of every replica claim with `SELECT … FOR UPDATE SKIP LOCKED`, so
//! concurrent claims never wait on each other and never take the same job.
//! The queue limit and model versions, which read-then-write, take a
//! transaction-scoped advisory lock, so replicas cannot race past them.

use std::collections::HashMap;
use std::str::FromStr;
use std::time::Duration;

use async_trait::async_trait;
use sqlx::postgres::{PgConnectOptions, PgPoolOptions, PgRow};
use sqlx::{PgPool, Row};

use super::{
    now_ms, ActuatorRecord, ClaimedJob, Inserted, JobRecord, JobStatus, ModelRecord, NewJob, Store,
    StoreError,
};

/// Advisory-lock key of the queue-limit check.
const QUEUE_LOCK: i64 = 0x6561_7073_0000_0001;
/// Advisory-lock namespace of model versions (combined with the actuator).
const MODEL_LOCK: i32 = 0x6561_7073;

/// The PostgreSQL store.
#[derive(Debug, Clone)]
pub struct PostgresStore {
    pool: PgPool,
}

const JOB_COLUMNS: &str =
    "id, status, kind, actuator_id, frames_done, frames_total, error, created_at_ms, updated_at_ms";

impl PostgresStore {
    /// Connects to `url` (`postgres://user@host:port/database`) and brings
    /// the schema up to date.
    pub async fn open(url: &str) -> Result<Self, StoreError> {
        let options = PgConnectOptions::from_str(url)?;
        let pool = PgPoolOptions::new()
            .max_connections(16)
            .acquire_timeout(Duration::from_secs(10))
            .connect_with(options)
            .await?;
        super::migrate::run_postgres(&pool).await?;
        Ok(Self { pool })
    }

    async fn job_by_key(&self, key: &str) -> Result<Option<Inserted>, StoreError> {
        let row = sqlx::query(sqlx::AssertSqlSafe(format!(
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
}

super::row_mappers!(PgRow);

#[async_trait]
impl Store for PostgresStore {
    async fn ping(&self) -> Result<(), StoreError> {
        sqlx::query("SELECT 1").execute(&self.pool).await?;
        Ok(())
    }

    async fn insert_actuator(&self, a: &ActuatorRecord) -> Result<(), StoreError> {
        sqlx::query(
            "INSERT INTO actuators (id, name, length_mm, width_mm, thickness_mm, links, options, created_at_ms)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8)",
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
        sqlx::query("SELECT * FROM actuators WHERE id = $1")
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
        sqlx::query("SELECT * FROM actuators WHERE id > $1 ORDER BY id LIMIT $2")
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
        let mut tx = self.pool.begin().await?;
        sqlx::query("SELECT pg_advisory_xact_lock($1)")
            .bind(QUEUE_LOCK)
            .execute(&mut *tx)
            .await?;
        let inserted = sqlx::query(
            "INSERT INTO jobs (id, status, kind, actuator_id, spec, idempotency_key, request_hash,
                               frames_total, created_at_ms, updated_at_ms)
             SELECT $1, 'queued', $2, $3, $4, $5, $6, $7, $8, $8
             WHERE (SELECT COUNT(*) FROM jobs WHERE status = 'queued') < $9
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
        .bind(queue_limit as i64)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        tx.commit().await?;
        if inserted == 1 {
            let record = self
                .job(&job.id)
                .await?
                .ok_or_else(|| StoreError::Corrupt("inserted job vanished".into()))?;
            return Ok(Inserted::New(record));
        }
        if let Some(key) = &job.idempotency_key {
            if let Some(found) = self.job_by_key(key).await? {
                return Ok(found);
            }
        }
        Ok(Inserted::QueueFull)
    }

    async fn job(&self, id: &str) -> Result<Option<JobRecord>, StoreError> {
        sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1"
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
            "SELECT {JOB_COLUMNS} FROM jobs WHERE id > $1 AND ($2::TEXT IS NULL OR status = $2)
             ORDER BY id LIMIT $3"
        )))
        .bind(after.unwrap_or(""))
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
            "UPDATE jobs SET status = 'running', worker = $1, lease_until_ms = $2, attempts = attempts + 1,
                             frames_done = 0, updated_at_ms = $3
             WHERE id = (SELECT id FROM jobs
                         WHERE status = 'queued' OR (status = 'running' AND lease_until_ms < $3)
                         ORDER BY id LIMIT 1
                         FOR UPDATE SKIP LOCKED)
             RETURNING id, spec, attempts",
        )
        .bind(worker)
        .bind(now + lease_ms)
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

    async fn complete(
        &self,
        id: &str,
        worker: &str,
        done: u64,
        result: &[u8],
    ) -> Result<bool, StoreError> {
        let mut tx = self.pool.begin().await?;
        let n = sqlx::query(
            "UPDATE jobs SET status = 'succeeded', frames_done = $1, worker = NULL, lease_until_ms = NULL,
                             updated_at_ms = $2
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
            .bind(super::codec::FORMAT)
            .bind(result)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(true)
    }

    async fn fail(&self, id: &str, worker: &str, error: &str) -> Result<bool, StoreError> {
        let n = sqlx::query(
            "UPDATE jobs SET status = 'failed', error = $1, worker = NULL, lease_until_ms = NULL, updated_at_ms = $2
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

    async fn release(&self, id: &str, worker: &str) -> Result<(), StoreError> {
        sqlx::query(
            "UPDATE jobs SET status = 'queued', worker = NULL, lease_until_ms = NULL, frames_done = 0, updated_at_ms = $1
             WHERE id = $2 AND worker = $3 AND status = 'running'",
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
            "UPDATE jobs SET status = 'cancelled', worker = NULL, lease_until_ms = NULL, updated_at_ms = $1
             WHERE id = $2 AND status IN ('queued', 'running')",
        )
        .bind(now_ms())
        .bind(id)
        .execute(&self.pool)
        .await?;
        self.job(id).await
    }

    async fn result(&self, id: &str) -> Result<Option<Vec<u8>>, StoreError> {
        Ok(sqlx::query("SELECT body FROM results WHERE job_id = $1")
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
        let mut tx = self.pool.begin().await?;
        sqlx::query("SELECT pg_advisory_xact_lock($1, hashtext($2))")
            .bind(MODEL_LOCK)
            .bind(actuator_id)
            .execute(&mut *tx)
            .await?;
        let row = sqlx::query(
            "INSERT INTO models (actuator_id, version, model, created_at_ms)
             SELECT $1, COALESCE(MAX(version), 0) + 1, $2, $3 FROM models WHERE actuator_id = $1
             RETURNING version",
        )
        .bind(actuator_id)
        .bind(model)
        .bind(now_ms())
        .fetch_one(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(row.try_get::<i64, _>("version")? as u32)
    }

    async fn model(&self, actuator_id: &str) -> Result<Option<ModelRecord>, StoreError> {
        sqlx::query(
            "SELECT version, model, created_at_ms FROM models WHERE actuator_id = $1 ORDER BY version DESC LIMIT 1",
        )
        .bind(actuator_id)
        .fetch_optional(&self.pool)
        .await?
        .as_ref()
        .map(model_from_row)
        .transpose()
    }

    async fn model_history(&self, actuator_id: &str) -> Result<Vec<ModelRecord>, StoreError> {
        sqlx::query("SELECT version, model, created_at_ms FROM models WHERE actuator_id = $1 ORDER BY version")
            .bind(actuator_id)
            .fetch_all(&self.pool)
            .await?
            .iter()
            .map(model_from_row)
            .collect()
    }
}
