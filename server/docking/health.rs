//! The cell's health: a set of named reasons why the server is degraded (`recording`,
//! `database`, `disk`, `audit`, ...), each with its message and since when, and the policy that
//! refuses new motion while the run cannot be recorded or audited.
//!
//! Anything may [`Health::set`] or [`Health::clear`] a reason (the recorder, the job journal,
//! the free-space watcher here, the audit writer); `GET /api/v1/health` lists them, and the job
//! API and runner ask [`Health::motion_refusal`] before any motion. Times are milliseconds since
//! the Unix epoch. The free-space watcher ([`spawn_free_space_watcher`]) reads `statvfs` of the
//! folders it is given every few seconds.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::Serialize;

use crate::store::now_ms;

/// The reasons that mean the run cannot be recorded or audited: while one of them is set (and
/// [`HealthConfig::refuse_motion_when_degraded`] is on) new motion jobs are refused.
pub const MOTION_BLOCKING: &[&str] = &["recording", "audit", "database", "disk"];

/// Default free space below which a watched folder degrades the server: 256 MiB.
pub const DEFAULT_MIN_FREE_BYTES: u64 = 256 << 20;
/// Default period of the free-space check, seconds.
pub const DEFAULT_FREE_SPACE_CHECK_S: f64 = 5.0;

/// How degraded operation is handled (the `serve` options `min_free_bytes`,
/// `free_space_check_s`, `refuse_motion_when_degraded`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HealthConfig {
    /// Free space (bytes) below which the database's or the recordings' folder degrades the
    /// server (`disk`); 0 turns the check off.
    pub min_free_bytes: u64,
    /// How often free space is read, seconds.
    pub free_space_check_s: f64,
    /// Whether new motion jobs are refused while a [`MOTION_BLOCKING`] reason is set.
    pub refuse_motion_when_degraded: bool,
}

impl Default for HealthConfig {
    fn default() -> Self {
        HealthConfig {
            min_free_bytes: DEFAULT_MIN_FREE_BYTES,
            free_space_check_s: DEFAULT_FREE_SPACE_CHECK_S,
            refuse_motion_when_degraded: true,
        }
    }
}

/// One reason the server is degraded.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, utoipa::ToSchema)]
pub struct Reason {
    /// What is degraded: `recording`, `database`, `disk`, `audit`, ...
    pub key: String,
    /// What is wrong, for a person.
    pub message: String,
    /// Since when (ms since the Unix epoch): the first time this key was set, unchanged while
    /// it stays set.
    pub since_ms: i64,
}

/// The set of degraded reasons. Cheap to clone (shared).
#[derive(Debug, Clone)]
pub struct Health {
    reasons: Arc<Mutex<BTreeMap<String, Reason>>>,
    refuse_motion: Arc<AtomicBool>,
}

impl Default for Health {
    fn default() -> Self {
        Health::new()
    }
}

