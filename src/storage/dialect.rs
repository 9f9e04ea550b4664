//! What truly differs between SQLite and PostgreSQL, and nothing else:
//! connecting, the schema (types), taking a job, the locks that keep
//! replicas from racing past a limit, and how JSON is kept.
//!
//! Every other statement is written once, in [`super::Store`], with `$n`
//! placeholders that both databases accept.

use std::borrow::Cow;
use std::str::FromStr;
use std::time::Duration;

use sqlx::any::AnyArguments;
use sqlx::any::{AnyConnectOptions, AnyPoolOptions};
use sqlx::migrate::{Migration, MigrationType, Migrator};
use sqlx::query::Query;
use sqlx::{Any, AnyPool, Executor, SqlSafeStr};

use super::StoreError;

/// The backends this build speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dialect {
    /// One embedded file: the default, nothing to install.
    Sqlite,
    /// A server several replicas share.
    Postgres,
}

/// Advisory-lock key of the queue-limit check (PostgreSQL).
const QUEUE_LOCK: i64 = 0x6561_7073_0000_0001;
/// Advisory-lock namespace of model versions, combined with the actuator
/// (PostgreSQL).
const MODEL_LOCK: i32 = 0x6561_7073;

/// How long a statement waits for a connection: during an outage every
/// request that needs the database answers within this (plus its own
/// work), rather than hanging while the pool retries the connection.
pub const ACQUIRE_TIMEOUT: Duration = Duration::from_millis(1500);

/// The channel on which PostgreSQL replicas announce queued jobs.
const QUEUE_CHANNEL: &str = "eapshape_jobs";

/// Announcements of queued jobs from every replica (PostgreSQL `LISTEN`).
pub struct QueueEvents {
    listener: sqlx::postgres::PgListener,
}

impl QueueEvents {
    /// Waits for the next announcement. A lost connection is re-opened (the
    /// announcements missed meanwhile are what the workers' slow poll is
    /// for), after a pause so an outage does not spin.
    pub async fn next(&mut self) {
        loop {
            match self.listener.recv().await {
                Ok(_) => return,
                Err(e) => {
                    tracing::warn!(error = %e, "LISTEN connection lost; retrying");
                    tokio::time::sleep(Duration::from_secs(1)).await;
                }
            }
        }
    }
}

/// The migrations of one backend, embedded in the binary, in order.
///
/// Listed by hand rather than by `sqlx::migrate!`: the macro needs sqlx's
/// `macros` feature, which compiles the SQLite and PostgreSQL drivers a
/// second time, for the proc-macro (seen in a scratch crate: two builds of
/// `sqlx-sqlite` and of `sqlx-postgres`), on every clean build on two cores —
/// for a directory listing. The runner is still sqlx's own
/// (`_sqlx_migrations`, checksums, PostgreSQL's advisory lock); a test
/// checks that every file in `migrations/<backend>/` is here.
macro_rules! migrations {
    ($dir:literal: $($version:literal $file:literal),+ $(,)?) => {
        &[$(($version, $file, include_str!(concat!("../../migrations/", $dir, "/", $file, ".sql")))),+]
    };
}

/// (version, file stem, SQL) of each migration, in order.
type Embedded = &'static [(i64, &'static str, &'static str)];

const SQLITE_MIGRATIONS: Embedded = migrations!("sqlite":
    1 "0001_init",
    2 "0002_model_coefficients",
    3 "0003_readiness_probe",
    4 "0004_result_chunks",
    5 "0005_tenants",
    6 "0006_model_calibrations",
);
const POSTGRES_MIGRATIONS: Embedded = migrations!("postgres":
    1 "0001_init",
    2 "0002_model_coefficients",
    3 "0003_readiness_probe",
    4 "0004_result_chunks",
    5 "0005_tenants",
    6 "0006_model_calibrations",
);

