//! The store on SQLite always and on PostgreSQL when the Debian server is installed (the
//! PostgreSQL part says SKIPPED otherwise): schema, queries, audit, and the journal riding out
//! a locked or stopped database.
#![allow(clippy::unwrap_used)]

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use capsule_store::{
    AuditEntry, Covariance, Estimate, Filter, Journal, JournalConfig, SessionInfo, Source, Status, Store, StoreError,
};
use sqlx::Connection;

fn session(uid: &str, patient: Option<&str>, started_ns: i64, status: Status) -> SessionInfo {
    SessionInfo {
        uid: uid.into(),
        session_id: format!("sid-{uid}"),
        patient_id: patient.map(str::to_string),
        procedure_id: patient.map(|p| format!("proc-{p}")),
        identity: Some("ward-3".into()),
        model_version: "ekf-vo".into(),
        camera: "320x240 fx=200 fy=200".into(),
        started_ns,
        ended_ns: None,
        status,
        status_message: None,
        recording: None,
        replica: "test".into(),
        keyframes: 0,
    }
}

fn estimate(sequence: i64) -> Estimate {
    let t = sequence as f64 * 0.01;
    Estimate {
        sequence,
        timestamp_ns: 1_000_000_000 + sequence * 33_333_333,
        source: if sequence == 0 { Source::Initial } else { Source::Fused },
        position: [t, -t, 0.5 * t],
        orientation: [1.0, 0.0, 0.0, 0.0],
        keyframe: sequence % 2 == 0,
        magnetic_position: (sequence % 3 != 0).then_some([t, t, t]),
        latency_ns: Some(5_000_000 + sequence),
        // None, position only, and a whole pose covariance in turn (values that do not print
        // short, to check they come back exactly).
        covariance: match sequence % 3 {
            0 => None,
            1 => Some(Covariance { position: std::array::from_fn(|i| (i as f64 + 1.0) / 3e7), pose: None }),
            _ => {
                let pose: Vec<f64> = (0..36).map(|i| ((i % 7) as f64 + 0.1) / 7e5).collect();
                Some(Covariance { position: std::array::from_fn(|i| pose[(i / 3) * 6 + i % 3]), pose: Some(pose) })
            }
        },
    }
}

