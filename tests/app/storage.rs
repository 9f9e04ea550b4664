//! The `Store` contract, run against both backends: a real SQLite file and
//! a real PostgreSQL database (the machine's server; a fresh database per
//! test, dropped afterwards). `EAPSHAPE_TEST_POSTGRES` names the server's
//! admin URL (default `postgres://postgres@127.0.0.1:5432/test`).

use crate::common::step_response;
use crate::support;

use eapshape::actuator::Actuator;
use eapshape::job::{JobKind, JobStatus, ResolvedJob};
use eapshape::model::{Calibration, FitOptions, VoltageModel};
use eapshape::solver::SolveOptions;
use eapshape::storage::dialect::QueueEvents;
use eapshape::storage::{codec, Dialect, EncodedResult, Inserted, NewJob, QueueLimits, Store};
use eapshape::tenant::{key_hash, Tenant};
use eapshape::track::TipTrackJson;
use sqlx::Row;
use support::{PostgresDatabase, Scratch};

/// A resolved job of 81 frames, told apart from others by its `voltage`.
fn resolved(tag: f64) -> ResolvedJob {
    let t: Vec<f64> = (0..81).map(|k| k as f64 / 30.0).collect();
    ResolvedJob {
        kind: JobKind::Track,
        actuator_id: None,
        link_lengths_mm: vec![1.25; 16],
        options: SolveOptions::default(),
        track: TipTrackJson {
            x: t.iter().map(|t| -0.1 * t).collect(),
            y: vec![20.0; 81],
            t,
        },
        tip_rates: None,
        voltage: Some(tag),
        extrapolated: false,
    }
}

/// A queue limit of `total` jobs (a tenant's share is tested apart).
fn limits(total: u64) -> QueueLimits {
    QueueLimits {
        total,
        per_tenant: u64::MAX >> 1,
    }
}

fn job(id: &str, key: Option<&str>, hash: &str) -> NewJob {
    NewJob {
        id: id.to_string(),
        tenant: Tenant::open(),
        job: resolved(id.len() as f64 + id.bytes().map(f64::from).sum::<f64>()),
        idempotency_key: key.map(str::to_string),
        request_hash: hash.to_string(),
    }
}

/// A stand-in result of 81 frames in chunks of 40: header `tag`, chunks
/// `"tag 0"`, `"tag 40"`, `"tag 80"` (storage keeps bytes; it does not read
/// them).
fn encoded(tag: &str) -> EncodedResult {
    EncodedResult {
        header: tag.as_bytes().to_vec(),
        chunks: [(0, 40), (40, 40), (80, 1)]
            .map(|(first, frames)| (first, frames, format!("{tag} {first}").into_bytes()))
            .to_vec(),
    }
}

fn actuator(id: &str) -> Actuator {
    Actuator {
        id: id.to_string(),
        name: format!("actuator {id}"),
        length_mm: 20.0,
        width_mm: 3.0,
        thickness_mm: 0.17,
        links: 16,
        options: SolveOptions::default(),
        created_at_ms: 1,
    }
}

/// A model fitted to step responses at `volts` (V).
fn model(volts: &[f64]) -> VoltageModel {
    let t: Vec<f64> = (0..=60).map(|k| k as f64 * 0.25).collect();
    let calibrations: Vec<Calibration> = volts
        .iter()
        .map(|v| Calibration {
            voltage: *v,
            track: step_response(*v, &t, 20.0),
        })
        .collect();
    VoltageModel::fit(
        &calibrations,
        &FitOptions {
            length_mm: 20.0,
            links: 16,
            start_at_neutral: true,
        },
    )
    .unwrap()
}

