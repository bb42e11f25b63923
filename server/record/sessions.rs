//! Replay sessions of a server: a recording opened for playback in the browser
//! (`POST /api/v1/recordings/{id}/replay`), each a [`Playback`] with its own cell and hub, so
//! watching one never touches the live cell, its hub or its lease. At most
//! [`ReplaySessions::max`] at once; a session with no stream client and no control call for
//! [`ReplaySessions::idle`] ends by itself (and `DELETE /api/v1/replays/{id}` ends one at
//! once). `tubedock replay FILE` is a server with one *pinned* session opened at start
//! ([`ReplaySessions::pin`]), which never ends while the server runs. Nothing in a session can
//! command anything: its only inputs are play, pause, speed and seek. A session belongs to
//! whoever opened it: only its opener (or an admin) may drive, end or stream it
//! ([`ReplaySession::may_be_used_by`]; issue 21, finding 10). The sessions build their cells
//! with the server's [`CellBuilder`].

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, Weak};
use std::time::{Duration, Instant};

use std::path::Path;

use super::playback::{CellBuilder, Playback, PlaybackError};

/// Sessions at most, by default (each holds a replay cell: the scenario's model and a
/// simulator, a few MB).
pub const MAX_SESSIONS: usize = 4;
/// A session without a stream client or a control call for this long ends, by default.
pub const IDLE_TIMEOUT: Duration = Duration::from_secs(120);

/// One recording being replayed.
pub struct ReplaySession {
    pub id: u64,
    /// The `recordings` row it plays (`None`: the file `tubedock replay` was given).
    pub recording_id: Option<i64>,
    /// Who opened it.
    pub opened_by: String,
    pub playback: Playback,
    last_used: Mutex<Instant>,
    clients: AtomicUsize,
    /// Set when the session ends (its streams close).
    ended: tokio::sync::watch::Sender<bool>,
}

impl ReplaySession {
    /// Resolves once the session has ended (closed, or idle too long).
    pub async fn ended(&self) {
        let mut rx = self.ended.subscribe();
        let _ = rx.wait_for(|e| *e).await;
    }

    /// Whether the caller named `name` (an admin when `is_admin`) may control, end or stream
    /// this session: its opener, or an admin.
    pub fn may_be_used_by(&self, name: &str, is_admin: bool) -> bool {
        is_admin || self.opened_by == name
    }

    /// Marks the session used now (a control call, a stream client leaving).
    pub fn touch(&self) {
        *self.last_used.lock().unwrap_or_else(|p| p.into_inner()) = Instant::now();
    }

    /// Counts a stream client for as long as the guard lives.
    pub fn client(self: &Arc<Self>) -> ClientGuard {
        self.clients.fetch_add(1, Ordering::SeqCst);
        self.touch();
        ClientGuard(self.clone())
    }

    /// Stream clients watching now.
    pub fn clients(&self) -> usize {
        self.clients.load(Ordering::SeqCst)
    }

    fn is_idle(&self, idle: Duration) -> bool {
        self.clients() == 0
            && self
                .last_used
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .elapsed()
                >= idle
    }
}

/// A stream client of a session; dropping it marks the session used.
pub struct ClientGuard(Arc<ReplaySession>);

impl Drop for ClientGuard {
    fn drop(&mut self) {
        self.0.clients.fetch_sub(1, Ordering::SeqCst);
        self.0.touch();
    }
}

/// Why a session was not opened.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error(
        "{open} replay sessions are open, the most this server keeps: close one (DELETE /api/v1/replays/{{id}}) or wait {idle_s} s for an idle one to end"
    )]
    Full { open: usize, idle_s: u64 },
    #[error(transparent)]
    Playback(#[from] PlaybackError),
}

/// The server's replay sessions.
pub struct ReplaySessions {
    sessions: Mutex<BTreeMap<u64, Arc<ReplaySession>>>,
    next_id: AtomicU64,
    /// Sessions at most.
    pub max: usize,
    /// How long an unwatched, unused session lives.
    pub idle: Duration,
    /// The pinned session's id (`tubedock replay`'s file), if any.
    pinned: std::sync::OnceLock<u64>,
    /// Builds each session's cell.
    cells: CellBuilder,
}

