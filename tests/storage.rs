//! The `Store` contract, run against both backends: a real SQLite file and
//! a real PostgreSQL database (the machine's server; a fresh database per
//! test, dropped afterwards). `EAPSHAPE_TEST_POSTGRES` names the server's
//! admin URL (default `postgres://postgres@127.0.0.1:5432/test`).

mod support;

use std::sync::Arc;

use eapshape::storage::postgres::PostgresStore;
use eapshape::storage::sqlite::SqliteStore;
use eapshape::storage::{ActuatorRecord, Inserted, JobStatus, NewJob, Store};
use support::{PostgresDatabase, Scratch};

fn job(id: &str, key: Option<&str>, hash: &str) -> NewJob {
    NewJob {
        id: id.to_string(),
        kind: "track".into(),
        actuator_id: None,
        spec: format!("{{\"spec\": \"{id}\"}}"),
        idempotency_key: key.map(str::to_string),
        request_hash: hash.to_string(),
        frames_total: 81,
    }
}

fn actuator(id: &str) -> ActuatorRecord {
    ActuatorRecord {
        id: id.to_string(),
        name: format!("actuator {id}"),
        length_mm: 20.0,
        width_mm: 3.0,
        thickness_mm: 0.17,
        links: 16,
        options: "{}".into(),
        created_at_ms: 1,
    }
}

async fn contract(store: Arc<dyn Store>) {
    store.ping().await.unwrap();

    // Actuators, paged by id.
    for id in ["a1", "a2", "a3"] {
        store.insert_actuator(&actuator(id)).await.unwrap();
    }
    assert_eq!(store.actuator("a2").await.unwrap().unwrap(), actuator("a2"));
    assert!(store.actuator("nope").await.unwrap().is_none());
    let page = store.actuators(None, 2).await.unwrap();
    assert_eq!(
        page.iter().map(|a| a.id.as_str()).collect::<Vec<_>>(),
        ["a1", "a2"]
    );
    let rest = store.actuators(Some("a2"), 2).await.unwrap();
    assert_eq!(
        rest.iter().map(|a| a.id.as_str()).collect::<Vec<_>>(),
        ["a3"]
    );

    // Jobs: idempotency and the queue limit.
    let Inserted::New(j1) = store
        .insert_job(&job("j1", Some("key"), "h1"), 3)
        .await
        .unwrap()
    else {
        panic!("j1 not inserted");
    };
    assert_eq!(
        (j1.status, j1.frames_total, j1.frames_done),
        (JobStatus::Queued, 81, 0)
    );
    match store
        .insert_job(&job("j1-retry", Some("key"), "h1"), 3)
        .await
        .unwrap()
    {
        Inserted::Existing(j, hash) => assert_eq!((j.id.as_str(), hash.as_str()), ("j1", "h1")),
        other => panic!("retry inserted again: {other:?}"),
    }
    assert!(matches!(
        store.insert_job(&job("j2", None, "h2"), 3).await.unwrap(),
        Inserted::New(_)
    ));
    assert!(matches!(
        store.insert_job(&job("j3", None, "h3"), 3).await.unwrap(),
        Inserted::New(_)
    ));
    assert_eq!(
        store.insert_job(&job("j4", None, "h4"), 3).await.unwrap(),
        Inserted::QueueFull
    );
    let queued = store.jobs(Some(JobStatus::Queued), None, 10).await.unwrap();
    assert_eq!(
        queued.iter().map(|j| j.id.as_str()).collect::<Vec<_>>(),
        ["j1", "j2", "j3"]
    );

    // Claims: oldest first, never the same job twice.
    let c1 = store.claim("w1", 60_000).await.unwrap().unwrap();
    let c2 = store.claim("w2", 60_000).await.unwrap().unwrap();
    assert_eq!((c1.id.as_str(), c2.id.as_str()), ("j1", "j2"));
    assert_eq!(c1.spec, "{\"spec\": \"j1\"}");
    assert_eq!(c1.attempts, 1);
    assert!(store.heartbeat("j1", "w1", 40, 60_000).await.unwrap());
    assert_eq!(store.job("j1").await.unwrap().unwrap().frames_done, 40);
    // Only the holder renews or completes.
    assert!(!store.heartbeat("j1", "w2", 41, 60_000).await.unwrap());
    assert!(!store.complete("j1", "w2", 81, b"x").await.unwrap());
    assert!(store
        .complete("j1", "w1", 81, b"result bytes")
        .await
        .unwrap());
    assert_eq!(store.result("j1").await.unwrap().unwrap(), b"result bytes");
    assert!(
        !store.complete("j1", "w1", 81, b"again").await.unwrap(),
        "completed twice"
    );
    let done = store.job("j1").await.unwrap().unwrap();
    assert_eq!((done.status, done.frames_done), (JobStatus::Succeeded, 81));

    // Cancelling a running job makes its worker's next renewal fail.
    let cancelled = store.cancel("j2").await.unwrap().unwrap();
    assert_eq!(cancelled.status, JobStatus::Cancelled);
    assert!(!store.heartbeat("j2", "w2", 10, 60_000).await.unwrap());
    assert!(!store.complete("j2", "w2", 81, b"late").await.unwrap());
    assert!(store.result("j2").await.unwrap().is_none());
    assert!(store.cancel("nope").await.unwrap().is_none());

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
        store.job("j3").await.unwrap().unwrap().status,
        JobStatus::Queued
    );
    let c5 = store.claim("w5", 60_000).await.unwrap().unwrap();
    assert!(store
        .fail(&c5.id, "w5", "stored job is unreadable")
        .await
        .unwrap());
    let failed = store.job("j3").await.unwrap().unwrap();
    assert_eq!(
        (failed.status, failed.error.as_deref()),
        (JobStatus::Failed, Some("stored job is unreadable"))
    );

    let counts = store.job_counts().await.unwrap();
    assert_eq!(counts.get(&JobStatus::Succeeded), Some(&1));
    assert_eq!(counts.get(&JobStatus::Cancelled), Some(&1));
    assert_eq!(counts.get(&JobStatus::Failed), Some(&1));
    assert_eq!(counts.get(&JobStatus::Queued), None);

    // Models: versions, the latest current, history kept.
    assert!(store.model("a1").await.unwrap().is_none());
    assert_eq!(store.insert_model("a1", "{\"v\": 1}").await.unwrap(), 1);
    assert_eq!(store.insert_model("a1", "{\"v\": 2}").await.unwrap(), 2);
    assert_eq!(store.insert_model("a2", "{\"v\": 1}").await.unwrap(), 1);
    let current = store.model("a1").await.unwrap().unwrap();
    assert_eq!((current.version, current.model.as_str()), (2, "{\"v\": 2}"));
    let history = store.model_history("a1").await.unwrap();
    assert_eq!(
        history.iter().map(|m| m.version).collect::<Vec<_>>(),
        [1, 2]
    );
}