async fn contract(store: Store) {
    let open = Tenant::open();
    store.ping().await.unwrap();

    // Actuators, paged by id.
    for id in ["a1", "a2", "a3"] {
        store.insert_actuator(&open, &actuator(id)).await.unwrap();
    }
    assert_eq!(
        store.actuator(&open, "a2").await.unwrap().unwrap(),
        actuator("a2")
    );
    assert!(store.actuator(&open, "nope").await.unwrap().is_none());
    let page = store.actuators(&open, None, 2).await.unwrap();
    assert_eq!(
        page.iter().map(|a| a.id.as_str()).collect::<Vec<_>>(),
        ["a1", "a2"]
    );
    let rest = store.actuators(&open, Some("a2"), 2).await.unwrap();
    assert_eq!(
        rest.iter().map(|a| a.id.as_str()).collect::<Vec<_>>(),
        ["a3"]
    );

    // Jobs: idempotency and the queue limit.
    let Inserted::New(j1) = store
        .insert_job(&job("j1", Some("key"), "h1"), limits(3))
        .await
        .unwrap()
    else {
        panic!("j1 not inserted");
    };
    assert_eq!(
        (j1.status, j1.progress.total, j1.progress.done),
        (JobStatus::Queued, 81, 0)
    );
    match store
        .insert_job(&job("j1-retry", Some("key"), "h1"), limits(3))
        .await
        .unwrap()
    {
        Inserted::Existing(j, hash) => assert_eq!((j.id.as_str(), hash.as_str()), ("j1", "h1")),
        other => panic!("retry inserted again: {other:?}"),
    }
    assert!(matches!(
        store
            .insert_job(&job("j2", None, "h2"), limits(3))
            .await
            .unwrap(),
        Inserted::New(_)
    ));
    assert!(matches!(
        store
            .insert_job(&job("j3", None, "h3"), limits(3))
            .await
            .unwrap(),
        Inserted::New(_)
    ));
    assert_eq!(
        store
            .insert_job(&job("j4", None, "h4"), limits(3))
            .await
            .unwrap(),
        Inserted::QueueFull
    );
    let queued = store
        .jobs(&open, Some(JobStatus::Queued), None, 10)
        .await
        .unwrap();
    assert_eq!(
        queued.iter().map(|j| j.id.as_str()).collect::<Vec<_>>(),
        ["j1", "j2", "j3"]
    );

    // Claims: oldest first, never the same job twice.
    let c1 = store.claim("w1", 60_000).await.unwrap().unwrap();
    let c2 = store.claim("w2", 60_000).await.unwrap().unwrap();
    assert_eq!((c1.id.as_str(), c2.id.as_str()), ("j1", "j2"));
    assert_eq!(c1.job.as_ref().unwrap(), &job("j1", None, "").job);
    assert_eq!(c1.attempts, 1);
    assert!(store.heartbeat("j1", "w1", 40, 60_000).await.unwrap());
    assert_eq!(
        store.job(&open, "j1").await.unwrap().unwrap().progress.done,
        40
    );
    // Only the holder renews or completes.
    assert!(!store.heartbeat("j1", "w2", 41, 60_000).await.unwrap());
    assert!(!store.complete("j1", "w2", 81, &encoded("x")).await.unwrap());
    assert!(store
        .complete("j1", "w1", 81, &encoded("result"))
        .await
        .unwrap());
    assert_eq!(
        store.result("j1").await.unwrap().unwrap(),
        (codec::FORMAT.to_string(), b"result".to_vec())
    );
    // A range reads the chunks that hold any of its frames, in order.
    let chunks = |frames| {
        let store = store.clone();
        async move {
            let found = store.result_chunks("j1", frames).await.unwrap();
            found
                .into_iter()
                .map(|(first, body)| (first, String::from_utf8(body).unwrap()))
                .collect::<Vec<_>>()
        }
    };
    let c = |first: u64, body: &str| (first, body.to_string());
    assert_eq!(chunks(0..10).await, [c(0, "result 0")]);
    assert_eq!(chunks(39..41).await, [c(0, "result 0"), c(40, "result 40")]);
    assert_eq!(
        chunks(40..81).await,
        [c(40, "result 40"), c(80, "result 80")]
    );
    assert_eq!(chunks(0..81).await.len(), 3);
    assert!(chunks(81..100).await.is_empty());
    assert!(
        !store
            .complete("j1", "w1", 81, &encoded("again"))
            .await
            .unwrap(),
        "completed twice"
    );
    let done = store.job(&open, "j1").await.unwrap().unwrap();
    assert_eq!(
        (done.status, done.progress.done),
        (JobStatus::Succeeded, 81)
    );

    // Cancelling a running job makes its worker's next renewal fail.
    let cancelled = store.cancel(&open, "j2").await.unwrap().unwrap();
    assert_eq!(cancelled.status, JobStatus::Cancelled);
    assert!(!store.heartbeat("j2", "w2", 10, 60_000).await.unwrap());
    assert!(!store
        .complete("j2", "w2", 81, &encoded("late"))
        .await
        .unwrap());
    assert!(store.result("j2").await.unwrap().is_none());
    assert!(store.cancel(&open, "nope").await.unwrap().is_none());

    // A lease that runs out lets another worker take the job over.
    // (A 500 ms lease: long enough that a loaded machine cannot let it
    // lapse before the next claim, short enough to wait out.)
    let c3 = store.claim("w3", 500).await.unwrap().unwrap();
    assert_eq!(c3.id, "j3");
    assert!(
        store.claim("w4", 60_000).await.unwrap().is_none(),
        "the lease still holds"
    );
    tokio::time::sleep(std::time::Duration::from_millis(600)).await;
    let again = store.claim("w4", 60_000).await.unwrap().unwrap();
    assert_eq!((again.id.as_str(), again.attempts), ("j3", 2));
    assert!(
        !store.heartbeat("j3", "w3", 5, 60_000).await.unwrap(),
        "the old worker lost it"
    );
    // Handing a job back queues it again; failing records why.
    store.release("j3", "w4").await.unwrap();
    assert_eq!(
        store.job(&open, "j3").await.unwrap().unwrap().status,
        JobStatus::Queued
    );
    let c5 = store.claim("w5", 60_000).await.unwrap().unwrap();
    assert!(store
        .fail(&c5.id, "w5", "stored job is unreadable")
        .await
        .unwrap());
    let failed = store.job(&open, "j3").await.unwrap().unwrap();
    assert_eq!(
        (failed.status, failed.error.as_deref()),
        (JobStatus::Failed, Some("stored job is unreadable"))
    );

    let counts = store.job_counts().await.unwrap();
    assert_eq!(
        counts,
        [
            (JobStatus::Queued, 0),
            (JobStatus::Running, 0),
            (JobStatus::Succeeded, 1),
            (JobStatus::Failed, 1),
            (JobStatus::Cancelled, 1),
        ]
    );

    // Models: versions, the latest current, history kept.
    // Models: versions, the latest current, history kept, every double
    // back exactly as it went in.
    let (first, refit) = (model(&[0.5, 1.0]), model(&[0.25, 0.75, 1.0]));
    assert!(store.model("a1").await.unwrap().is_none());
    let stored = store.insert_model("a1", first.clone(), &[]).await.unwrap();
    assert_eq!((stored.actuator_id.as_str(), stored.version), ("a1", 1));
    let version = |m: eapshape::actuator::StoredModel| m.version;
    assert_eq!(
        version(store.insert_model("a1", refit.clone(), &[]).await.unwrap()),
        2
    );
    assert_eq!(
        version(store.insert_model("a2", first.clone(), &[]).await.unwrap()),
        1
    );
    let current = store.model("a1").await.unwrap().unwrap();
    assert_eq!((current.version, &current.model), (2, &refit));
    assert_eq!(current.actuator_id, "a1");
    let old = store.model_version("a1", 1).await.unwrap().unwrap();
    assert_eq!(old.model, first);
    assert_eq!(store.model_versions("a1").await.unwrap(), [1, 2]);
    assert!(store.model_version("a1", 3).await.unwrap().is_none());
    // The calibration tracks a model was fitted to, kept beside it.
    assert!(store.model_calibrations("a1", 2).await.unwrap().is_empty());
    let calibrations = vec![
        eapshape::model::Calibration {
            voltage: 0.5,
            track: eapshape::TipTrack::new(vec![0.0, 0.1], vec![0.0, 0.3], vec![20.0, 19.9])
                .unwrap(),
        },
        eapshape::model::Calibration {
            voltage: 0.25,
            track: eapshape::TipTrack::new(vec![0.0], vec![0.1], vec![19.99]).unwrap(),
        },
    ];
    let with = store
        .insert_model("a2", first.clone(), &calibrations)
        .await
        .unwrap();
    let back = store.model_calibrations("a2", with.version).await.unwrap();
    assert_eq!(back.len(), 2);
    assert_eq!(
        (back[0].voltage, &back[0].track),
        (0.25, &calibrations[1].track)
    );
    assert_eq!(
        (back[1].voltage, &back[1].track),
        (0.5, &calibrations[0].track)
    );
}

