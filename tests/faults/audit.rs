//! Finding 9 (the audit log rewritten undetected, a planted admin token, world-readable and
//! unchecked databases) and finding 10's replay half (anyone driving another's replay session,
//! a crafted recording blowing up `tubedock replay`'s memory). Each test failed before the
//! change it names and passes after it.

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use tubedock::config::ServeConfig;
use tubedock::store::tokens::{self, Role};

use crate::common;

/// The `tubedock` binary: Cargo's, or `TUBEDOCK_TEST_BIN` when set (worktrees that share one
/// target directory overwrite each other's `target/debug/tubedock`).
fn tubedock_bin() -> PathBuf {
    std::env::var_os("TUBEDOCK_TEST_BIN")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_BIN_EXE_tubedock")))
}

fn config(db: &Path) -> ServeConfig {
    ServeConfig {
        addr: "127.0.0.1:0".parse().unwrap(),
        db: db.to_path_buf(),
        sim_speed: 20.0,
        ..ServeConfig::default()
    }
}

/// A database made by a real server run: the start, a token made by the CLI's code path, a
/// few refused and accepted calls, a closed recording, the stop. Returns its path.
async fn database_of_a_run(dir: &Path) -> PathBuf {
    let db = dir.join("run.db");
    let server = tubedock::serve::start(&config(&db), false).await.unwrap();
    let admin = server.initial_admin_token.clone().unwrap();
    let viewer = server
        .store
        .with_conn(|c| Ok(tokens::create(c, "viewer-1", Role::Viewer).unwrap()))
        .unwrap();
    for _ in 0..3 {
        // Refused (audited), then accepted.
        let (status, _) = common::http(server.addr, "GET", "/api/v1/audit", None).await;
        assert_eq!(status, 401);
        let (status, _) =
            common::http_auth(server.addr, "POST", "/api/v1/estop", Some("{}"), &viewer).await;
        assert_eq!(status, 403);
    }
    let (status, body) = common::http_auth(server.addr, "GET", "/api/v1/audit", None, &admin).await;
    assert_eq!(status, 200, "{body}");
    server.shutdown().await.unwrap();
    db
}

fn copy_db(db: &Path, name: &str) -> PathBuf {
    let to = db.with_file_name(name);
    std::fs::copy(db, &to).unwrap();
    to
}

/// `tubedock audit verify --json` on `db` (and a checkpoint): (exit ok, the JSON document).
fn verify(db: &Path, checkpoint: Option<&Path>) -> (bool, Value) {
    let mut cmd = Command::new(tubedock_bin());
    cmd.args(["audit", "verify", "--json", "--db"]).arg(db);
    if let Some(cp) = checkpoint {
        cmd.arg("--checkpoint").arg(cp);
    }
    let out = cmd.output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    let doc: Value = serde_json::from_str(stdout.trim())
        .unwrap_or_else(|e| panic!("audit verify printed no JSON ({e}): {stdout} / {stderr}"));
    if !out.status.success() {
        assert_eq!(stderr.trim().lines().count(), 1, "one error line: {stderr}");
    }
    (out.status.success(), doc)
}

fn sql(db: &Path, statements: &str) {
    let c = rusqlite::Connection::open(db).unwrap();
    c.execute_batch(statements).unwrap();
}

fn audit_rows(db: &Path) -> i64 {
    let c = rusqlite::Connection::open(db).unwrap();
    c.query_row("SELECT max(id) FROM audit_log", [], |r| r.get(0))
        .unwrap()
}

