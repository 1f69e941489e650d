//! Versioned migrations, in SQL that SQLite and PostgreSQL both accept (BIGINT, DOUBLE
//! PRECISION, TEXT; no autoincrement). `schema_version` holds one row per applied migration; a
//! store opens a database whose newest migration this build knows or is older (and upgrades
//! it), and refuses a newer one ([`StoreError::SchemaTooNew`]).
//!
//! A migration is never edited once released: a change is a new entry at the end.

use crate::{Store, StoreError, db, now_ns};

/// The migrations, in order; entry `i` is version `i + 1`. Each is a list of statements run in
/// one transaction.
pub const MIGRATIONS: &[&[&str]] = &[
    &[
        "CREATE TABLE IF NOT EXISTS sessions (
        uid TEXT PRIMARY KEY,
        session_id TEXT NOT NULL,
        patient_id TEXT,
        procedure_id TEXT,
        identity TEXT,
        model_version TEXT NOT NULL,
        camera TEXT NOT NULL,
        started_ns BIGINT NOT NULL,
        ended_ns BIGINT,
        status TEXT NOT NULL,
        status_message TEXT,
        recording TEXT,
        replica TEXT NOT NULL,
        keyframes BIGINT NOT NULL
    )",
        "CREATE INDEX IF NOT EXISTS sessions_started ON sessions (started_ns)",
        "CREATE INDEX IF NOT EXISTS sessions_patient ON sessions (patient_id, started_ns)",
        "CREATE INDEX IF NOT EXISTS sessions_procedure ON sessions (procedure_id)",
        "CREATE INDEX IF NOT EXISTS sessions_ended ON sessions (ended_ns)",
        "CREATE TABLE IF NOT EXISTS estimates (
        uid TEXT NOT NULL,
        sequence BIGINT NOT NULL,
        timestamp_ns BIGINT NOT NULL,
        source TEXT NOT NULL,
        px DOUBLE PRECISION NOT NULL,
        py DOUBLE PRECISION NOT NULL,
        pz DOUBLE PRECISION NOT NULL,
        qw DOUBLE PRECISION NOT NULL,
        qx DOUBLE PRECISION NOT NULL,
        qy DOUBLE PRECISION NOT NULL,
        qz DOUBLE PRECISION NOT NULL,
        keyframe BIGINT NOT NULL,
        mx DOUBLE PRECISION,
        my DOUBLE PRECISION,
        mz DOUBLE PRECISION,
        latency_ns BIGINT,
        PRIMARY KEY (uid, sequence)
    )",
        "CREATE TABLE IF NOT EXISTS audit (
        at_ns BIGINT NOT NULL,
        identity TEXT NOT NULL,
        action TEXT NOT NULL,
        target TEXT NOT NULL,
        detail TEXT NOT NULL
    )",
        "CREATE INDEX IF NOT EXISTS audit_at ON audit (at_ns)",
        "CREATE INDEX IF NOT EXISTS audit_target ON audit (target, at_ns)",
    ],
    // Version 2 (issue 19): each estimate's covariance, when its model has one (rows of version 1
    // read as none: NULL), and the replicas' leases (a session whose replica's lease expired is
    // marked `interrupted`).
    &[
        // 9 values, row-major, space-separated: the camera position's covariance (world, m^2).
        "ALTER TABLE estimates ADD COLUMN cov_position TEXT",
        // 36 values, row-major, space-separated: the pose's covariance over [dp (world, m),
        // dtheta (camera frame, right perturbation, rad)]; NULL when only the position's is known.
        "ALTER TABLE estimates ADD COLUMN cov_pose TEXT",
        "CREATE TABLE IF NOT EXISTS replicas (
        replica TEXT PRIMARY KEY,
        heartbeat_ns BIGINT NOT NULL,
        expires_ns BIGINT NOT NULL
    )",
        "CREATE INDEX IF NOT EXISTS sessions_running ON sessions (status, replica)",
    ],
];

/// This build's schema version.
pub fn current_version() -> i64 {
    MIGRATIONS.len() as i64
}

/// Creates the version table if missing and applies every migration the database lacks; a
/// failure (another opener migrating at the same time, a lock) is retried twice.
pub(crate) async fn migrate(store: &Store) -> Result<(), StoreError> {
    let mut attempt = 0;
    loop {
        match migrate_once(store).await {
            Ok(()) => return Ok(()),
            Err(e @ StoreError::SchemaTooNew { .. }) => return Err(e),
            Err(e) if attempt >= 2 => return Err(e),
            Err(e) => {
                tracing::info!(error = %e, "session store migration raced or was locked; retrying");
                attempt += 1;
                tokio::time::sleep(std::time::Duration::from_millis(200)).await;
            }
        }
    }
}

async fn migrate_once(store: &Store) -> Result<(), StoreError> {
    let pool = store.pool();
    sqlx::query("CREATE TABLE IF NOT EXISTS schema_version (version BIGINT PRIMARY KEY, applied_ns BIGINT NOT NULL)")
        .execute(pool)
        .await
        .map_err(db("creating the schema version table"))?;
    let found: Option<i64> = sqlx::query_scalar("SELECT MAX(version) FROM schema_version")
        .fetch_one(pool)
        .await
        .map_err(db("reading the schema version"))?;
    let found = found.unwrap_or(0);
    if found > current_version() {
        return Err(StoreError::SchemaTooNew { found, known: current_version() });
    }
    for (i, statements) in MIGRATIONS.iter().enumerate().skip(usize::try_from(found).unwrap_or(0)) {
        let version = i as i64 + 1;
        let mut tx = pool.begin().await.map_err(db("migrating the schema"))?;
        for statement in *statements {
            sqlx::query(*statement).execute(&mut *tx).await.map_err(db("migrating the schema"))?;
        }
        sqlx::query(
            "INSERT INTO schema_version (version, applied_ns) VALUES ($1, $2) ON CONFLICT (version) DO NOTHING",
        )
        .bind(version)
        .bind(now_ns())
        .execute(&mut *tx)
        .await
        .map_err(db("recording a migration"))?;
        tx.commit().await.map_err(db("migrating the schema"))?;
        tracing::info!(version, "session store schema migrated");
    }
    Ok(())
}
