//! Schema migrations, embedded in the binary so a deployed server needs no
//! files beside it. Each backend has its own ordered list (its folder under
//! `migrations/`); applied versions are recorded in `schema_migrations`.

use sqlx::{Sqlite, SqlitePool};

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

/// Applies every migration not yet applied, each in its own transaction.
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