// Finding 9: rows deleted, changed or inserted on a copy of the database went unnoticed
// (there was no chain and no `audit verify`). Each is now named, with its row.
#[tokio::test]
async fn audit_verify_names_a_deleted_a_changed_and_an_inserted_row() {
    let dir = tempfile::tempdir().unwrap();
    let db = database_of_a_run(dir.path()).await;
    let last = audit_rows(&db);
    assert!(last >= 10, "a run writes a dozen rows or more ({last})");
    let (ok, doc) = verify(&db, None);
    assert!(ok, "the untouched database verifies: {doc}");
    assert_eq!(doc["intact"], true);
    assert_eq!(doc["last_id"], last);

    let deleted = copy_db(&db, "deleted.db");
    sql(&deleted, "DELETE FROM audit_log WHERE id = 5");
    let (ok, doc) = verify(&deleted, None);
    assert!(!ok, "{doc}");
    assert_eq!(doc["first_problem"]["kind"], "deleted", "{doc}");
    assert_eq!(doc["first_problem"]["row"], 5);
    assert_eq!(doc["first_problem"]["found_at"], 6);

    let changed = copy_db(&db, "changed.db");
    sql(
        &changed,
        "UPDATE audit_log SET actor = 'someone-else' WHERE id = 7",
    );
    let (ok, doc) = verify(&changed, None);
    assert!(!ok, "{doc}");
    assert_eq!(doc["first_problem"]["kind"], "changed", "{doc}");
    assert_eq!(doc["first_problem"]["row"], 7);
    assert_eq!(doc["problem_count"], 1, "only that row: {doc}");

    // A row added after the last (with no hash, as an editor would), and one put into a gap
    // left by a deletion with a made-up link.
    let inserted = copy_db(&db, "inserted.db");
    sql(
        &inserted,
        &format!(
            "INSERT INTO audit_log (id, t_ms, actor, action, outcome, details)
             VALUES ({}, 0, 'admin', 'token.revoke', 'ok', '{{}}')",
            last + 1
        ),
    );
    let (ok, doc) = verify(&inserted, None);
    assert!(!ok, "{doc}");
    assert_eq!(doc["first_problem"]["kind"], "inserted", "{doc}");
    assert_eq!(doc["first_problem"]["row"], last + 1);

    let swapped = copy_db(&db, "swapped.db");
    sql(
        &swapped,
        "DELETE FROM audit_log WHERE id = 4;
         INSERT INTO audit_log (id, t_ms, actor, action, outcome, details, prev_hash, hash)
         VALUES (4, 0, 'admin', 'lease.take', 'ok', '{}',
                 'a1b2c3d4a1b2c3d4a1b2c3d4a1b2c3d4a1b2c3d4a1b2c3d4a1b2c3d4a1b2c3d4',
                 (SELECT prev_hash FROM audit_log WHERE id = 5))",
    );
    let (ok, doc) = verify(&swapped, None);
    assert!(!ok, "{doc}");
    assert_eq!(doc["first_problem"]["kind"], "inserted", "{doc}");
    assert_eq!(doc["first_problem"]["row"], 4);
}

// Finding 9: a recording could be replaced without a trace (its SHA-256 lived only in the
// `recordings` row, which is as easy to edit). Closing a file now enters its path, size and
// SHA-256 in the chain (`recording.closed`), so the file on disk can be checked against it.
#[tokio::test]
async fn a_closed_recording_is_entered_in_the_chain() {
    use sha2::Digest;
    let dir = tempfile::tempdir().unwrap();
    let db = database_of_a_run(dir.path()).await;
    let c = rusqlite::Connection::open(&db).unwrap();
    let details: String = c
        .query_row(
            "SELECT details FROM audit_log WHERE action = 'recording.closed' AND target = 'recording/1'",
            [],
            |r| r.get(0),
        )
        .expect("the closed recording has its audit row");
    let details: Value = serde_json::from_str(&details).unwrap();
    let file = tubedock::record::recordings_dir(&db).join(details["path"].as_str().unwrap());
    let bytes = std::fs::read(&file).unwrap();
    let sha: String = sha2::Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    assert_eq!(details["sha256"], sha.as_str());
    assert_eq!(details["size_bytes"], bytes.len() as u64);
    let (ok, doc) = verify(&db, None);
    assert!(ok, "{doc}");
}