/// The coefficients are rows a lab can query: A_3 of actuator a1 at 0.75 V.
async fn coefficients_answer_sql(url: &str) {
    let expected = model(&[0.25, 0.75, 1.0]);
    let step = expected.steps.iter().find(|s| s.voltage == 0.75).unwrap();
    let pool = sqlx::AnyPool::connect(url).await.unwrap();
    let a3: f64 = sqlx::query(
        "SELECT value FROM model_coefficients
         WHERE actuator_id = 'a1' AND voltage_v = 0.75 AND axis = 'x' AND power = 3
           AND version = (SELECT MAX(version) FROM voltage_models WHERE actuator_id = 'a1')",
    )
    .fetch_one(&pool)
    .await
    .unwrap()
    .get("value");
    assert_eq!(a3, step.a.0[3]);
    let quality = sqlx::query(
        "SELECT rms_x_mm, window_end_s FROM model_steps
         WHERE actuator_id = 'a1' AND version = 2 AND voltage_v = 0.75",
    )
    .fetch_one(&pool)
    .await
    .unwrap();
    assert_eq!(quality.get::<f64, _>("rms_x_mm"), step.rms_x_mm);
    assert_eq!(quality.get::<f64, _>("window_end_s"), step.window_s[1]);
    pool.close().await;
}

