//! Bad input to `tubedock serve` gives one clear line on stderr and a non-zero exit, never a
//! panic or a backtrace.

use assert_cmd::Command;

fn serve(args: &[&str], dir: &tempfile::TempDir) -> (bool, String) {
    let out = Command::cargo_bin("tubedock")
        .unwrap()
        .current_dir(dir.path())
        .env_remove("TUBEDOCK_ADDR")
        .env_remove("TUBEDOCK_DB")
        .env_remove("TUBEDOCK_CONFIG")
        .env("RUST_LOG", "info")
        .arg("serve")
        .args(args)
        .timeout(std::time::Duration::from_secs(20))
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

fn assert_one_error_line(stderr: &str, needle: &str) {
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(
        lines.len(),
        1,
        "expected one line on stderr, got:\n{stderr}"
    );
    assert!(lines[0].starts_with("error: "), "{stderr}");
    assert!(
        lines[0].contains(needle),
        "expected {needle:?} in: {stderr}"
    );
    assert!(
        !stderr.contains("panicked") && !stderr.contains("backtrace"),
        "{stderr}"
    );
}

#[test]
fn invalid_toml_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("c.toml"), "addr = \n").unwrap();
    let (ok, err) = serve(&["--config", "c.toml"], &dir);
    assert!(!ok);
    assert_one_error_line(&err, "c.toml");
}

#[test]
fn unknown_config_key_is_named() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("c.toml"), "adress = \"127.0.0.1:1\"\n").unwrap();
    let (ok, err) = serve(&["--config", "c.toml"], &dir);
    assert!(!ok);
    assert_one_error_line(&err, "adress");
}

#[test]
fn missing_config_file_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, err) = serve(&["--config", "nope.toml"], &dir);
    assert!(!ok);
    assert_one_error_line(&err, "nope.toml");
}

#[test]
fn bad_address_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, err) = serve(&["--addr", "nowhere"], &dir);
    assert!(!ok);
    assert_one_error_line(&err, "nowhere");
}

#[test]
fn port_in_use_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    let (ok, err) = serve(&["--addr", &addr, "--db", "t.db"], &dir);
    assert!(!ok);
    assert_one_error_line(&err, "in use");
    assert!(
        !dir.path().join("t.db").exists(),
        "nothing is half-applied: no database created"
    );
}

#[test]
fn database_in_missing_folder_is_not_writable() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, err) = serve(&["--addr", "127.0.0.1:0", "--db", "no/such/dir/t.db"], &dir);
    assert!(!ok);
    assert_one_error_line(&err, "not writable");
}

#[test]
fn database_path_that_is_a_folder_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("adir")).unwrap();
    let (ok, err) = serve(&["--addr", "127.0.0.1:0", "--db", "adir"], &dir);
    assert!(!ok);
    assert_one_error_line(&err, "adir");
}

#[test]
fn non_sqlite_file_is_not_a_tubedock_database() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("junk.db"), vec![0x42u8; 8192]).unwrap();
    let (ok, err) = serve(&["--addr", "127.0.0.1:0", "--db", "junk.db"], &dir);
    assert!(!ok);
    assert_one_error_line(&err, "not a tubedock database");
}

#[test]
fn foreign_sqlite_file_is_not_a_tubedock_database() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("other.db");
    let conn = rusqlite::Connection::open(&path).unwrap();
    conn.execute_batch("CREATE TABLE invoices (id INTEGER PRIMARY KEY);")
        .unwrap();
    drop(conn);
    let (ok, err) = serve(&["--addr", "127.0.0.1:0", "--db", "other.db"], &dir);
    assert!(!ok);
    assert_one_error_line(&err, "not a tubedock database");
    let conn = rusqlite::Connection::open(&path).unwrap();
    let n: i64 = conn
        .query_row(
            "SELECT count(*) FROM sqlite_master WHERE name = 'jobs'",
            [],
            |r| r.get(0),
        )
        .unwrap();
    assert_eq!(n, 0, "the foreign database was not migrated");
}

#[test]
fn newer_schema_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("new.db");
    tubedock::store::Store::open(&path)
        .unwrap()
        .close()
        .unwrap();
    let conn = rusqlite::Connection::open(&path).unwrap();
    conn.execute_batch("PRAGMA user_version = 999;").unwrap();
    drop(conn);
    let (ok, err) = serve(&["--addr", "127.0.0.1:0", "--db", "new.db"], &dir);
    assert!(!ok);
    assert_one_error_line(&err, "schema version 999");
}

#[test]
fn help_explains_every_option() {
    let out = Command::cargo_bin("tubedock")
        .unwrap()
        .args(["serve", "--help"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let help = String::from_utf8_lossy(&out.stdout);
    for opt in [
        "--addr",
        "--db",
        "--config",
        "TUBEDOCK_ADDR",
        "TUBEDOCK_DB",
        "precedence",
    ] {
        assert!(help.contains(opt), "serve --help lacks {opt}:\n{help}");
    }
}