// Finding 9: the audit log rewritten and every hash recomputed passes the chain check by
// itself (nothing secret goes into it); a signed checkpoint taken before names the rewrite, and
// a checkpoint whose statement was edited fails its signature.
#[tokio::test]
async fn a_rewritten_and_rechained_log_is_caught_by_a_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let db = database_of_a_run(dir.path()).await;
    let key = dir.path().join("audit.key");
    let cp = dir.path().join("checkpoint.json");
    let out = Command::new(tubedock_bin())
        .args(["audit", "checkpoint", "--db"])
        .arg(&db)
        .arg("--key")
        .arg(&key)
        .arg("--out")
        .arg(&cp)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("public key"),
        "the new key's public key is printed"
    );
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&key).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600, "the signing key is owner-only");
    }
    let checkpoint: Value = serde_json::from_str(&std::fs::read_to_string(&cp).unwrap()).unwrap();
    assert_eq!(checkpoint["statement"]["row_id"], audit_rows(&db));
    let (ok, doc) = verify(&db, Some(&cp));
    assert!(ok, "{doc}");
    assert_eq!(doc["checkpoint"]["chain_ok"], true);
    assert_eq!(doc["checkpoint"]["signature_ok"], true);

    // Row 3 rewritten, then every hash recomputed from the genesis value, as someone who read
    // the code would.
    let rewritten = copy_db(&db, "rewritten.db");
    sql(
        &rewritten,
        "UPDATE audit_log SET actor = 'nobody', details = '{}' WHERE id = 3;
         UPDATE audit_log SET hash = NULL;",
    );
    {
        let c = rusqlite::Connection::open(&rewritten).unwrap();
        tubedock::store::audit::chain_unchained(&c).unwrap();
    }
    let (ok, doc) = verify(&rewritten, None);
    assert!(ok, "a recomputed chain is consistent by itself: {doc}");
    let (ok, doc) = verify(&rewritten, Some(&cp));
    assert!(!ok, "{doc}");
    assert_eq!(doc["checkpoint"]["chain_ok"], false, "{doc}");
    assert_eq!(doc["checkpoint"]["signature_ok"], true);

    // A checkpoint signed by another key than the one kept is refused with --expect-key.
    let other_key = "00".repeat(32);
    let out = Command::new(tubedock_bin())
        .args(["audit", "verify", "--db"])
        .arg(&db)
        .arg("--checkpoint")
        .arg(&cp)
        .args(["--expect-key", &other_key])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("not the expected"));

    // Rows at the end deleted: the checkpoint's row is gone.
    let cut = copy_db(&db, "cut.db");
    sql(
        &cut,
        &format!("DELETE FROM audit_log WHERE id >= {}", audit_rows(&db) - 1),
    );
    let (ok, doc) = verify(&cut, Some(&cp));
    assert!(!ok, "{doc}");
    assert!(
        doc["checkpoint"]["problem"]
            .as_str()
            .unwrap()
            .contains("deleted"),
        "{doc}"
    );

    // The checkpoint itself edited to match the rewrite: its signature no longer holds.
    let mut forged = checkpoint.clone();
    forged["statement"]["chain_hash"] = doc["last_hash"].clone();
    let forged_path = dir.path().join("forged.json");
    std::fs::write(&forged_path, forged.to_string()).unwrap();
    let (ok, doc) = verify(&rewritten, Some(&forged_path));
    assert!(!ok, "{doc}");
    assert_eq!(doc["checkpoint"]["signature_ok"], false, "{doc}");
}

