//! SQLite access: opening and migrating the database, and one module per table group.
//!
//! The database is one file (WAL mode, foreign keys on, a busy timeout) owned by [`Store`],
//! which serialises access to a single connection. Async callers use [`Store::call`], which
//! runs the closure on tokio's blocking pool so a query never stalls the runtime; reads that
//! need no write use [`Store::read`], on a small pool of read-only connections of their own.
//!
//! Schema versions: migration `N` (`migrations/000N_*.sql`) sets `PRAGMA user_version = N`;
//! `PRAGMA application_id` marks the file as tubedock's, so a stranger's SQLite file is refused
//! instead of being migrated.

pub mod audit;
pub mod audit_queue;
pub mod calibrations;
pub mod jobs;
pub mod models;
pub mod tokens;

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use rusqlite::{Connection, OpenFlags};

/// `PRAGMA application_id` of a tubedock database ("TBDK").
pub const APPLICATION_ID: i32 = 0x5442_444B;

/// The migrations, in order. Index `i` holds migration `i + 1`.
const MIGRATIONS: &[(&str, &str)] = &[
    (
        "0001_initial",
        include_str!("../../migrations/0001_initial.sql"),
    ),
    (
        "0002_recordings",
        include_str!("../../migrations/0002_recordings.sql"),
    ),
    // 0003 is the audit chain (another branch); this slot is filled when it lands.
    (
        "0004_idempotency_scope",
        include_str!("../../migrations/0004_idempotency_scope.sql"),
    ),
];

/// Why the database could not be opened or used.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("cannot open database {path}: {source}")]
    Open {
        path: PathBuf,
        source: rusqlite::Error,
    },
    #[error("database {path} is not writable: {reason}")]
    NotWritable { path: PathBuf, reason: String },
    #[error("{path} is not a tubedock database ({reason})")]
    NotTubedock { path: PathBuf, reason: String },
    #[error(
        "database {path} has schema version {found}, newer than this tubedock knows ({known}); use a newer tubedock"
    )]
    TooNew {
        path: PathBuf,
        found: i64,
        known: i64,
    },
    #[error("migration {name} failed: {source}")]
    Migration {
        name: &'static str,
        source: rusqlite::Error,
    },
    #[error("database query failed: {0}")]
    Sql(#[from] rusqlite::Error),
    #[error("database worker failed: {0}")]
    Worker(String),
}

/// The schema version this build knows.
pub fn known_schema_version() -> i64 {
    MIGRATIONS.len() as i64
}

/// A handle on the tubedock database. Cheap to clone.
#[derive(Clone)]
pub struct Store {
    conn: Arc<Mutex<Option<Connection>>>,
    path: PathBuf,
    /// Read-only connections for [`Store::read`], so reads never queue behind writes.
    readers: Arc<ReadPool>,
}

/// Most read-only connections a store opens.
pub const READERS: usize = 4;

struct ReadPool {
    /// One permit per connection: a read waits here, parked, not on a blocking thread.
    permits: tokio::sync::Semaphore,
    idle: Mutex<Vec<Connection>>,
    open: std::sync::atomic::AtomicUsize,
    freed: std::sync::Condvar,
    closed: std::sync::atomic::AtomicBool,
}

impl std::fmt::Debug for Store {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Store").field("path", &self.path).finish()
    }
}