/// Tenants: another tenant's actuators and jobs are not there for reading,
/// listing or cancelling; a tenant's share of the queue is limited; keys
/// are found by hash until revoked.
async fn tenants(store: &Store) {
    let (open, lab) = (Tenant::open(), Tenant::named("lab"));
    store.insert_actuator(&lab, &actuator("t1")).await.unwrap();
    assert!(store.actuator(&open, "t1").await.unwrap().is_none());
    assert_eq!(
        store.actuator(&lab, "t1").await.unwrap().unwrap(),
        actuator("t1")
    );
    let listed = |items: Vec<eapshape::actuator::Actuator>| {
        items.into_iter().map(|a| a.id).collect::<Vec<_>>()
    };
    assert_eq!(
        listed(store.actuators(&lab, None, 100).await.unwrap()),
        ["t1"]
    );
    assert!(!listed(store.actuators(&open, None, 100).await.unwrap()).contains(&"t1".to_string()));

    // The open tenant's j1 holds idempotency key "key"; the service stores
    // another tenant's keys scoped, so the same key is a new job for it.
    let lab_job = |id: &str, key: Option<&str>| NewJob {
        tenant: lab.clone(),
        ..job(id, key, "h")
    };
    let share = QueueLimits {
        total: 1000,
        per_tenant: 1,
    };
    assert!(matches!(
        store
            .insert_job(&lab_job("t-j1", Some(&lab.scoped_key("key"))), share)
            .await
            .unwrap(),
        Inserted::New(_)
    ));
    assert_eq!(
        store
            .insert_job(&lab_job("t-j2", None), share)
            .await
            .unwrap(),
        Inserted::TenantQueueFull
    );
    assert!(store.job(&open, "t-j1").await.unwrap().is_none());
    assert!(store.cancel(&open, "t-j1").await.unwrap().is_none());
    let held = store.job(&lab, "t-j1").await.unwrap().unwrap();
    assert_eq!(
        held.status,
        JobStatus::Queued,
        "not cancelled by another tenant"
    );
    let jobs = store.jobs(&lab, None, None, 100).await.unwrap();
    assert_eq!(
        jobs.iter().map(|j| j.id.as_str()).collect::<Vec<_>>(),
        ["t-j1"]
    );
    assert!(store
        .jobs(&open, None, None, 1000)
        .await
        .unwrap()
        .iter()
        .all(|j| j.id != "t-j1"));

    assert!(!store.has_keys().await.unwrap());
    store
        .insert_key("k1", &lab, &key_hash("secret"))
        .await
        .unwrap();
    assert!(store.has_keys().await.unwrap());
    assert_eq!(
        store.key_tenant(&key_hash("secret")).await.unwrap(),
        Some(lab.clone())
    );
    assert_eq!(store.key_tenant(&key_hash("other")).await.unwrap(), None);
    assert!(store.revoke_key("k1").await.unwrap());
    assert!(!store.revoke_key("k1").await.unwrap(), "revoked once");
    assert_eq!(store.key_tenant(&key_hash("secret")).await.unwrap(), None);
    assert!(!store.has_keys().await.unwrap());
    let keys = store.keys().await.unwrap();
    assert_eq!((keys.len(), keys[0].tenant.as_str()), (1, "lab"));
    assert!(keys[0].revoked_at_ms.is_some());
}