// Finding 9: an admin token inserted straight into `api_tokens` of a stopped server's
// database worked after a restart. Now only tokens whose `token.create` row (with their hash)
// is in the chain are accepted: the planted one is refused 401, a real one still works.
#[tokio::test]
async fn a_planted_admin_token_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let db = database_of_a_run(dir.path()).await;
    let planted = "tdk_planted0000000000000000000000000000000000000000000000000000000000";
    sql(
        &db,
        &format!(
            "INSERT INTO api_tokens (name, role, token_hash, created_ms) VALUES ('backdoor', 'admin', '{}', 0)",
            tokens::hash_token(planted)
        ),
    );
    let server = tubedock::serve::start(&config(&db), false).await.unwrap();
    let real = server
        .store
        .with_conn(|c| Ok(tokens::create(c, "real-admin", Role::Admin).unwrap()))
        .unwrap();
    let (status, body) =
        common::http_auth(server.addr, "GET", "/api/v1/audit", None, planted).await;
    assert_eq!(status, 401, "the planted token is refused: {body}");
    let (status, body) = common::http_auth(server.addr, "GET", "/api/v1/audit", None, &real).await;
    assert_eq!(status, 200, "a token made by tubedock works: {body}");
    let vouched = server
        .store
        .with_conn(tubedock::store::audit::vouched_token_hashes)
        .unwrap();
    assert!(vouched.contains(&tokens::hash_token(&real)));
    assert!(!vouched.contains(&tokens::hash_token(planted)));
    server.shutdown().await.unwrap();
}

// Finding 9: a broken chain at start is audited (`audit.chain_broken`) and refused with one
// line naming the row, unless `allow_broken_audit`.
#[tokio::test]
async fn a_server_refuses_to_start_on_a_broken_chain_unless_told() {
    let dir = tempfile::tempdir().unwrap();
    let db = database_of_a_run(dir.path()).await;
    sql(&db, "UPDATE audit_log SET outcome = 'ok' WHERE id = 4");
    let err = match tubedock::serve::start(&config(&db), false).await {
        Ok(_) => panic!("a server started on a tampered audit log"),
        Err(e) => format!("{e:#}"),
    };
    assert!(
        err.contains("row 4") && err.contains("--allow-broken-audit") && !err.contains('\n'),
        "{err}"
    );
    let server = tubedock::serve::start(
        &ServeConfig {
            allow_broken_audit: true,
            ..config(&db)
        },
        false,
    )
    .await
    .unwrap();
    let target: Vec<String> = server
        .store
        .with_conn(|c| {
            let mut s = c.prepare(
                "SELECT target FROM audit_log WHERE action = 'audit.chain_broken' ORDER BY id",
            )?;
            let rows = s
                .query_map([], |r| r.get(0))?
                .collect::<Result<Vec<_>, _>>()?;
            Ok(rows)
        })
        .unwrap();
    assert_eq!(target, vec!["audit/4".to_string(), "audit/4".to_string()]);
    server.shutdown().await.unwrap();
}

// Finding 9: a database whose pages were damaged was served without a word. `PRAGMA
// quick_check` at start now refuses it with one line (unless `allow_damaged_db`).
#[tokio::test]
async fn a_damaged_database_is_refused_at_start() {
    let dir = tempfile::tempdir().unwrap();
    let db = database_of_a_run(dir.path()).await;
    let damaged = copy_db(&db, "damaged.db");
    let mut bytes = std::fs::read(&damaged).unwrap();
    let page = 4096;
    assert!(bytes.len() >= 8 * page, "{} bytes", bytes.len());
    // A page in the middle of the file overwritten with noise (not the header page).
    let at = (bytes.len() / 2) / page * page;
    for (i, b) in bytes[at..at + page].iter_mut().enumerate() {
        *b = (i * 7 + 13) as u8;
    }
    std::fs::write(&damaged, &bytes).unwrap();
    let err = match tubedock::serve::start(&config(&damaged), false).await {
        Ok(_) => panic!("a damaged database was served"),
        Err(e) => format!("{e:#}"),
    };
    assert!(
        err.contains("damaged") && err.contains("--allow-damaged-db") && !err.contains('\n'),
        "{err}"
    );
}