impl Dialect {
    /// The backend `url` names, or what it should look like.
    pub fn of(url: &str) -> Result<Self, StoreError> {
        if url.starts_with("sqlite:") {
            Ok(Dialect::Sqlite)
        } else if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            Ok(Dialect::Postgres)
        } else {
            Err(StoreError::Url(format!(
                "unsupported database URL {:?}: use sqlite://FILE or postgres://USER@HOST:PORT/DATABASE",
                super::redact(url)
            )))
        }
    }

    /// A pool on `url`, configured for this backend.
    pub(super) async fn connect(self, url: &str) -> Result<AnyPool, StoreError> {
        sqlx::any::install_default_drivers();
        match self {
            Dialect::Sqlite => {
                // Created on first start; the URL may already say how.
                let url = if url.contains("mode=") {
                    url.to_string()
                } else if url.contains('?') {
                    format!("{url}&mode=rwc")
                } else {
                    format!("{url}?mode=rwc")
                };
                let options = AnyConnectOptions::from_str(&url)?;
                // One writer at a time: WAL lets readers go on meanwhile,
                // and a writer waits its turn instead of failing.
                Ok(AnyPoolOptions::new()
                    .max_connections(8)
                    .acquire_timeout(ACQUIRE_TIMEOUT)
                    .after_connect(|conn, _| {
                        Box::pin(async move {
                            conn.execute(
                                "PRAGMA journal_mode = WAL; PRAGMA synchronous = NORMAL; \
                                 PRAGMA busy_timeout = 10000; PRAGMA foreign_keys = ON;",
                            )
                            .await?;
                            Ok(())
                        })
                    })
                    .connect_with(options)
                    .await?)
            }
            Dialect::Postgres => Ok(AnyPoolOptions::new()
                .max_connections(16)
                .acquire_timeout(ACQUIRE_TIMEOUT)
                .connect_with(AnyConnectOptions::from_str(url)?)
                .await?),
        }
    }

    /// Whether `e` says the database is out of reach or cannot write just
    /// now: an outage to wait out (503 and `Retry-After` for clients, a
    /// back-off for workers), not a fault in a request or in our SQL.
    pub(super) fn is_outage(e: &sqlx::Error) -> bool {
        use sqlx::Error;
        match e {
            // The connection failed or broke, or none came in time.
            Error::Io(_) | Error::Tls(_) | Error::PoolTimedOut | Error::WorkerCrashed => true,
            Error::Database(db) => {
                if let Some(pg) = db.try_downcast_ref::<sqlx::postgres::PgDatabaseError>() {
                    let code = pg.code();
                    // 08: connection exception; 57P01-03: the server is
                    // shutting down, crashed, or not yet accepting; 53:
                    // disk full, out of memory, too many connections;
                    // 25006: a read-only (standby) server.
                    code.starts_with("08")
                        || code.starts_with("57P0")
                        || code.starts_with("53")
                        || code == "25006"
                } else if let Some(code) = db
                    .try_downcast_ref::<sqlx::sqlite::SqliteError>()
                    .and(db.code())
                    .and_then(|c| c.parse::<i32>().ok())
                {
                    // The primary result code, under the extended one:
                    // BUSY (the busy timeout ran out), READONLY, IOERR,
                    // FULL, CANTOPEN.
                    matches!(code & 0xff, 5 | 8 | 10 | 13 | 14)
                } else {
                    false
                }
            }
            _ => false,
        }
    }

    /// sqlx's migrator over this backend's embedded migrations.
    pub(super) fn migrator(self) -> Migrator {
        let list = match self {
            Dialect::Sqlite => SQLITE_MIGRATIONS,
            Dialect::Postgres => POSTGRES_MIGRATIONS,
        };
        Migrator::with_migrations(
            list.iter()
                .map(|(version, file, sql)| {
                    // `0002_model_coefficients` is described as
                    // `model_coefficients`, as sqlx's own file source does.
                    let name = file.split_once('_').map_or(*file, |(_, name)| name);
                    Migration::new(
                        *version,
                        Cow::Borrowed(name),
                        MigrationType::Simple,
                        sql.into_sql_str(),
                        false,
                    )
                })
                .collect(),
        )
    }

    /// The file names of the embedded migrations (for the test that none
    /// is forgotten).
    pub fn migration_files(self) -> Vec<String> {
        let list = match self {
            Dialect::Sqlite => SQLITE_MIGRATIONS,
            Dialect::Postgres => POSTGRES_MIGRATIONS,
        };
        list.iter()
            .map(|(_, file, _)| format!("{file}.sql"))
            .collect()
    }

    /// The statement that takes the oldest claimable job. PostgreSQL skips
    /// rows other replicas are taking, so claims never wait on each other;
    /// SQLite runs the one statement under its single-writer lock.
    pub(super) fn claim_sql(self) -> String {
        let skip_locked = match self {
            Dialect::Sqlite => "",
            Dialect::Postgres => " FOR UPDATE SKIP LOCKED",
        };
        format!(
            "UPDATE jobs SET status = 'running', worker = $1, lease_until_ms = $2,
                             attempts = attempts + 1, frames_done = 0, updated_at_ms = $3
             WHERE id = (SELECT id FROM jobs
                         WHERE status = 'queued' OR (status = 'running' AND lease_until_ms < $3)
                         ORDER BY id LIMIT 1{skip_locked})
             RETURNING id, {}, attempts",
            self.json_out("spec")
        )
    }

    /// Holds, until the transaction ends, the lock that serialises the
    /// queue-limit check across replicas. SQLite needs none: the check and
    /// the insert are one statement under its single-writer lock.
    pub(super) fn queue_lock(self) -> Option<Query<'static, Any, AnyArguments>> {
        match self {
            Dialect::Sqlite => None,
            Dialect::Postgres => {
                Some(sqlx::query("SELECT pg_advisory_xact_lock($1)").bind(QUEUE_LOCK))
            }
        }
    }

    /// Likewise for the next model version of one actuator.
    pub(super) fn model_lock(self, actuator_id: &str) -> Option<Query<'static, Any, AnyArguments>> {
        match self {
            Dialect::Sqlite => None,
            Dialect::Postgres => Some(
                sqlx::query("SELECT pg_advisory_xact_lock($1, hashtext($2))")
                    .bind(MODEL_LOCK)
                    .bind(actuator_id.to_string()),
            ),
        }
    }

    /// Tells every replica's idle workers, once the transaction commits,
    /// that a job was queued (PostgreSQL `NOTIFY`; SQLite's only writer is
    /// this process, whose workers the pool's doorbell wakes).
    pub(super) async fn notify_queued(
        self,
        tx: &mut sqlx::Transaction<'_, Any>,
    ) -> Result<(), StoreError> {
        if self == Dialect::Postgres {
            sqlx::query("SELECT pg_notify($1, '')")
                .bind(QUEUE_CHANNEL)
                .execute(&mut **tx)
                .await?;
        }
        Ok(())
    }

    /// A listener for [`Self::notify_queued`], where the backend has one.
    pub(super) async fn queue_events(self, url: &str) -> Option<QueueEvents> {
        if self != Dialect::Postgres {
            return None;
        }
        let mut listener = match sqlx::postgres::PgListener::connect(url).await {
            Ok(l) => l,
            Err(e) => {
                tracing::warn!(error = %e, "LISTEN unavailable; idle workers will poll");
                return None;
            }
        };
        match listener.listen(QUEUE_CHANNEL).await {
            Ok(()) => Some(QueueEvents { listener }),
            Err(e) => {
                tracing::warn!(error = %e, "LISTEN unavailable; idle workers will poll");
                None
            }
        }
    }

    /// A JSON parameter: JSONB on PostgreSQL, TEXT on SQLite.
    pub(super) fn json_in(self, n: usize) -> String {
        match self {
            Dialect::Sqlite => format!("${n}"),
            Dialect::Postgres => format!("${n}::jsonb"),
        }
    }

    /// A JSON column read back as text.
    pub(super) fn json_out(self, column: &str) -> String {
        match self {
            Dialect::Sqlite => column.to_string(),
            Dialect::Postgres => format!("{column}::text AS {column}"),
        }
    }
}