impl Store {
    /// Opens (creating if missing) and migrates the database at `path`.
    ///
    /// Refuses a file that is not SQLite, a SQLite file that belongs to something else, a
    /// schema newer than this build, and a path that cannot be written.
    pub fn open(path: &Path) -> Result<Store, StoreError> {
        let existed = path.exists();
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty())
            && !parent.is_dir()
        {
            return Err(StoreError::NotWritable {
                path: path.to_path_buf(),
                reason: format!("folder {} does not exist", parent.display()),
            });
        }
        let flags = OpenFlags::SQLITE_OPEN_READ_WRITE
            | OpenFlags::SQLITE_OPEN_CREATE
            | OpenFlags::SQLITE_OPEN_NO_MUTEX;
        let conn = Connection::open_with_flags(path, flags)
            .map_err(|source| classify_open_error(path, source))?;
        if conn.is_readonly(rusqlite::MAIN_DB).unwrap_or(false) {
            return Err(StoreError::NotWritable {
                path: path.to_path_buf(),
                reason: "opened read-only (check the file's permissions)".into(),
            });
        }
        conn.busy_timeout(Duration::from_secs(5))
            .map_err(|source| classify_open_error(path, source))?;
        // Reading the header is the first access that tells a non-database file apart.
        let app_id: i32 = conn
            .query_row("PRAGMA application_id", [], |r| r.get(0))
            .map_err(|source| classify_open_error(path, source))?;
        let version: i64 = conn.query_row("PRAGMA user_version", [], |r| r.get(0))?;
        let table_count: i64 =
            conn.query_row("SELECT count(*) FROM sqlite_master", [], |r| r.get(0))?;
        if app_id != APPLICATION_ID && (app_id != 0 || version != 0 || table_count != 0) {
            return Err(StoreError::NotTubedock {
                path: path.to_path_buf(),
                reason: if app_id != 0 {
                    format!("application id {app_id:#x}")
                } else {
                    format!("it already holds {table_count} tables of another program")
                },
            });
        }
        if version > known_schema_version() {
            return Err(StoreError::TooNew {
                path: path.to_path_buf(),
                found: version,
                known: known_schema_version(),
            });
        }
        let wal: String = conn
            .query_row("PRAGMA journal_mode = WAL", [], |r| r.get(0))
            .map_err(|e| not_writable_or(path, e))?;
        if !wal.eq_ignore_ascii_case("wal") {
            tracing::warn!(path = %path.display(), mode = %wal, "database did not switch to WAL mode");
        }
        conn.execute_batch("PRAGMA foreign_keys = ON; PRAGMA synchronous = NORMAL;")?;
        migrate(&conn, path)?;
        if !existed {
            tracing::info!(path = %path.display(), "created database");
        }
        Ok(Store {
            conn: Arc::new(Mutex::new(Some(conn))),
            path: path.to_path_buf(),
            readers: Arc::new(ReadPool {
                permits: tokio::sync::Semaphore::new(READERS),
                idle: Mutex::new(Vec::new()),
                open: Default::default(),
                freed: Default::default(),
                closed: Default::default(),
            }),
        })
    }

    /// The database file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Runs `f` with the connection on the current thread. For sync callers (CLI, tests,
    /// blocking tasks).
    pub fn with_conn<T>(
        &self,
        f: impl FnOnce(&Connection) -> Result<T, StoreError>,
    ) -> Result<T, StoreError> {
        let guard = self
            .conn
            .lock()
            .map_err(|_| StoreError::Worker("database lock poisoned".into()))?;
        match guard.as_ref() {
            Some(conn) => f(conn),
            None => Err(StoreError::Worker("database is closed".into())),
        }
    }

    /// Runs `f` with the connection on tokio's blocking pool.
    pub async fn call<T: Send + 'static>(
        &self,
        f: impl FnOnce(&Connection) -> Result<T, StoreError> + Send + 'static,
    ) -> Result<T, StoreError> {
        let store = self.clone();
        tokio::task::spawn_blocking(move || store.with_conn(f))
            .await
            .map_err(|e| StoreError::Worker(e.to_string()))?
    }

    /// Runs a read-only `f` on the blocking pool with one of up to [`READERS`] read-only
    /// connections of its own (WAL mode: readers see the last commit and never wait for the
    /// writer). For the API's reads, so that a page of jobs never queues behind a write.
    pub async fn read<T: Send + 'static>(
        &self,
        f: impl FnOnce(&Connection) -> Result<T, StoreError> + Send + 'static,
    ) -> Result<T, StoreError> {
        let _permit = self
            .readers
            .permits
            .acquire()
            .await
            .map_err(|e| StoreError::Worker(e.to_string()))?;
        let store = self.clone();
        tokio::task::spawn_blocking(move || store.with_reader(f))
            .await
            .map_err(|e| StoreError::Worker(e.to_string()))?
    }

    fn with_reader<T>(
        &self,
        f: impl FnOnce(&Connection) -> Result<T, StoreError>,
    ) -> Result<T, StoreError> {
        use std::sync::atomic::Ordering;
        let pool = &self.readers;
        if pool.closed.load(Ordering::SeqCst) {
            return Err(StoreError::Worker("database is closed".into()));
        }
        let conn = {
            let mut idle = pool.idle.lock().unwrap_or_else(|p| p.into_inner());
            loop {
                if let Some(c) = idle.pop() {
                    break Some(c);
                }
                if pool.open.load(Ordering::SeqCst) < READERS {
                    pool.open.fetch_add(1, Ordering::SeqCst);
                    break None;
                }
                idle = pool.freed.wait(idle).unwrap_or_else(|p| p.into_inner());
            }
        };
        let conn = match conn {
            Some(c) => c,
            None => {
                let opened = Connection::open_with_flags(
                    &self.path,
                    OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
                )
                .and_then(|c| c.busy_timeout(Duration::from_secs(5)).map(|_| c));
                match opened {
                    Ok(c) => c,
                    Err(e) => {
                        pool.open.fetch_sub(1, Ordering::SeqCst);
                        pool.freed.notify_one();
                        return Err(StoreError::Sql(e));
                    }
                }
            }
        };
        let result = f(&conn);
        pool.idle
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(conn);
        pool.freed.notify_one();
        result
    }

    /// Checks the database answers (for the health endpoint).
    pub fn ping(&self) -> Result<(), StoreError> {
        self.with_conn(|c| {
            Ok(c.query_row("SELECT 1", [], |r| r.get::<_, i64>(0))
                .map(|_| ())?)
        })
    }

    /// Checkpoints the WAL into the main file and closes the connection. Later calls fail with
    /// "database is closed".
    pub fn close(&self) -> Result<(), StoreError> {
        let mut guard = self
            .conn
            .lock()
            .map_err(|_| StoreError::Worker("database lock poisoned".into()))?;
        // The readers first, so the checkpoint can truncate the WAL.
        self.readers
            .closed
            .store(true, std::sync::atomic::Ordering::SeqCst);
        self.readers
            .idle
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clear();
        if let Some(conn) = guard.take() {
            conn.execute_batch("PRAGMA wal_checkpoint(TRUNCATE);")?;
            conn.close().map_err(|(_, e)| StoreError::Sql(e))?;
        }
        Ok(())
    }
}