// Finding 9: the database was created world-readable (0644 under the usual umask 022). It is
// created owner-only now, and its -wal and -shm files follow.
#[tokio::test]
async fn the_database_is_created_owner_only() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
    // The CLI under an explicit umask 022 (the test cannot depend on its own umask).
    let cli_db = dir.path().join("cli.db");
    let status = Command::new("sh")
        .arg("-c")
        .arg(format!(
            "umask 022 && exec '{}' token create --role viewer --name v --db '{}'",
            tubedock_bin().display(),
            cli_db.display()
        ))
        .stdout(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(status.success());
    assert_eq!(mode(&cli_db), 0o600, "the database file");
    // A running server's database and its WAL files.
    let db = dir.path().join("serve.db");
    let server = tubedock::serve::start(&config(&db), false).await.unwrap();
    let wal = dir.path().join("serve.db-wal");
    let shm = dir.path().join("serve.db-shm");
    assert!(wal.exists() && shm.exists());
    for p in [&db, &wal, &shm] {
        assert_eq!(mode(p), 0o600, "{}", p.display());
    }
    server.shutdown().await.unwrap();
}

// Finding 10: any viewer could control or end another viewer's replay session, or watch it.
// Now the opener and admins may; another viewer is refused 403 (audited) on control, end and
// stream.
#[tokio::test]
async fn a_second_viewer_cannot_control_anothers_replay() {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::Message;
    let dir = tempfile::tempdir().unwrap();
    // A first run leaves recording 1 closed.
    let db = database_of_a_run(dir.path()).await;
    let server = tubedock::serve::start(&config(&db), false).await.unwrap();
    let make = |name: &str, role| {
        server
            .store
            .with_conn(|c| Ok(tokens::create(c, name, role).unwrap()))
            .unwrap()
    };
    let (alice, bob, admin) = (
        make("alice", Role::Viewer),
        make("bob", Role::Viewer),
        make("boss", Role::Admin),
    );
    let call = |method: &'static str, route: String, body: Option<Value>, token: String| async move {
        let body = body.map(|b| b.to_string());
        let (status, text) =
            common::http_auth(server.addr, method, &route, body.as_deref(), &token).await;
        (
            status,
            serde_json::from_str::<Value>(&text).unwrap_or(Value::Null),
        )
    };
    let (status, opened) = call(
        "POST",
        "/api/v1/recordings/1/replay".into(),
        None,
        alice.clone(),
    )
    .await;
    assert_eq!(status, 201, "{opened}");
    let control = opened["control_url"].as_str().unwrap().to_string();
    let pause = Some(json!({"action": "pause"}));

    let (status, body) = call("POST", control.clone(), pause.clone(), bob.clone()).await;
    assert_eq!(status, 403, "another viewer may not control it: {body}");
    assert!(body["error"]["message"].as_str().unwrap().contains("alice"));
    let (status, body) = call("DELETE", control.clone(), None, bob.clone()).await;
    assert_eq!(status, 403, "nor end it: {body}");

    // Nor stream it: the handshake succeeds, then a `forbidden` error and close 4403.
    let (mut ws, _) = tokio_tungstenite::connect_async(format!(
        "ws://{}{}",
        server.addr,
        opened["stream_url"].as_str().unwrap()
    ))
    .await
    .unwrap();
    ws.send(Message::Text(
        serde_json::to_string(&tubedock::protocol::ClientMessage::Auth {
            token: bob.to_string(),
        })
        .unwrap()
        .into(),
    ))
    .await
    .unwrap();
    let mut refused = false;
    let mut closed_with = None;
    while let Ok(Some(Ok(m))) = tokio::time::timeout(Duration::from_secs(10), ws.next()).await {
        match m {
            Message::Text(t) => {
                let v: Value = serde_json::from_str(&t).unwrap();
                assert_ne!(v["type"], "snapshot", "bob was streamed the session");
                refused |= v["error"]["code"] == "forbidden";
            }
            Message::Close(frame) => {
                closed_with = frame.map(|f| u16::from(f.code));
                break;
            }
            _ => {}
        }
    }
    assert!(refused && closed_with == Some(4403), "{closed_with:?}");

    // The opener and an admin may.
    let (status, body) = call("POST", control.clone(), pause.clone(), alice.clone()).await;
    assert_eq!(status, 200, "{body}");
    let (status, body) = call("POST", control.clone(), pause, admin.clone()).await;
    assert_eq!(status, 200, "{body}");
    // The refusals are audited under bob's name.
    let (_, audit) = call(
        "GET",
        "/api/v1/audit?actor=bob&limit=100".into(),
        None,
        admin.clone(),
    )
    .await;
    let actions: Vec<String> = audit["entries"]
        .as_array()
        .or(audit["rows"].as_array())
        .or(audit.as_array())
        .map(|a| {
            a.iter()
                .filter(|r| r["outcome"] == "403 forbidden")
                .map(|r| r["action"].as_str().unwrap_or("").to_string())
                .collect()
        })
        .unwrap_or_default();
    for a in ["replay.control", "replay.close", "replay.stream"] {
        assert!(actions.iter().any(|x| x == a), "{a} not audited: {audit}");
    }
    let (status, _) = call("DELETE", control, None, alice).await;
    assert_eq!(status, 200);
    server.shutdown().await.unwrap();
}