impl std::fmt::Debug for ReplaySessions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ReplaySessions")
            .field("open", &self.map().len())
            .field("max", &self.max)
            .field("idle", &self.idle)
            .finish()
    }
}

impl ReplaySessions {
    /// At most `max` sessions, each ended after `idle` unwatched and unused, their cells
    /// built by `cells`.
    pub fn new(max: usize, idle: Duration, cells: CellBuilder) -> Arc<ReplaySessions> {
        Arc::new(ReplaySessions {
            sessions: Mutex::new(BTreeMap::new()),
            next_id: AtomicU64::new(1),
            max,
            idle,
            pinned: std::sync::OnceLock::new(),
            cells,
        })
    }

    /// Opens `file` (recording `recording_id`) for `opened_by`, paused at its start, as a new
    /// session; refused early, before the file is indexed, when there is no room.
    pub async fn open(
        self: &Arc<Self>,
        file: &Path,
        recording_id: i64,
        opened_by: String,
    ) -> Result<Arc<ReplaySession>, SessionError> {
        self.check_room()?;
        let playback = Playback::open(file, false, 1.0, &self.cells).await?;
        self.insert(Some(recording_id), opened_by, playback)
    }

    /// Adds `playback` as the pinned session: never ended for idleness, it lives as long as
    /// the server (`tubedock replay FILE`). Refused when there is no room.
    pub fn pin(
        self: &Arc<Self>,
        opened_by: String,
        playback: Playback,
    ) -> Result<Arc<ReplaySession>, SessionError> {
        let session = self.add(None, opened_by, playback)?;
        let _ = self.pinned.set(session.id);
        Ok(session)
    }

    /// The pinned session, when the server has one.
    pub fn pinned(&self) -> Option<Arc<ReplaySession>> {
        self.get(*self.pinned.get()?)
    }

    fn map(&self) -> std::sync::MutexGuard<'_, BTreeMap<u64, Arc<ReplaySession>>> {
        self.sessions.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Refuses early when no session could be added (before the file is indexed).
    pub fn check_room(&self) -> Result<(), SessionError> {
        let open = self.map().len();
        if open >= self.max {
            return Err(SessionError::Full {
                open,
                idle_s: self.idle.as_secs(),
            });
        }
        Ok(())
    }

    /// Adds a session (if there is still room) and starts the watch that ends it when idle.
    fn insert(
        self: &Arc<Self>,
        recording_id: Option<i64>,
        opened_by: String,
        playback: Playback,
    ) -> Result<Arc<ReplaySession>, SessionError> {
        let session = self.add(recording_id, opened_by, playback)?;
        spawn_idle_watch(Arc::downgrade(self), session.id, self.idle);
        Ok(session)
    }

    fn add(
        &self,
        recording_id: Option<i64>,
        opened_by: String,
        playback: Playback,
    ) -> Result<Arc<ReplaySession>, SessionError> {
        let mut map = self.map();
        if map.len() >= self.max {
            return Err(SessionError::Full {
                open: map.len(),
                idle_s: self.idle.as_secs(),
            });
        }
        let id = self.next_id.fetch_add(1, Ordering::SeqCst);
        let session = Arc::new(ReplaySession {
            id,
            recording_id,
            opened_by,
            playback,
            last_used: Mutex::new(Instant::now()),
            clients: AtomicUsize::new(0),
            ended: tokio::sync::watch::channel(false).0,
        });
        map.insert(id, session.clone());
        Ok(session)
    }

    /// The session `id`, marked used.
    pub fn get(&self, id: u64) -> Option<Arc<ReplaySession>> {
        let s = self.map().get(&id).cloned();
        if let Some(s) = &s {
            s.touch();
        }
        s
    }

