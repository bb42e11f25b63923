//! The server's in-memory view of the API tokens, so that authenticating a request never
//! touches the database (an e-stop must not wait on a lock another process holds, nor fail
//! because the disk is full).
//!
//! Only tokens the audit chain vouches for are honoured (`tokens::load_vouched`: a token put
//! straight into `api_tokens` has no intact `token.create` row). The view is loaded at start
//! and kept current by a thread of its own, on a read-only
//! connection of its own: every [`REFRESH`] it asks SQLite whether anyone committed
//! (`PRAGMA data_version`) and reloads the active tokens when so. A token created or revoked
//! with `tubedock token` is honoured or refused within that time, and a revocation is announced
//! on [`TokenCache::changes`] (streams of a revoked token close, its lease ends). A lookup that
//! misses asks for a reload at once and waits at most [`MISS_WAIT`] for it, so a token created a
//! moment ago works on its first request. Last-use times are collected in memory and written
//! in one transaction every [`USAGE_FLUSH`], off the request path; a failed write keeps them
//! for the next.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, Condvar, Mutex, RwLock, Weak};
use std::time::Duration;

use tokio::sync::watch;

use super::auth::Caller;
use crate::store::tokens::{self, ActiveToken};
use crate::store::{Store, StoreError, now_ms};

/// How often the view checks the database for changes.
pub const REFRESH: Duration = Duration::from_millis(200);
/// How long a lookup that misses waits for a reload.
pub const MISS_WAIT: Duration = Duration::from_millis(500);
/// How often last-use times are written.
pub const USAGE_FLUSH: Duration = Duration::from_secs(5);

/// The tokens a server honours.
pub struct TokenCache {
    /// By token hash.
    by_hash: RwLock<HashMap<String, Caller>>,
    /// Bumped whenever the set of active tokens changes.
    changed: watch::Sender<u64>,
    /// Bumped after every reload attempt (lookups that missed wait for it).
    reloaded: watch::Sender<u64>,
    wake: (Mutex<bool>, Condvar),
    used: Mutex<HashMap<String, i64>>,
    db: PathBuf,
}

impl std::fmt::Debug for TokenCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TokenCache")
            .field("tokens", &self.read().len())
            .finish()
    }
}

impl TokenCache {
    /// Loads the active tokens from `store` and starts the refresher thread and the usage
    /// writer (the latter needs a tokio runtime; without one, usage is not written).
    pub fn start(store: &Store) -> Result<Arc<TokenCache>, StoreError> {
        let (active, unvouched) = store.with_conn(tokens::load_vouched)?;
        warn_unvouched(&unvouched, &mut Vec::new());
        let cache = Arc::new(TokenCache {
            by_hash: RwLock::new(HashMap::new()),
            changed: watch::channel(0).0,
            reloaded: watch::channel(0).0,
            wake: (Mutex::new(false), Condvar::new()),
            used: Mutex::new(HashMap::new()),
            db: store.path().to_path_buf(),
        });
        cache.replace(active);
        let weak = Arc::downgrade(&cache);
        std::thread::Builder::new()
            .name("token-view".into())
            .spawn(move || refresh_loop(weak))
            .map_err(|e| StoreError::Worker(format!("cannot start the token view: {e}")))?;
        if let Ok(handle) = tokio::runtime::Handle::try_current() {
            handle.spawn(usage_writer(Arc::downgrade(&cache), store.clone()));
        }
        Ok(cache)
    }