/// Applies every migration newer than the file's `user_version`, each in its own transaction.
fn migrate(conn: &Connection, path: &Path) -> Result<(), StoreError> {
    let current: i64 = conn.query_row("PRAGMA user_version", [], |r| r.get(0))?;
    for (index, (name, sql)) in MIGRATIONS.iter().enumerate() {
        let number = index as i64 + 1;
        if number <= current {
            continue;
        }
        let script = format!(
            "BEGIN IMMEDIATE;\n{sql}\nPRAGMA user_version = {number};\nPRAGMA application_id = {APPLICATION_ID};\nCOMMIT;"
        );
        if let Err(source) = conn.execute_batch(&script) {
            let _ = conn.execute_batch("ROLLBACK;");
            return Err(match not_writable_or(path, source) {
                StoreError::Sql(source) => StoreError::Migration { name, source },
                other => other,
            });
        }
        tracing::info!(migration = name, "applied migration");
    }
    Ok(())
}

fn classify_open_error(path: &Path, source: rusqlite::Error) -> StoreError {
    match source.sqlite_error_code() {
        Some(rusqlite::ErrorCode::NotADatabase) => StoreError::NotTubedock {
            path: path.to_path_buf(),
            reason: "the file is not an SQLite database".into(),
        },
        Some(rusqlite::ErrorCode::CannotOpen)
        | Some(rusqlite::ErrorCode::ReadOnly)
        | Some(rusqlite::ErrorCode::PermissionDenied) => StoreError::NotWritable {
            path: path.to_path_buf(),
            reason: source.to_string(),
        },
        _ => StoreError::Open {
            path: path.to_path_buf(),
            source,
        },
    }
}

fn not_writable_or(path: &Path, source: rusqlite::Error) -> StoreError {
    match source.sqlite_error_code() {
        Some(rusqlite::ErrorCode::ReadOnly)
        | Some(rusqlite::ErrorCode::CannotOpen)
        | Some(rusqlite::ErrorCode::PermissionDenied) => StoreError::NotWritable {
            path: path.to_path_buf(),
            reason: source.to_string(),
        },
        Some(rusqlite::ErrorCode::NotADatabase) => StoreError::NotTubedock {
            path: path.to_path_buf(),
            reason: "the file is not an SQLite database".into(),
        },
        _ => StoreError::Sql(source),
    }
}

/// Milliseconds since the Unix epoch, now. The one clock the store uses.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

/// SQL expression rendering an integer millisecond column as ISO-8601 UTC.
pub fn iso_sql(column: &str) -> String {
    format!("strftime('%Y-%m-%dT%H:%M:%fZ', {column} / 1000.0, 'unixepoch')")
}
