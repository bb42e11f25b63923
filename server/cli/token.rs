//! `tubedock token create|list|revoke`: API tokens in the database (the token is printed once;
//! only its hash is stored). Every change is audited with the actor `cli`.

use std::path::PathBuf;

use tubedock::store::Store;
use tubedock::store::audit::{self, Actor, AuditEntry};
use tubedock::store::tokens::{self, Role};

#[derive(Debug, clap::Subcommand)]
pub enum TokenCommand {
    /// Create a token and print it (once).
    Create {
        #[arg(long, value_enum)]
        role: Role,
        /// A name for who or what uses it (letters, digits, '-', '_', '.').
        #[arg(long)]
        name: String,
        #[command(flatten)]
        db: DbArg,
        #[arg(long)]
        json: bool,
    },
    /// List tokens (names, roles, dates; never the tokens).
    List {
        #[command(flatten)]
        db: DbArg,
        #[arg(long)]
        json: bool,
    },
    /// Revoke a token by name.
    Revoke {
        name: String,
        #[command(flatten)]
        db: DbArg,
    },
}

#[derive(Debug, clap::Args)]
pub struct DbArg {
    /// The server's database [default: ./tubedock.db].
    #[arg(long, env = "TUBEDOCK_DB", default_value = "tubedock.db")]
    pub db: PathBuf,
}

fn audit_cli(
    store: &Store,
    action: &str,
    target: &str,
    details: serde_json::Value,
) -> anyhow::Result<()> {
    store.with_conn(|c| {
        audit::record(
            c,
            &AuditEntry {
                actor: &Actor::cli(),
                action,
                target: Some(target),
                outcome: "ok",
                details,
            },
        )
    })?;
    Ok(())
}

pub fn run(cmd: TokenCommand) -> anyhow::Result<()> {
    match cmd {
        TokenCommand::Create {
            role,
            name,
            db,
            json,
        } => {
            let store = Store::open(&db.db)?;
            // The token and its `token.create` row (with the token's hash, which vouches for
            // it in the audit chain) are written in one transaction.
            let token = store.with_conn(|c| Ok(tokens::create(c, &name, role)))?;
            let token = token?;
            if json {
                println!(
                    "{}",
                    serde_json::json!({"name": name, "role": role.as_str(), "token": token})
                );
            } else {
                println!(
                    "created {} token {name:?} (shown once, keep it safe):\n{token}",
                    role.as_str()
                );
            }
        }
        TokenCommand::List { db, json } => {
            let store = Store::open(&db.db)?;
            let rows = store.with_conn(tokens::list)?;
            if json {
                println!("{}", serde_json::to_string(&rows)?);
            } else {
                for r in rows {
                    println!(
                        "{:<24} {:<9} created {}{}{}",
                        r.name,
                        r.role.as_str(),
                        r.created,
                        r.last_used
                            .map(|t| format!(", last used {t}"))
                            .unwrap_or_default(),
                        r.revoked
                            .map(|t| format!(", REVOKED {t}"))
                            .unwrap_or_default()
                    );
                }
            }
        }
        TokenCommand::Revoke { name, db } => {
            let store = Store::open(&db.db)?;
            store.with_conn(|c| Ok(tokens::revoke(c, &name)))??;
            audit_cli(
                &store,
                "token.revoke",
                &format!("token/{name}"),
                serde_json::json!({}),
            )?;
            println!("revoked token {name:?}");
        }
    }
    Ok(())
}
