//! Schema migrations, embedded in the binary so a deployed server needs no
//! files beside it. Each backend has its own ordered list (its folder under
//! `migrations/`); applied versions are recorded in `schema_migrations`.

use sqlx::{PgPool, Postgres, Sqlite, SqlitePool};

use super::{now_ms, StoreError};

/// One migration: its version, name and SQL.
pub(crate) struct Migration {
    pub version: i64,
    pub name: &'static str,
    pub sql: &'static str,
}

/// The SQLite migrations, in order.
pub(crate) const SQLITE: &[Migration] = &[Migration {
    version: 1,
    name: "init",
    sql: include_str!("../../migrations/sqlite/0001_init.sql"),
}];

/// The PostgreSQL migrations, in order.
pub(crate) const POSTGRES: &[Migration] = &[Migration {
    version: 1,
    name: "init",
    sql: include_str!("../../migrations/postgres/0001_init.sql"),
}];

/// Applies every SQLite migration not yet applied, each in its own
/// transaction.
pub(crate) async fn run_sqlite(pool: &SqlitePool) -> Result<(), StoreError> {
    sqlx::raw_sql(
        "CREATE TABLE IF NOT EXISTS schema_migrations (
            version BIGINT PRIMARY KEY,
            name TEXT NOT NULL,
            applied_at_ms BIGINT NOT NULL)",
    )
    .execute(pool)
    .await?;
    for m in SQLITE {
        let mut tx = pool.begin().await?;
        let done: Option<(i64,)> = sqlx::query_as::<Sqlite, (i64,)>(
            "SELECT version FROM schema_migrations WHERE version = ?",
        )
        .bind(m.version)
        .fetch_optional(&mut *tx)
        .await?;
        if done.is_none() {
            tracing::info!(version = m.version, name = m.name, "applying migration");
            sqlx::raw_sql(m.sql).execute(&mut *tx).await?;
            sqlx::query(
                "INSERT INTO schema_migrations (version, name, applied_at_ms) VALUES (?, ?, ?)",
            )
            .bind(m.version)
            .bind(m.name)
            .bind(now_ms())
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
    }
    Ok(())
}

/// An arbitrary, fixed key for the advisory lock that serialises replicas
/// migrating the same database at once.
const MIGRATION_LOCK: i64 = 0x6561_7073_6861_7065; // "eapshape"

/// Applies every PostgreSQL migration not yet applied, under an advisory
/// lock so that replicas starting together migrate one at a time.
pub(crate) async fn run_postgres(pool: &PgPool) -> Result<(), StoreError> {
    let mut conn = pool.acquire().await?;
    sqlx::query("SELECT pg_advisory_lock($1)")
        .bind(MIGRATION_LOCK)
        .execute(&mut *conn)
        .await?;
    let outcome = async {
        sqlx::raw_sql(
            "CREATE TABLE IF NOT EXISTS schema_migrations (
                version BIGINT PRIMARY KEY,
                name TEXT NOT NULL,
                applied_at_ms BIGINT NOT NULL)",
        )
        .execute(&mut *conn)
        .await?;
        for m in POSTGRES {
            let done: Option<(i64,)> =
                sqlx::query_as::<Postgres, (i64,)>("SELECT version FROM schema_migrations WHERE version = $1")
                    .bind(m.version)
                    .fetch_optional(&mut *conn)
                    .await?;
            if done.is_none() {
                tracing::info!(version = m.version, name = m.name, "applying migration");
                let mut tx = sqlx::Connection::begin(&mut *conn).await?;
                sqlx::raw_sql(m.sql).execute(&mut *tx).await?;
                sqlx::query("INSERT INTO schema_migrations (version, name, applied_at_ms) VALUES ($1, $2, $3)")
                    .bind(m.version)
                    .bind(m.name)
                    .bind(now_ms())
                    .execute(&mut *tx)
                    .await?;
                tx.commit().await?;
            }
        }
        Ok::<(), StoreError>(())
    }
    .await;
    sqlx::query("SELECT pg_advisory_unlock($1)")
        .bind(MIGRATION_LOCK)
        .execute(&mut *conn)
        .await?;
    outcome
}