async fn exercise(store: &Store) {
    let a = session("a", Some("P-1"), 100, Status::Running);
    let b = session("b", Some("P-2"), 200, Status::Running);
    let c = session("c", None, 300, Status::Running);
    for s in [&a, &b, &c] {
        store.insert_session(s).await.unwrap();
    }
    // A retried insert changes nothing.
    store.insert_session(&a).await.unwrap();

    let (journal, task) = Journal::start(store.clone(), JournalConfig::default());
    let uid: Arc<str> = "a".into();
    for i in 0..40 {
        journal.estimate(&uid, estimate(i));
    }
    journal.ended(&uid, 999, Status::Completed, None);
    journal.ended(&"b".into(), 1000, Status::Failed, Some("preprocess went away".into()));
    assert!(journal.flush().await);
    assert_eq!(journal.stats().written.load(Ordering::Relaxed), 42);
    assert_eq!(journal.stats().pending.load(Ordering::Relaxed), 0);

    let all = store.list(&Filter::default()).await.unwrap();
    assert_eq!(all.iter().map(|s| s.uid.as_str()).collect::<Vec<_>>(), ["c", "b", "a"], "newest first");
    let got = store.get("a").await.unwrap().unwrap();
    assert_eq!((got.status, got.ended_ns, got.keyframes), (Status::Completed, Some(999), 20));
    assert_eq!(got.patient_id.as_deref(), Some("P-1"));
    let failed = store.get("b").await.unwrap().unwrap();
    assert_eq!(failed.status_message.as_deref(), Some("preprocess went away"));
    assert!(store.get("nope").await.unwrap().is_none());

    let by = |f: Filter| async move { store.list(&f).await.unwrap().into_iter().map(|s| s.uid).collect::<Vec<_>>() };
    assert_eq!(by(Filter { patient_id: Some("P-2".into()), ..Filter::default() }).await, ["b"]);
    assert_eq!(by(Filter { procedure_id: Some("proc-P-1".into()), ..Filter::default() }).await, ["a"]);
    assert_eq!(by(Filter { status: Some(Status::Running), ..Filter::default() }).await, ["c"]);
    assert_eq!(
        by(Filter { started_from_ns: Some(150), started_before_ns: Some(300), ..Filter::default() }).await,
        ["b"]
    );
    assert_eq!(by(Filter { model_version: Some("other".into()), ..Filter::default() }).await, Vec::<String>::new());
    assert_eq!(by(Filter { limit: 1, offset: 1, ..Filter::default() }).await, ["b"]);

    let trajectory = store.trajectory("a").await.unwrap();
    assert_eq!(trajectory.len(), 40);
    assert_eq!(trajectory, (0..40).map(estimate).collect::<Vec<_>>(), "estimates come back exactly");
    // In pages after a sequence, as a follower of another replica's session reads it.
    assert_eq!(store.trajectory_after("a", None, 7).await.unwrap(), trajectory[..7]);
    assert_eq!(store.trajectory_after("a", Some(6), 7).await.unwrap(), trajectory[7..14]);
    assert_eq!(store.trajectory_after("a", Some(35), 100).await.unwrap(), trajectory[36..]);
    assert!(store.trajectory_after("a", Some(39), 100).await.unwrap().is_empty());
    assert!(store.trajectory_after("nope", None, 100).await.unwrap().is_empty());

    for (at, who, target) in [(10, "alice", "a"), (20, "bob", "a"), (30, "alice", "b")] {
        store
            .audit(&AuditEntry {
                at_ns: at,
                identity: who.into(),
                action: "get".into(),
                target: target.into(),
                detail: String::new(),
            })
            .await
            .unwrap();
    }
    let log = store.audit_log(0, Some("alice"), None, 0).await.unwrap();
    assert_eq!(log.iter().map(|e| e.at_ns).collect::<Vec<_>>(), [10, 30]);
    let log = store.audit_log(15, None, Some("a"), 0).await.unwrap();
    assert_eq!(log.iter().map(|e| e.identity.as_str()).collect::<Vec<_>>(), ["bob"]);

    assert_eq!(store.ended_before(1000, 10).await.unwrap().iter().map(|s| s.uid.as_str()).collect::<Vec<_>>(), ["a"]);
    assert!(store.delete("a").await.unwrap());
    assert!(!store.delete("a").await.unwrap());
    assert!(store.trajectory("a").await.unwrap().is_empty());
    drop(journal);
    task.await.unwrap();
}

#[tokio::test]
async fn sessions_estimates_and_audit_round_trip_on_sqlite() {
    let dir = tempdir("roundtrip");
    let url = Store::default_url(&dir.join("nested"));
    let store = Store::open(&url).await.unwrap();
    exercise(&store).await;
    store.close().await;
    // Reopening finds the schema current and the data kept.
    let again = Store::open(&url).await.unwrap();
    assert_eq!(again.list(&Filter::default()).await.unwrap().len(), 2);
}

#[tokio::test]
async fn sessions_estimates_and_audit_round_trip_on_postgres() {
    let Some(pg) = capsule_store::pgtest::Postgres::start("roundtrip") else { return };
    let store = Store::open(&pg.url).await.unwrap();
    assert_eq!(store.backend(), capsule_store::Backend::Postgres);
    exercise(&store).await;
    store.close().await;
    let again = Store::open(&pg.url).await.unwrap();
    assert_eq!(again.list(&Filter::default()).await.unwrap().len(), 2);
}

#[tokio::test]
async fn a_database_newer_than_the_build_is_refused_and_a_bad_url_is_named() {
    let dir = tempdir("newer");
    let url = Store::default_url(&dir);
    let store = Store::open(&url).await.unwrap();
    sqlx::query("INSERT INTO schema_version (version, applied_ns) VALUES (99, 0)")
        .execute(&mut sqlx::AnyConnection::connect(&url).await.unwrap())
        .await
        .unwrap();
    store.close().await;
    match Store::open(&url).await {
        Err(StoreError::SchemaTooNew { found: 99, .. }) => {}
        other => panic!("expected SchemaTooNew, got {other:?}"),
    }
    let e = Store::open("mysql://x").await.unwrap_err().to_string();
    assert!(e.contains("expected sqlite://PATH or postgres://"), "{e}");
}