// ------------------------------------------------------------------ crafted recording

fn put_str(b: &mut Vec<u8>, s: &str) {
    b.extend_from_slice(&(s.len() as u32).to_le_bytes());
    b.extend_from_slice(s.as_bytes());
}

fn record(op: u8, body: &[u8]) -> Vec<u8> {
    let mut r = vec![op];
    r.extend_from_slice(&(body.len() as u64).to_le_bytes());
    r.extend_from_slice(body);
    r
}

/// A crafted MCAP file of a few KB: one zstd chunk whose records decompress to about
/// `uncompressed` bytes of tiny `/tubedock/job_event` messages (zstd turns the repeats into a
/// few bytes per 128 KiB block), and no summary, so it is indexed by a scan and read again by
/// the timeline pass. Before the fix every message of it was kept several times over.
fn crafted_recording(path: &Path, uncompressed: usize) -> usize {
    let mut out = mcap::MAGIC.to_vec();
    let mut header = Vec::new();
    put_str(&mut header, "tubedock");
    put_str(&mut header, "crafted");
    out.extend(record(0x01, &header));
    // Inside the chunk: the channel, then the same small message over and over.
    let mut records = Vec::new();
    let mut channel = Vec::new();
    channel.extend_from_slice(&1u16.to_le_bytes());
    channel.extend_from_slice(&0u16.to_le_bytes());
    put_str(&mut channel, "/tubedock/job_event");
    put_str(&mut channel, "json");
    channel.extend_from_slice(&0u32.to_le_bytes());
    records.extend(record(0x04, &channel));
    let payload = br#"{"type":"job_event","job_id":1,"state":"running","phase":"p","message":"m"}"#;
    let mut message = Vec::new();
    message.extend_from_slice(&1u16.to_le_bytes());
    message.extend_from_slice(&0u32.to_le_bytes());
    message.extend_from_slice(&1_000_000_000_000u64.to_le_bytes());
    message.extend_from_slice(&1_000_000_000_000u64.to_le_bytes());
    message.extend_from_slice(payload);
    let message = record(0x05, &message);
    while records.len() + message.len() <= uncompressed {
        records.extend_from_slice(&message);
    }
    let compressed = zstd::bulk::compress(&records, 19).unwrap();
    let mut chunk = Vec::new();
    chunk.extend_from_slice(&1_000_000_000_000u64.to_le_bytes());
    chunk.extend_from_slice(&1_000_000_000_000u64.to_le_bytes());
    chunk.extend_from_slice(&(records.len() as u64).to_le_bytes());
    chunk.extend_from_slice(&crc32fast::hash(&records).to_le_bytes());
    put_str(&mut chunk, "zstd");
    chunk.extend_from_slice(&(compressed.len() as u64).to_le_bytes());
    chunk.extend_from_slice(&compressed);
    out.extend(record(0x06, &chunk));
    out.extend(record(0x0F, &0u32.to_le_bytes()));
    let mut footer = Vec::new();
    footer.extend_from_slice(&0u64.to_le_bytes());
    footer.extend_from_slice(&0u64.to_le_bytes());
    footer.extend_from_slice(&0u32.to_le_bytes());
    out.extend(record(0x02, &footer));
    out.extend_from_slice(mcap::MAGIC);
    std::fs::write(path, &out).unwrap();
    out.len()
}