impl Health {
    /// Healthy, refusing motion while degraded (the default policy).
    pub fn new() -> Health {
        Health {
            reasons: Arc::new(Mutex::new(BTreeMap::new())),
            refuse_motion: Arc::new(AtomicBool::new(true)),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, BTreeMap<String, Reason>> {
        self.reasons.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Marks `key` degraded with `message` (a new message replaces the old one; `since_ms`
    /// stays the first time). Logged when the key was not set.
    pub fn set(&self, key: &str, message: impl Into<String>) {
        let message = message.into();
        let mut reasons = self.lock();
        match reasons.get_mut(key) {
            Some(r) => r.message = message,
            None => {
                tracing::warn!(key, %message, "degraded");
                reasons.insert(
                    key.to_string(),
                    Reason {
                        key: key.to_string(),
                        message,
                        since_ms: now_ms(),
                    },
                );
            }
        }
    }

    /// Clears `key`; returns whether it was set (logged then).
    pub fn clear(&self, key: &str) -> bool {
        let removed = self.lock().remove(key);
        if let Some(r) = &removed {
            tracing::info!(key, since_ms = r.since_ms, "no longer degraded");
        }
        removed.is_some()
    }

    /// The reason set for `key`.
    pub fn get(&self, key: &str) -> Option<Reason> {
        self.lock().get(key).cloned()
    }

    /// Every reason, by key.
    pub fn reasons(&self) -> Vec<Reason> {
        self.lock().values().cloned().collect()
    }

    /// Whether any reason is set.
    pub fn is_degraded(&self) -> bool {
        !self.lock().is_empty()
    }

    /// Sets the policy: refuse new motion while a [`MOTION_BLOCKING`] reason is set.
    pub fn set_refuse_motion(&self, refuse: bool) {
        self.refuse_motion.store(refuse, Ordering::SeqCst);
    }

    /// Whether the policy refuses motion while degraded.
    pub fn refuses_motion(&self) -> bool {
        self.refuse_motion.load(Ordering::SeqCst)
    }

    /// Why new motion is refused now: `None` when it is allowed (no blocking reason, or the
    /// policy is off); otherwise one sentence naming every blocking reason.
    pub fn motion_refusal(&self) -> Option<String> {
        if !self.refuses_motion() {
            return None;
        }
        let reasons = self.lock();
        let blocking: Vec<String> = MOTION_BLOCKING
            .iter()
            .filter_map(|k| reasons.get(*k))
            .map(|r| format!("{}: {}", r.key, r.message))
            .collect();
        if blocking.is_empty() {
            return None;
        }
        Some(format!(
            "motion is refused while the run cannot be recorded or audited ({}); \
             refuse_motion_when_degraded is on",
            blocking.join("; ")
        ))
    }
}

/// Free bytes (available to this user) on the file system holding `path`; a path that does not
/// exist (yet) is measured at its nearest existing ancestor.
pub fn free_bytes(path: &Path) -> std::io::Result<u64> {
    let mut at = path;
    while !at.exists() {
        match at.parent() {
            Some(p) if !p.as_os_str().is_empty() => at = p,
            _ => {
                at = Path::new(".");
                break;
            }
        }
    }
    free_bytes_at(at)
}

#[cfg(unix)]
fn free_bytes_at(path: &Path) -> std::io::Result<u64> {
    let s = rustix::fs::statvfs(path).map_err(std::io::Error::from)?;
    Ok(s.f_bavail.saturating_mul(s.f_frsize))
}

#[cfg(not(unix))]
fn free_bytes_at(_path: &Path) -> std::io::Result<u64> {
    Ok(u64::MAX)
}

/// One check of `folders`: the `disk` reason's message when one is below `min_free_bytes` or
/// cannot be measured, `None` when all are fine.
pub fn check_free_space(folders: &[PathBuf], min_free_bytes: u64) -> Option<String> {
    let mut problems = Vec::new();
    for folder in folders {
        match free_bytes(folder) {
            Ok(free) if free < min_free_bytes => problems.push(format!(
                "{} has {} MiB free, below min_free_bytes ({} MiB)",
                folder.display(),
                free >> 20,
                min_free_bytes >> 20
            )),
            Ok(_) => {}
            Err(e) => problems.push(format!(
                "cannot read the free space of {}: {e}",
                folder.display()
            )),
        }
    }
    (!problems.is_empty()).then(|| problems.join("; "))
}

/// Watches the free space of `folders` (the database's and the recordings') every
/// `config.free_space_check_s`, setting or clearing `disk`. Does nothing when
/// `min_free_bytes` is 0.
pub fn spawn_free_space_watcher(
    health: Health,
    folders: Vec<PathBuf>,
    config: HealthConfig,
) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        if config.min_free_bytes == 0 {
            return;
        }
        let mut tick = tokio::time::interval(Duration::from_secs_f64(config.free_space_check_s));
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tick.tick().await;
            let dirs = folders.clone();
            let min = config.min_free_bytes;
            let found = tokio::task::spawn_blocking(move || check_free_space(&dirs, min)).await;
            match found {
                Ok(Some(message)) => health.set("disk", message),
                Ok(None) => {
                    health.clear("disk");
                }
                Err(e) => tracing::error!(error = %e, "free-space check failed"),
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_reason_keeps_its_first_time_and_clears() {
        let h = Health::new();
        assert!(!h.is_degraded());
        h.set("recording", "first");
        let since = h.get("recording").unwrap().since_ms;
        h.set("recording", "second");
        let r = h.get("recording").unwrap();
        assert_eq!((r.message.as_str(), r.since_ms), ("second", since));
        assert!(h.clone().clear("recording"));
        assert!(!h.is_degraded());
        assert!(!h.clear("recording"));
    }

    #[test]
    fn motion_is_refused_for_blocking_reasons_only_and_by_policy() {
        let h = Health::new();
        h.set("replay", "not a blocking reason");
        assert_eq!(h.motion_refusal(), None);
        h.set("disk", "full");
        let why = h.motion_refusal().unwrap();
        assert!(why.contains("disk: full"), "{why}");
        h.set_refuse_motion(false);
        assert_eq!(h.motion_refusal(), None);
    }

    #[test]
    fn free_space_is_read_and_a_high_threshold_is_named() {
        let dir = tempfile::tempdir().unwrap();
        assert!(free_bytes(dir.path()).unwrap() > 0);
        assert!(free_bytes(&dir.path().join("not/yet/there")).unwrap() > 0);
        assert_eq!(check_free_space(&[dir.path().to_path_buf()], 1), None);
        let why = check_free_space(&[dir.path().to_path_buf()], u64::MAX).unwrap();
        assert!(why.contains("min_free_bytes"), "{why}");
    }
}