/// Many workers claiming at once take every job exactly once.
async fn concurrent_claims(store: Store) {
    for k in 0..40 {
        store
            .insert_job(&job(&format!("c{k:02}"), None, "h"), limits(1000))
            .await
            .unwrap();
    }
    let tasks: Vec<_> = (0..8)
        .map(|w| {
            let store = store.clone();
            tokio::spawn(async move {
                let mut mine = Vec::new();
                while let Some(c) = store.claim(&format!("w{w}"), 60_000).await.unwrap() {
                    mine.push(c.id);
                }
                mine
            })
        })
        .collect();
    let mut all = Vec::new();
    for t in tasks {
        all.extend(t.await.unwrap());
    }
    all.sort();
    let expected: Vec<String> = (0..40).map(|k| format!("c{k:02}")).collect();
    assert_eq!(all, expected);
}

#[tokio::test]
async fn sqlite_keeps_the_store_contract() {
    let scratch = Scratch::new("store-sqlite");
    let store = Store::open(&scratch.database_url()).await.unwrap();
    assert_eq!(store.dialect(), Dialect::Sqlite);
    contract(store.clone()).await;
    tenants(&store).await;
    coefficients_answer_sql(&scratch.database_url()).await;
    let scratch = Scratch::new("store-sqlite-claims");
    concurrent_claims(Store::open(&scratch.database_url()).await.unwrap()).await;
}

#[tokio::test]
async fn postgres_keeps_the_store_contract() {
    let db = PostgresDatabase::create("contract").await;
    let store = Store::open(&db.url).await.unwrap();
    assert_eq!(store.dialect(), Dialect::Postgres);
    contract(store.clone()).await;
    tenants(&store).await;
    coefficients_answer_sql(&db.url).await;
    store.close().await;
    let claims = PostgresDatabase::create("claims").await;
    concurrent_claims(Store::open(&claims.url).await.unwrap()).await;
    db.drop().await;
    claims.drop().await;
}

#[tokio::test]
async fn migrations_are_applied_once() {
    let scratch = Scratch::new("store-migrate");
    Store::open(&scratch.database_url()).await.unwrap();
    let store = Store::open(&scratch.database_url()).await.unwrap();
    let open = Tenant::open();
    store.insert_actuator(&open, &actuator("x")).await.unwrap();
    let db = PostgresDatabase::create("migrate").await;
    // Replicas starting together: sqlx's advisory lock lets one migrate.
    let (a, b) = tokio::join!(Store::open(&db.url), Store::open(&db.url));
    a.unwrap()
        .insert_actuator(&open, &actuator("x"))
        .await
        .unwrap();
    assert!(b.unwrap().actuator(&open, "x").await.unwrap().is_some());
    db.drop().await;
}

#[test]
fn every_migration_file_is_embedded() {
    for (dialect, dir) in [(Dialect::Sqlite, "sqlite"), (Dialect::Postgres, "postgres")] {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("migrations")
            .join(dir);
        let mut files: Vec<String> = std::fs::read_dir(&path)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|f| f.ends_with(".sql"))
            .collect();
        files.sort();
        assert_eq!(files, dialect.migration_files(), "{}", path.display());
    }
}