/// A writer holding SQLite's write lock stands for a database that stalls: the journal takes
/// every write at once (the session never waits), retries, and the store is complete once the
/// lock goes.
#[tokio::test]
async fn the_journal_rides_out_a_locked_database_and_catches_up() {
    let dir = tempdir("locked");
    let url = Store::default_url(&dir);
    let store = Store::open(&url).await.unwrap();
    store.insert_session(&session("s", Some("P"), 1, Status::Running)).await.unwrap();
    let mut locker = sqlx::AnyConnection::connect(&url).await.unwrap();
    sqlx::query("BEGIN EXCLUSIVE").execute(&mut locker).await.unwrap();

    let (journal, _task) = Journal::start(store.clone(), JournalConfig::default());
    let uid: Arc<str> = "s".into();
    for i in 0..500 {
        journal.estimate(&uid, estimate(i));
    }
    journal.ended(&uid, 2, Status::Completed, None);
    // Wait until the journal has failed at least twice against the lock.
    for _ in 0..100 {
        if journal.stats().failures.load(Ordering::Relaxed) >= 2 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(journal.stats().failures.load(Ordering::Relaxed) >= 2, "the locked database refused the writes");
    assert_eq!(journal.stats().written.load(Ordering::Relaxed), 0);
    assert_eq!(journal.stats().pending.load(Ordering::Relaxed), 501, "every write is held");

    sqlx::query("ROLLBACK").execute(&mut locker).await.unwrap();
    assert!(tokio::time::timeout(Duration::from_secs(30), journal.flush()).await.unwrap());
    assert_eq!(store.trajectory("s").await.unwrap().len(), 500, "nothing lost");
    assert_eq!(store.get("s").await.unwrap().unwrap().status, Status::Completed);
    assert_eq!(journal.stats().dropped.load(Ordering::Relaxed), 0);
}

#[tokio::test]
async fn a_full_spool_drops_estimates_but_keeps_starts_and_ends() {
    let dir = tempdir("spool");
    let url = Store::default_url(&dir);
    let store = Store::open(&url).await.unwrap();
    let mut locker = sqlx::AnyConnection::connect(&url).await.unwrap();
    sqlx::query("BEGIN EXCLUSIVE").execute(&mut locker).await.unwrap();
    let (journal, _task) = Journal::start(store.clone(), JournalConfig { queue: 16, spool: 40, batch: 8 });
    let uid: Arc<str> = "s".into();
    journal.started(session("s", None, 1, Status::Running));
    for i in 0..200 {
        journal.estimate(&uid, estimate(i));
        tokio::task::yield_now().await;
    }
    journal.ended(&uid, 2, Status::Cancelled, None);
    tokio::time::sleep(Duration::from_millis(200)).await;
    let dropped = journal.stats().dropped.load(Ordering::Relaxed);
    assert!(dropped >= 200 - 40, "dropped {dropped}");
    sqlx::query("ROLLBACK").execute(&mut locker).await.unwrap();
    assert!(tokio::time::timeout(Duration::from_secs(30), journal.flush()).await.unwrap());
    let kept = store.trajectory("s").await.unwrap().len() as u64;
    assert_eq!(kept + dropped, 200, "every estimate is either stored or counted as dropped");
    assert_eq!(store.get("s").await.unwrap().unwrap().status, Status::Cancelled);
}

/// PostgreSQL stopped with writes in flight and started again: the store is complete.
#[tokio::test]
async fn the_journal_catches_up_after_postgres_comes_back() {
    let Some(pg) = capsule_store::pgtest::Postgres::start("restart") else { return };
    let store = Store::open(&pg.url).await.unwrap();
    let (journal, _task) = Journal::start(store.clone(), JournalConfig::default());
    let uid: Arc<str> = "s".into();
    journal.started(session("s", Some("P"), 1, Status::Running));
    for i in 0..100 {
        journal.estimate(&uid, estimate(i));
    }
    assert!(journal.flush().await);
    pg.stop();
    for i in 100..300 {
        journal.estimate(&uid, estimate(i));
    }
    journal.ended(&uid, 2, Status::Completed, None);
    for _ in 0..100 {
        if journal.stats().failures.load(Ordering::Relaxed) >= 1 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(journal.stats().failures.load(Ordering::Relaxed) >= 1, "the stopped server refused the writes");
    assert!(pg.restart(), "PostgreSQL restarted");
    assert!(tokio::time::timeout(Duration::from_secs(60), journal.flush()).await.unwrap());
    assert_eq!(store.trajectory("s").await.unwrap().len(), 300, "nothing lost");
    assert_eq!(store.get("s").await.unwrap().unwrap().keyframes, 150);
}

fn tempdir(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("capsule-store-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Several replicas (or test clusters) opening one new database at the same moment all get
/// a migrated store.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_opens_of_a_new_database_all_succeed() {
    let dir = tempdir("concurrent");
    let url = Store::default_url(&dir);
    let opens = (0..6).map(|_| {
        let url = url.clone();
        tokio::spawn(async move { Store::open(&url).await })
    });
    for o in opens.collect::<Vec<_>>() {
        let store = o.await.unwrap().unwrap();
        assert!(store.list(&Filter::default()).await.unwrap().is_empty());
    }
}

/// A database of schema version 1 (before covariances and leases), with a session and an
/// estimate in it, is migrated on open: the old estimate reads as "no covariance", new ones
/// keep theirs.
async fn migrates_a_version_1_database(url: &str) {
    let mut conn = sqlx::AnyConnection::connect(url).await.unwrap();
    sqlx::query("CREATE TABLE schema_version (version BIGINT PRIMARY KEY, applied_ns BIGINT NOT NULL)")
        .execute(&mut conn)
        .await
        .unwrap();
    for statement in capsule_store::schema::MIGRATIONS[0] {
        sqlx::query(*statement).execute(&mut conn).await.unwrap();
    }
    sqlx::query("INSERT INTO schema_version (version, applied_ns) VALUES (1, 0)").execute(&mut conn).await.unwrap();
    sqlx::query(
        "INSERT INTO sessions (uid, session_id, model_version, camera, started_ns, status, replica, keyframes) \
         VALUES ('old', 'sid-old', 'ekf-vo', '320x240', 5, 'completed', 'r0', 1)",
    )
    .execute(&mut conn)
    .await
    .unwrap();
    sqlx::query(
        "INSERT INTO estimates (uid, sequence, timestamp_ns, source, px, py, pz, qw, qx, qy, qz, keyframe) \
         VALUES ('old', 0, 7, 'fused', 0.5, 0.25, 0.125, 1, 0, 0, 0, 1)",
    )
    .execute(&mut conn)
    .await
    .unwrap();
    conn.close().await.unwrap();

    let store = Store::open(url).await.unwrap();
    let version: i64 = sqlx::query_scalar("SELECT MAX(version) FROM schema_version")
        .fetch_one(&mut sqlx::AnyConnection::connect(url).await.unwrap())
        .await
        .unwrap();
    assert_eq!(version, capsule_store::schema::current_version());
    assert!(version >= 2);
    let old = store.trajectory("old").await.unwrap();
    assert_eq!(old.len(), 1);
    assert_eq!((old[0].position, old[0].covariance.clone()), ([0.5, 0.25, 0.125], None), "no covariance");
    assert_eq!(store.get("old").await.unwrap().unwrap().status, Status::Completed);
    // New writes into the migrated database keep their covariance.
    store.insert_session(&session("new", None, 10, Status::Running)).await.unwrap();
    let (journal, _task) = Journal::start(store.clone(), JournalConfig::default());
    let uid: Arc<str> = "new".into();
    for i in 0..3 {
        journal.estimate(&uid, estimate(i));
    }
    assert!(journal.flush().await);
    let new = store.trajectory("new").await.unwrap();
    assert_eq!(new, (0..3).map(estimate).collect::<Vec<_>>());
    assert!(new[1].covariance.is_some() && new[2].covariance.as_ref().unwrap().pose.is_some());
    store.close().await;
}

#[tokio::test]
async fn a_version_1_sqlite_database_is_migrated_and_its_estimates_have_no_covariance() {
    let dir = tempdir("migrate-v1");
    migrates_a_version_1_database(&format!("{}?mode=rwc", Store::default_url(&dir))).await;
}

#[tokio::test]
async fn a_version_1_postgres_database_is_migrated_and_its_estimates_have_no_covariance() {
    let Some(pg) = capsule_store::pgtest::Postgres::start("migrate-v1") else { return };
    migrates_a_version_1_database(&pg.url).await;
}

/// Two replicas share one database (two store handles). Replica A stops renewing its lease
/// (it died); B, sweeping, marks A's running sessions `interrupted` once A's lease has
/// expired, and only those. Times are explicit, so nothing here depends on the clock.
async fn interrupts_the_sessions_of_a_dead_replica(a: &Store, b: &Store) {
    const S: i64 = 1_000_000_000;
    let lease = Duration::from_secs(30);
    let of = |uid: &str, replica: &str, status: Status| SessionInfo {
        replica: replica.into(),
        ..session(uid, Some("P-9"), 100, status)
    };
    a.heartbeat("replica-a", 1_000 * S, lease).await.unwrap();
    b.heartbeat("replica-b", 1_000 * S, lease).await.unwrap();
    for s in [
        of("a-running", "replica-a", Status::Running),
        of("a-done", "replica-a", Status::Completed),
        of("b-running", "replica-b", Status::Running),
        of("legacy", "replica-without-lease", Status::Running),
    ] {
        a.insert_session(&s).await.unwrap();
    }
    // Within A's lease nothing changes.
    assert_eq!(b.interrupt_expired(1_029 * S).await.unwrap(), 0);
    // B keeps renewing; A does not. Past A's lease:
    b.heartbeat("replica-b", 1_020 * S, lease).await.unwrap();
    assert_eq!(b.interrupt_expired(1_031 * S).await.unwrap(), 1);
    let s = b.get("a-running").await.unwrap().unwrap();
    assert_eq!((s.status, s.ended_ns), (Status::Interrupted, Some(1_031 * S)));
    let message = s.status_message.unwrap();
    assert!(message.contains("replica-a") && message.contains("lease"), "{message}");
    assert_eq!(b.get("a-done").await.unwrap().unwrap().status, Status::Completed);
    assert_eq!(b.get("b-running").await.unwrap().unwrap().status, Status::Running);
    assert_eq!(b.get("legacy").await.unwrap().unwrap().status, Status::Running, "no lease, never interrupted");
    let listed = b.list(&Filter { status: Some(Status::Interrupted), ..Filter::default() }).await.unwrap();
    assert_eq!(listed.iter().map(|s| s.uid.as_str()).collect::<Vec<_>>(), ["a-running"]);
    // A second sweep finds nothing more (the expired lease is gone).
    assert_eq!(b.interrupt_expired(1_032 * S).await.unwrap(), 0);
    // A replica that was only cut off comes back: its end of the session replaces the status.
    let (journal, _task) = Journal::start(a.clone(), JournalConfig::default());
    journal.ended(&"a-running".into(), 1_040 * S, Status::Completed, None);
    assert!(journal.flush().await);
    assert_eq!(b.get("a-running").await.unwrap().unwrap().status, Status::Completed);
    // A clean stop releases the lease: its later sweep by others has nothing to mark.
    b.release("replica-b").await.unwrap();
    assert_eq!(a.interrupt_expired(2_000 * S).await.unwrap(), 0);
    assert_eq!(a.get("b-running").await.unwrap().unwrap().status, Status::Running);
}

#[tokio::test]
async fn a_dead_replicas_running_sessions_are_interrupted_when_its_lease_expires_on_sqlite() {
    let dir = tempdir("lease");
    let url = Store::default_url(&dir);
    let (a, b) = (Store::open(&url).await.unwrap(), Store::open(&url).await.unwrap());
    interrupts_the_sessions_of_a_dead_replica(&a, &b).await;
}

#[tokio::test]
async fn a_dead_replicas_running_sessions_are_interrupted_when_its_lease_expires_on_postgres() {
    let Some(pg) = capsule_store::pgtest::Postgres::start("lease") else { return };
    let (a, b) = (Store::open(&pg.url).await.unwrap(), Store::open(&pg.url).await.unwrap());
    interrupts_the_sessions_of_a_dead_replica(&a, &b).await;
}
