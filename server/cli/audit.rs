//! `tubedock audit checkpoint|verify`: the tamper-evident audit log from the command line
//! (the chain, its checks and the checkpoint format live in `tubedock::store::audit`).
//!
//! Both open the database read-only and change nothing in it, so they can be run on a copy.
//! `checkpoint` signs a statement of the chain as it is (Ed25519; the key file is created on
//! first use, owner-only) for keeping off the machine; `verify` walks the chain, names the
//! first row deleted, changed or inserted, and with `--checkpoint` checks the chain still has
//! the checkpoint's hash at its row. Human text by default, one JSON document with `--json`;
//! a broken chain or a checkpoint that does not hold exits non-zero.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use rusqlite::{Connection, OpenFlags};
use serde_json::{Value, json};

use tubedock::store::APPLICATION_ID;
use tubedock::store::audit::{self, ChainReport, Checkpoint};

#[derive(Debug, clap::Subcommand)]
pub enum AuditCommand {
    /// Sign a statement of the audit chain as it is now (database, last row, its chain hash,
    /// row count, time) to keep off the machine; prints it, or writes it to --out.
    Checkpoint {
        /// The server's database [default: ./tubedock.db].
        #[arg(long, env = "TUBEDOCK_DB", default_value = "tubedock.db")]
        db: PathBuf,
        /// The Ed25519 signing key (created on first use, owner-only) [default: the database's
        /// path with `.audit-key` appended].
        #[arg(long, value_name = "FILE")]
        key: Option<PathBuf>,
        /// Write the checkpoint here instead of printing it.
        #[arg(long, value_name = "FILE")]
        out: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Recompute the audit chain and name the first row deleted, changed or inserted; with
    /// --checkpoint, also check the chain at the checkpoint's row and its signature. Exits
    /// non-zero when anything does not hold.
    Verify {
        /// The server's database [default: ./tubedock.db].
        #[arg(long, env = "TUBEDOCK_DB", default_value = "tubedock.db")]
        db: PathBuf,
        /// A checkpoint written by `tubedock audit checkpoint`.
        #[arg(long, value_name = "FILE")]
        checkpoint: Option<PathBuf>,
        /// Refuse a checkpoint not signed by this public key (hex, as `checkpoint` printed it).
        #[arg(long, value_name = "HEX")]
        expect_key: Option<String>,
        #[arg(long)]
        json: bool,
    },
}

pub fn run(cmd: AuditCommand) -> anyhow::Result<()> {
    match cmd {
        AuditCommand::Checkpoint { db, key, out, json } => checkpoint(&db, key, out, json),
        AuditCommand::Verify {
            db,
            checkpoint,
            expect_key,
            json,
        } => verify(&db, checkpoint.as_deref(), expect_key.as_deref(), json),
    }
}

/// Opens the database read-only, checking it is tubedock's and has the chain (schema 3+).
fn open_read_only(db: &Path) -> anyhow::Result<Connection> {
    if !db.is_file() {
        anyhow::bail!("database {} does not exist", db.display());
    }
    let conn = Connection::open_with_flags(
        db,
        OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
    )
    .with_context(|| format!("cannot open database {}", db.display()))?;
    conn.busy_timeout(std::time::Duration::from_secs(5))?;
    let app_id: i32 = conn
        .query_row("PRAGMA application_id", [], |r| r.get(0))
        .map_err(|e| anyhow::anyhow!("{} is not a tubedock database ({e})", db.display()))?;
    if app_id != APPLICATION_ID {
        anyhow::bail!(
            "{} is not a tubedock database (application id {app_id:#x})",
            db.display()
        );
    }
    let version: i64 = conn.query_row("PRAGMA user_version", [], |r| r.get(0))?;
    if version < 3 {
        anyhow::bail!(
            "database {} has schema version {version}: its audit log is not chained yet (start `tubedock serve` on it once to migrate)",
            db.display()
        );
    }
    Ok(conn)
}

fn default_key_path(db: &Path) -> PathBuf {
    let mut name = db.as_os_str().to_owned();
    name.push(".audit-key");
    PathBuf::from(name)
}

/// Reads the 32-byte seed from `path` (64 hex digits), or creates it (owner-only) from the
/// operating system's random bytes; says whether it was created.
fn load_or_create_key(path: &Path) -> anyhow::Result<([u8; 32], bool)> {
    match std::fs::read_to_string(path) {
        Ok(text) => {
            let seed = audit::unhex32(text.trim()).with_context(|| {
                format!(
                    "signing key {} is not 64 hex digits (an Ed25519 seed written by `tubedock audit checkpoint`)",
                    path.display()
                )
            })?;
            #[cfg(unix)]
            {
                use std::os::unix::fs::PermissionsExt;
                let mode = std::fs::metadata(path)?.permissions().mode();
                if mode & 0o077 != 0 {
                    anyhow::bail!(
                        "signing key {} can be read by other users (mode {:o}): `chmod 600` it, or it cannot vouch for anything",
                        path.display(),
                        mode & 0o777
                    );
                }
            }
            Ok((seed, false))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            let mut seed = [0u8; 32];
            use std::io::Read;
            std::fs::File::open("/dev/urandom")
                .and_then(|mut f| f.read_exact(&mut seed))
                .context("cannot read random bytes for the signing key")?;
            let mut options = std::fs::OpenOptions::new();
            options.write(true).create_new(true);
            #[cfg(unix)]
            std::os::unix::fs::OpenOptionsExt::mode(&mut options, 0o600);
            let mut f = options
                .open(path)
                .with_context(|| format!("cannot create signing key {}", path.display()))?;
            writeln!(f, "{}", audit::hex(&seed))?;
            f.sync_all()?;
            Ok((seed, true))
        }
        Err(e) => Err(e).with_context(|| format!("cannot read signing key {}", path.display())),
    }
}

fn checkpoint(
    db: &Path,
    key: Option<PathBuf>,
    out: Option<PathBuf>,
    json: bool,
) -> anyhow::Result<()> {
    let conn = open_read_only(db)?;
    let key_path = key.unwrap_or_else(|| default_key_path(db));
    let (seed, created) = load_or_create_key(&key_path)?;
    let public_key = audit::public_key_of(&seed)?;
    if created {
        eprintln!(
            "created signing key {} (owner-only); its public key, to keep off this machine: {public_key}",
            key_path.display()
        );
    }
    let cp = audit::make_checkpoint(&conn, &seed)
        .with_context(|| format!("cannot checkpoint {}", db.display()))?;
    let text = serde_json::to_string_pretty(&cp)?;
    match &out {
        Some(path) => {
            std::fs::write(path, format!("{text}\n"))
                .with_context(|| format!("cannot write {}", path.display()))?;
            if json {
                println!("{}", serde_json::to_string(&cp)?);
            } else {
                println!(
                    "checkpoint of {}: row {} of {} rows, chain hash {}, at {}; signed by {}; written to {}",
                    db.display(),
                    cp.statement.row_id,
                    cp.statement.row_count,
                    cp.statement.chain_hash,
                    cp.time,
                    cp.public_key,
                    path.display()
                );
            }
        }
        None if json => println!("{}", serde_json::to_string(&cp)?),
        None => println!("{text}"),
    }
    Ok(())
}

fn problem_json(p: &audit::Problem) -> Value {
    json!({"kind": p.kind, "row": p.row, "found_at": p.found_at, "message": p.message})
}

fn verify(
    db: &Path,
    checkpoint: Option<&Path>,
    expect_key: Option<&str>,
    json: bool,
) -> anyhow::Result<()> {
    let cp: Option<Checkpoint> = match checkpoint {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read checkpoint {}", path.display()))?;
            Some(serde_json::from_str(&text).map_err(|e| {
                anyhow::anyhow!(
                    "checkpoint {} is not a tubedock audit checkpoint: {e}",
                    path.display()
                )
            })?)
        }
        None => None,
    };
    let conn = open_read_only(db)?;
    let report: ChainReport =
        audit::verify_chain(&conn, cp.as_ref().map(|c| c.statement.row_id))
            .with_context(|| format!("cannot read the audit log of {}", db.display()))?;
    let mut failures: Vec<String> = Vec::new();
    if let Some(p) = report.first_problem() {
        failures.push(p.message.clone());
    }
    let cp_doc = cp.as_ref().map(|cp| {
        let mut check = audit::check_checkpoint(cp, &report);
        if let Some(expected) = expect_key
            && !expected.trim().eq_ignore_ascii_case(&cp.public_key)
        {
            check.signature_ok = false;
            check.problem = Some(format!(
                "the checkpoint is signed by key {}, not the expected {}",
                cp.public_key,
                expected.trim()
            ));
        }
        if let Some(p) = &check.problem {
            failures.push(format!("checkpoint: {p}"));
        }
        json!({
            "file": checkpoint.map(|p| p.display().to_string()),
            "row_id": cp.statement.row_id, "row_count": cp.statement.row_count,
            "chain_hash": cp.statement.chain_hash, "time": cp.time,
            "public_key": cp.public_key,
            "signature_ok": check.signature_ok, "same_database": check.same_database,
            "chain_ok": check.chain_ok, "problem": check.problem,
        })
    });
    let doc = json!({
        "db": db.display().to_string(),
        "ok": failures.is_empty(),
        "rows": report.rows,
        "last_id": report.last_id,
        "last_hash": report.last_hash,
        "first_hash": report.first_hash,
        "intact": report.is_intact(),
        "intact_through": report.intact_through,
        "first_problem": report.first_problem().map(problem_json),
        "problems": report.problems.iter().map(problem_json).collect::<Vec<_>>(),
        "problem_count": report.problem_count,
        "checkpoint": cp_doc,
    });
    if json {
        println!("{doc}");
    } else {
        print_human(&doc, &report);
    }
    match failures.first() {
        None => Ok(()),
        Some(first) => Err(anyhow::anyhow!(
            "audit log of {} does not verify: {first}",
            db.display()
        )),
    }
}