fn status_kb(pid: u32, key: &str) -> u64 {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    text.lines()
        .find_map(|l| l.strip_prefix(key))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .unwrap_or(0)
}

/// The most a replay of any file may hold beyond its base (the scenario's cell), by the
/// reader's chunk bound: the decompressed chunk and its decoded messages, each at most
/// `ReadLimits::max_chunk_bytes`.
const REPLAY_PEAK_BOUND_MB: u64 = 200;

// Finding 10: "a crafted 2 KB recording drives `tubedock replay` to 617 MB". The file below
// (about 3 KB: one chunk of 24 MiB of tiny job events) is replayed by the real binary; the
// process's peak RSS (VmHWM) after indexing, the timeline pass and playing it to the end stays
// under the stated bound.
#[tokio::test]
async fn a_crafted_recording_keeps_replay_memory_bounded() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("crafted.mcap");
    let size = crafted_recording(&file, 24 << 20);
    assert!(size < 8 << 10, "the crafted file is small ({size} bytes)");
    let mut child = Command::new(tubedock_bin())
        .args(["replay", "--addr", "127.0.0.1:0", "--paused"])
        .arg(&file)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let pid = child.id();
    let stdout = child.stdout.take().unwrap();
    let (tx, lines) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stdout)
            .lines()
            .map_while(Result::ok)
        {
            let _ = tx.send(line);
        }
    });
    let deadline = Instant::now() + Duration::from_secs(60);
    let (addr, token) = loop {
        let Ok(line) = lines.recv_timeout(deadline.saturating_duration_since(Instant::now()))
        else {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "tubedock replay did not start (peak {} kB)",
                status_kb(pid, "VmHWM:")
            );
        };
        if let Some(rest) = line.split("http://").nth(1) {
            let addr: std::net::SocketAddr = rest.split('/').next().unwrap().parse().unwrap();
            let token = rest
                .split("#token=")
                .nth(1)
                .unwrap()
                .split(' ')
                .next()
                .unwrap();
            break (addr, token.to_string());
        }
    };
    // Wait for the timeline pass, then play to the end.
    let mut status = Value::Null;
    while Instant::now() < deadline {
        let (_, text) = common::http_auth(addr, "GET", "/api/v1/replay", None, &token).await;
        status = serde_json::from_str(&text).unwrap_or(Value::Null);
        if !status["jobs"].is_null() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let (code, _) = common::http_auth(
        addr,
        "POST",
        "/api/v1/replay",
        Some(r#"{"action":"speed","speed":10}"#),
        &token,
    )
    .await;
    assert_eq!(code, 200);
    common::http_auth(
        addr,
        "POST",
        "/api/v1/replay",
        Some(r#"{"action":"play"}"#),
        &token,
    )
    .await;
    while Instant::now() < deadline {
        let (_, text) = common::http_auth(addr, "GET", "/api/v1/replay", None, &token).await;
        status = serde_json::from_str(&text).unwrap_or(Value::Null);
        if status["ended"] == true {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let peak_kb = status_kb(pid, "VmHWM:");
    let _ = child.kill();
    let _ = child.wait();
    eprintln!(
        "crafted {size}-byte recording: tubedock replay peak RSS {} MB (ended {}, damage {})",
        peak_kb / 1024,
        status["ended"],
        status["damage"]
    );
    assert!(
        peak_kb / 1024 < REPLAY_PEAK_BOUND_MB,
        "peak RSS {} MB over the bound of {REPLAY_PEAK_BOUND_MB} MB",
        peak_kb / 1024
    );
    assert_eq!(status["ended"], true, "{status}");
}
