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
//!
//! A new database file is created owner-only (0600) before SQLite opens it (its `-wal` and
//! `-shm` files take the main file's mode), and every open runs `PRAGMA quick_check`: a
//! damaged database is refused with one line unless [`OpenOptions::allow_damaged`].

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
    (
        "0003_audit_chain",
        include_str!("../../migrations/0003_audit_chain.sql"),
    ),
    (
        "0004_idempotency_scope",
        include_str!("../../migrations/0004_idempotency_scope.sql"),
    ),
];

/// The Rust step of a migration, run after its SQL in the same transaction (for what SQL
/// cannot do: migration 3 hashes the audit rows that exist).
/// Migration 3 also vouches for the tokens that exist (their `token.create` rows, written
/// before rows carried a `token_hash`, cannot name them).
fn after_migration(number: i64, conn: &Connection) -> Result<(), StoreError> {
    if number == 3 {
        let chained = audit::chain_unchained(conn)?;
        let vouched = audit::vouch_existing_tokens(conn)?;
        if chained + vouched > 0 {
            tracing::info!(
                rows = chained,
                tokens = vouched,
                "chained the existing audit rows and vouched for the existing tokens"
            );
        }
    }
    Ok(())
}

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
    #[error(
        "database {path} is damaged (PRAGMA quick_check: {detail}); restore it from a backup, or serve it anyway with `serve --allow-damaged-db`"
    )]
    Damaged { path: PathBuf, detail: String },
    #[error(
        "the audit log's hash chain is broken: {message} ({problems} problem(s) in all; `tubedock audit verify` lists them); restore the database from a backup, or serve it anyway with `serve --allow-broken-audit`"
    )]
    ChainBroken { message: String, problems: u64 },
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
    /// One permit per connection: a read waits here, parked, not on a blocking thread, so
    /// at most [`READERS`] connections are ever checked out.
    permits: tokio::sync::Semaphore,
    idle: Mutex<Vec<Connection>>,
    closed: std::sync::atomic::AtomicBool,
}

impl std::fmt::Debug for Store {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Store").field("path", &self.path).finish()
    }
}

/// How [`Store::open_with`] treats what it finds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct OpenOptions {
    /// Open a database that fails `PRAGMA quick_check` (logged loudly) instead of refusing it.
    pub allow_damaged: bool,
}

/// Creates an empty file readable and writable by its owner only (SQLite then makes its
/// `-wal` and `-shm` files with the same mode).
fn create_owner_only(path: &Path) -> std::io::Result<()> {
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create_new(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut options, 0o600);
    options.open(path).map(|_| ())
}

/// The first lines of `PRAGMA quick_check` when it finds damage (`None`: "ok").
fn quick_check(conn: &Connection) -> Result<Option<String>, rusqlite::Error> {
    let mut stmt = conn.prepare("PRAGMA quick_check(5)")?;
    let lines = stmt
        .query_map([], |r| r.get::<_, String>(0))?
        .collect::<Result<Vec<_>, _>>()?;
    if lines.len() == 1 && lines[0] == "ok" {
        return Ok(None);
    }
    // One line: quick_check's own lines may hold line breaks ("*** in database main ***\n").
    let text = lines.join("; ").replace(['\r', '\n'], " ");
    Ok(Some(text.split_whitespace().collect::<Vec<_>>().join(" ")))
}

impl Store {
    /// Opens (creating if missing) and migrates the database at `path`, refusing a damaged one.
    ///
    /// Refuses a file that is not SQLite, a SQLite file that belongs to something else, a
    /// schema newer than this build, a damaged database, and a path that cannot be written.
    pub fn open(path: &Path) -> Result<Store, StoreError> {
        Store::open_with(path, OpenOptions::default())
    }

    /// [`Store::open`] with options.
    pub fn open_with(path: &Path, options: OpenOptions) -> Result<Store, StoreError> {
        let existed = path.exists();
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty())
            && !parent.is_dir()
        {
            return Err(StoreError::NotWritable {
                path: path.to_path_buf(),
                reason: format!("folder {} does not exist", parent.display()),
            });
        }
        if !existed {
            create_owner_only(path).map_err(|e| StoreError::NotWritable {
                path: path.to_path_buf(),
                reason: format!("cannot create the file: {e}"),
            })?;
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
        // Before anything is written: a damaged file is not migrated or served unless asked.
        if existed {
            warn_if_readable_by_others(path);
            let damage = quick_check(&conn).map_err(|e| match e.sqlite_error_code() {
                Some(rusqlite::ErrorCode::DatabaseCorrupt)
                | Some(rusqlite::ErrorCode::NotADatabase) => StoreError::Damaged {
                    path: path.to_path_buf(),
                    detail: e.to_string(),
                },
                _ => classify_open_error(path, e),
            });
            let damage = match damage {
                Ok(d) => d,
                Err(StoreError::Damaged { detail, .. }) => Some(detail),
                Err(e) => return Err(e),
            };
            if let Some(detail) = damage {
                if !options.allow_damaged {
                    return Err(StoreError::Damaged {
                        path: path.to_path_buf(),
                        detail,
                    });
                }
                tracing::error!(path = %path.display(), quick_check = %detail, "DATABASE IS DAMAGED: serving it anyway (--allow-damaged-db)");
            }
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
        // The caller holds a permit, so an idle connection or room for a new one is there.
        let idle = pool.idle.lock().unwrap_or_else(|p| p.into_inner()).pop();
        let conn = match idle {
            Some(c) => c,
            None => Connection::open_with_flags(
                &self.path,
                OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
            )
            .and_then(|c| c.busy_timeout(Duration::from_secs(5)).map(|_| c))?,
        };
        let result = f(&conn);
        pool.idle
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(conn);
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
            "BEGIN IMMEDIATE;\n{sql}\nPRAGMA user_version = {number};\nPRAGMA application_id = {APPLICATION_ID};"
        );
        let applied = conn
            .execute_batch(&script)
            .map_err(StoreError::Sql)
            .and_then(|()| after_migration(number, conn))
            .and_then(|()| conn.execute_batch("COMMIT;").map_err(StoreError::Sql));
        if let Err(e) = applied {
            let _ = conn.execute_batch("ROLLBACK;");
            return Err(match e {
                StoreError::Sql(source) => match not_writable_or(path, source) {
                    StoreError::Sql(source) => StoreError::Migration { name, source },
                    other => other,
                },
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

/// Says so when an existing database file can be read by other users (files tubedock creates
/// are owner-only; an older one may not be).
fn warn_if_readable_by_others(path: &Path) {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        if let Ok(m) = std::fs::metadata(path)
            && m.is_file()
            && m.permissions().mode() & 0o077 != 0
        {
            tracing::warn!(path = %path.display(), mode = format!("{:o}", m.permissions().mode() & 0o777),
                "the database can be read by other users: `chmod 600` it (and its -wal, -shm files)");
        }
    }
    #[cfg(not(unix))]
    let _ = path;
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