    fn read(&self) -> std::sync::RwLockReadGuard<'_, HashMap<String, Caller>> {
        self.by_hash.read().unwrap_or_else(|p| p.into_inner())
    }

    /// Replaces the view; announces a change when the set differs.
    fn replace(&self, active: Vec<ActiveToken>) {
        let next: HashMap<String, Caller> = active
            .into_iter()
            .map(|t| {
                (
                    t.token_hash,
                    Caller {
                        name: t.name,
                        role: t.role,
                    },
                )
            })
            .collect();
        let mut map = self.by_hash.write().unwrap_or_else(|p| p.into_inner());
        if *map != next {
            *map = next;
            drop(map);
            self.changed.send_modify(|g| *g += 1);
        }
    }

    /// The caller a token belongs to, from memory only; records its use.
    pub fn lookup(&self, token: &str) -> Option<Caller> {
        let found = self.read().get(&tokens::hash_token(token)).cloned();
        if let Some(c) = &found {
            self.used
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .insert(c.name.clone(), now_ms());
        }
        found
    }

    /// [`TokenCache::lookup`]; on a miss, one reload is asked for and awaited (at most
    /// [`MISS_WAIT`]), so a token created a moment ago is found.
    pub async fn authenticate(&self, token: &str) -> Option<Caller> {
        if let Some(c) = self.lookup(token) {
            return Some(c);
        }
        let mut rx = self.reloaded.subscribe();
        rx.borrow_and_update();
        self.wake_refresher();
        // Two rounds: the one in progress may have read the database before the token existed.
        for _ in 0..2 {
            if tokio::time::timeout(MISS_WAIT, rx.changed()).await.is_err() {
                break;
            }
        }
        self.lookup(token)
    }

    /// Whether a token of this name is active.
    pub fn is_active(&self, name: &str) -> bool {
        self.read().values().any(|c| c.name == name)
    }

    /// Announces every change to the set of active tokens.
    pub fn changes(&self) -> watch::Receiver<u64> {
        self.changed.subscribe()
    }

    /// Resolves when no active token has this name any more (it was revoked).
    pub async fn revoked(&self, name: &str) {
        let mut rx = self.changes();
        loop {
            if !self.is_active(name) {
                return;
            }
            if rx.changed().await.is_err() {
                std::future::pending::<()>().await;
            }
        }
    }

    fn wake_refresher(&self) {
        let (flag, cv) = &self.wake;
        *flag.lock().unwrap_or_else(|p| p.into_inner()) = true;
        cv.notify_one();
    }
}

fn refresh_loop(weak: Weak<TokenCache>) {
    let mut conn: Option<rusqlite::Connection> = None;
    let mut seen_version: Option<i64> = None;
    let mut warned = false;
    let mut warned_unvouched: Vec<String> = Vec::new();
    loop {
        let Some(cache) = weak.upgrade() else {
            return;
        };
        let forced = {
            let (flag, cv) = &cache.wake;
            let mut guard = flag.lock().unwrap_or_else(|p| p.into_inner());
            if !*guard {
                guard = cv
                    .wait_timeout(guard, REFRESH)
                    .map(|(g, _)| g)
                    .unwrap_or_else(|p| p.into_inner().0);
            }
            std::mem::take(&mut *guard)
        };
        if conn.is_none() {
            conn = rusqlite::Connection::open_with_flags(
                &cache.db,
                rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY
                    | rusqlite::OpenFlags::SQLITE_OPEN_NO_MUTEX,
            )
            .ok();
        }
        let result = conn.as_ref().map(|c| {
            let version: i64 = c.query_row("PRAGMA data_version", [], |r| r.get(0))?;
            if forced || seen_version != Some(version) {
                let (active, unvouched) = tokens::load_vouched(c)?;
                warn_unvouched(&unvouched, &mut warned_unvouched);
                Ok::<_, StoreError>((version, Some(active)))
            } else {
                Ok((version, None))
            }
        });
        match result {
            Some(Ok((version, active))) => {
                seen_version = Some(version);
                if let Some(active) = active {
                    cache.replace(active);
                }
                warned = false;
            }
            Some(Err(e)) => {
                if !warned {
                    tracing::warn!(error = %e, "cannot refresh the token view; keeping the last one");
                    warned = true;
                }
                conn = None;
            }
            None => {
                if !warned {
                    tracing::warn!(db = %cache.db.display(), "cannot open the database to refresh the token view");
                    warned = true;
                }
            }
        }
        cache.reloaded.send_modify(|n| *n += 1);
    }
}

/// Logs each active token the audit chain does not vouch for, once.
fn warn_unvouched(names: &[String], warned: &mut Vec<String>) {
    for name in names {
        if !warned.contains(name) {
            tracing::warn!(token = %name, "a token without an intact token.create row in the audit chain is not honoured (put straight into api_tokens?)");
            warned.push(name.clone());
        }
    }
}

async fn usage_writer(weak: Weak<TokenCache>, store: Store) {
    loop {
        tokio::time::sleep(USAGE_FLUSH).await;
        let Some(cache) = weak.upgrade() else {
            return;
        };
        let used: Vec<(String, i64)> =
            std::mem::take(&mut *cache.used.lock().unwrap_or_else(|p| p.into_inner()))
                .into_iter()
                .collect();
        if used.is_empty() {
            continue;
        }
        let kept = used.clone();
        let written = store.call(move |c| tokens::record_usage(c, &used)).await;
        if let Err(e) = written {
            tracing::debug!(error = %e, "token use times not written yet; kept for the next try");
            let mut map = cache.used.lock().unwrap_or_else(|p| p.into_inner());
            for (name, ms) in kept {
                let slot = map.entry(name).or_insert(ms);
                *slot = (*slot).max(ms);
            }
        }
    }
}