/// Many workers claiming at once take every job exactly once.
async fn concurrent_claims(store: Arc<dyn Store>) {
    for k in 0..40 {
        store
            .insert_job(&job(&format!("c{k:02}"), None, "h"), 1000)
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
    let store = Arc::new(SqliteStore::open(&scratch.database_url()).await.unwrap());
    contract(store).await;
    let scratch = Scratch::new("store-sqlite-claims");
    concurrent_claims(Arc::new(
        SqliteStore::open(&scratch.database_url()).await.unwrap(),
    ))
    .await;
}

#[tokio::test]
async fn postgres_keeps_the_store_contract() {
    let db = PostgresDatabase::create("contract").await;
    let store = Arc::new(PostgresStore::open(&db.url).await.unwrap());
    contract(store).await;
    let claims = PostgresDatabase::create("claims").await;
    concurrent_claims(Arc::new(PostgresStore::open(&claims.url).await.unwrap())).await;
    db.drop().await;
    claims.drop().await;
}

#[tokio::test]
async fn migrations_are_applied_once() {
    let scratch = Scratch::new("store-migrate");
    SqliteStore::open(&scratch.database_url()).await.unwrap();
    let store = SqliteStore::open(&scratch.database_url()).await.unwrap();
    store.insert_actuator(&actuator("x")).await.unwrap();
    let db = PostgresDatabase::create("migrate").await;
    // Replicas starting together: the advisory lock lets one migrate.
    let (a, b) = tokio::join!(PostgresStore::open(&db.url), PostgresStore::open(&db.url));
    a.unwrap().insert_actuator(&actuator("x")).await.unwrap();
    assert!(b.unwrap().actuator("x").await.unwrap().is_some());
    db.drop().await;
}