    /// Whether `id` is the pinned session (which only ends with the server).
    pub fn is_pinned(&self, id: u64) -> bool {
        self.pinned.get() == Some(&id)
    }

    /// Ends session `id`: its streams close, and its playback stops with them.
    pub fn remove(&self, id: u64) -> Option<Arc<ReplaySession>> {
        let s = self.map().remove(&id);
        if let Some(s) = &s {
            s.ended.send_replace(true);
        }
        s
    }

    /// Open sessions, by id.
    pub fn list(&self) -> Vec<Arc<ReplaySession>> {
        self.map().values().cloned().collect()
    }
}

/// Ends session `id` once it is idle (or stops watching when it was ended otherwise, or the
/// server dropped its sessions).
fn spawn_idle_watch(sessions: Weak<ReplaySessions>, id: u64, idle: Duration) {
    let period = (idle / 4).clamp(Duration::from_millis(10), Duration::from_secs(5));
    tokio::spawn(async move {
        loop {
            tokio::time::sleep(period).await;
            let Some(all) = sessions.upgrade() else {
                return;
            };
            let Some(session) = all.map().get(&id).cloned() else {
                return;
            };
            if session.is_idle(idle) {
                all.remove(id);
                tracing::info!(
                    session = id,
                    recording = ?session.recording_id,
                    "replay session ended: idle"
                );
                return;
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::playback::tests::small_file;

    async fn playback(path: &std::path::Path) -> Playback {
        Playback::open(path, false, 1.0, &crate::serve::replay_cells())
            .await
            .unwrap()
    }

    #[tokio::test]
    async fn sessions_are_bounded_and_end_when_idle_unless_watched() {
        let dir = tempfile::tempdir().unwrap();
        let path = small_file(dir.path());
        // The playbacks are opened first: opening one can take longer than the idle time on
        // a loaded machine, and the inserts must follow each other before anything is idle.
        let (pa, pb, pc) = (
            playback(&path).await,
            playback(&path).await,
            playback(&path).await,
        );
        let sessions =
            ReplaySessions::new(2, Duration::from_millis(300), crate::serve::replay_cells());
        let a = sessions.insert(Some(1), "a".into(), pa).unwrap();
        let b = sessions.insert(Some(1), "b".into(), pb).unwrap();
        assert_ne!(a.id, b.id);
        // Full: refused, with the count and how to make room.
        let full = sessions.insert(Some(1), "c".into(), pc);
        assert!(
            matches!(full.err(), Some(SessionError::Full { open: 2, idle_s: 0 })),
            "refused when full"
        );
        assert!(sessions.check_room().is_err());
        // b has a stream client: a ends when idle, b stays while watched.
        let watching = b.client();
        tokio::time::sleep(Duration::from_millis(1500)).await;
        assert!(sessions.get(a.id).is_none(), "an idle session ends");
        assert!(sessions.get(b.id).is_some(), "a watched session stays");
        drop(watching);
        tokio::time::sleep(Duration::from_millis(1500)).await;
        assert!(sessions.get(b.id).is_none(), "then ends once unwatched");
        assert!(sessions.check_room().is_ok());
    }

    #[tokio::test]
    async fn removing_a_session_ends_its_streams() {
        let dir = tempfile::tempdir().unwrap();
        let path = small_file(dir.path());
        let sessions =
            ReplaySessions::new(4, Duration::from_secs(60), crate::serve::replay_cells());
        let s = sessions
            .insert(Some(7), "a".into(), playback(&path).await)
            .unwrap();
        let waiter = {
            let s = s.clone();
            tokio::spawn(async move { s.ended().await })
        };
        tokio::time::sleep(Duration::from_millis(20)).await;
        assert!(!waiter.is_finished());
        assert_eq!(sessions.remove(s.id).map(|r| r.recording_id), Some(Some(7)));
        tokio::time::timeout(Duration::from_secs(2), waiter)
            .await
            .expect("ended() resolves on remove")
            .unwrap();
        assert!(sessions.remove(s.id).is_none());
    }
}