fn print_human(doc: &Value, report: &ChainReport) {
    let db = doc["db"].as_str().unwrap_or("");
    if report.is_intact() {
        println!(
            "audit log of {db}: {} rows, chain intact (last row {}, hash {})",
            report.rows,
            report.last_id,
            report.last_hash.as_deref().unwrap_or("-")
        );
    } else {
        let intact = match report.intact_through {
            0 => "no row is intact".to_string(),
            1 => "row 1 is intact".to_string(),
            n => format!("rows 1 to {n} are intact"),
        };
        println!(
            "audit log of {db}: {} rows, chain BROKEN ({} problem(s); {intact})",
            report.rows, report.problem_count
        );
        for p in report.problems.iter().take(10) {
            println!("  {}", p.message);
        }
        if report.problem_count > 10 {
            println!("  ... and {} more", report.problem_count - 10);
        }
    }
    if let Some(cp) = doc["checkpoint"].as_object() {
        let verdict = match cp["problem"].as_str() {
            None => "holds (signature ok, same chain hash)".to_string(),
            Some(p) => format!("DOES NOT HOLD: {p}"),
        };
        println!(
            "checkpoint {} (row {}, {}, key {}): {verdict}",
            cp["file"].as_str().unwrap_or(""),
            cp["row_id"],
            cp["time"].as_str().unwrap_or(""),
            cp["public_key"].as_str().unwrap_or("")
        );
    }
}