/// A database made by the previous release — the hand-written migration
/// runner's `schema_migrations`, models as one JSON document — is adopted
/// by sqlx's migrator, and its models move to rows unchanged.
async fn an_old_database_is_migrated(url: &str, old_schema: &str) {
    let original = model(&[0.5, 1.0]);
    let pool = sqlx::AnyPool::connect(url).await.unwrap();
    sqlx::raw_sql(sqlx::AssertSqlSafe(old_schema.to_string()))
        .execute(&pool)
        .await
        .unwrap();
    sqlx::raw_sql(
        "CREATE TABLE schema_migrations (version BIGINT PRIMARY KEY, name TEXT NOT NULL,
                                         applied_at_ms BIGINT NOT NULL);
         INSERT INTO schema_migrations VALUES (1, 'init', 1);
         INSERT INTO actuators VALUES ('old', 'old one', 20.0, 3.0, 0.17, 16, '{}', 1);",
    )
    .execute(&pool)
    .await
    .unwrap();
    sqlx::query("INSERT INTO models VALUES ('old', 1, $1, 7)")
        .bind(serde_json::to_string(&original).unwrap())
        .execute(&pool)
        .await
        .unwrap();
    pool.close().await;
    let store = Store::open(url).await.unwrap();
    let open = Tenant::open();
    let moved = store.model("old").await.unwrap().unwrap();
    assert_eq!((moved.version, moved.created_at_ms), (1, 7));
    assert_eq!(moved.model, original);
    let a = store.actuator(&open, "old").await.unwrap().unwrap();
    assert_eq!(a.options, SolveOptions::default());
    assert_eq!(
        store
            .insert_model("old", original, &[])
            .await
            .unwrap()
            .version,
        2
    );
    store.close().await;
}

/// The schema of the previous release (0001 as it was, without
/// `IF NOT EXISTS`).
fn previous_schema(dir: &str) -> String {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("migrations")
        .join(dir)
        .join("0001_init.sql");
    std::fs::read_to_string(path)
        .unwrap()
        .replace(" IF NOT EXISTS", "")
}

#[tokio::test]
async fn a_database_of_the_previous_release_is_migrated_on_both_backends() {
    let scratch = Scratch::new("store-old");
    sqlx::any::install_default_drivers();
    let url = format!("{}?mode=rwc", scratch.database_url());
    an_old_database_is_migrated(&url, &previous_schema("sqlite")).await;
    let db = PostgresDatabase::create("old").await;
    an_old_database_is_migrated(&db.url, &previous_schema("postgres")).await;
    db.drop().await;
}

/// Whether an announcement arrives (within a bound far above any latency,
/// so a missing one fails rather than hangs).
async fn announced(events: &mut QueueEvents) -> bool {
    tokio::time::timeout(std::time::Duration::from_secs(30), events.next())
        .await
        .is_ok()
}

/// On PostgreSQL a queued job is announced to every replica (`LISTEN`), so
/// idle workers wake without polling; a job handed back is announced too.
/// SQLite, whose only writer is this process, has no announcements.
#[tokio::test]
async fn queued_jobs_are_announced_to_other_replicas_on_postgres() {
    let db = PostgresDatabase::create("notify").await;
    let (here, there) = (
        Store::open(&db.url).await.unwrap(),
        Store::open(&db.url).await.unwrap(),
    );
    let mut events = here.queue_events().await.expect("LISTEN on PostgreSQL");
    there
        .insert_job(&job("n1", None, "h"), limits(10))
        .await
        .unwrap();
    assert!(announced(&mut events).await, "the insert was not announced");
    let claimed = there.claim("w", 60_000).await.unwrap().unwrap();
    there.release(&claimed.id, "w").await.unwrap();
    assert!(
        announced(&mut events).await,
        "the release was not announced"
    );
    here.close().await;
    there.close().await;
    drop(events);
    db.drop().await;

    let scratch = Scratch::new("notify-sqlite");
    let store = Store::open(&scratch.database_url()).await.unwrap();
    assert!(store.queue_events().await.is_none());
}
