//! The house's directions, read from the source (issue 20): which module may use which, no
//! import circle between files, and no hand-built wire message outside `server/protocol/`.
//!
//! What is read: every `use` declaration (brace groups expanded; `crate::`, `super::`,
//! `self::` and, in the binary's files, `tubedock::`) and every `crate::a::b` path written in
//! code, resolved to the file that defines the longest prefix. Test modules count for the
//! directions (a test that needs the simulator does not belong in the engine) but not for
//! circles (a test may build what it tests from the layers above) nor for the wire-message
//! rule (tests build malformed messages on purpose).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("server")
}

/// Every `.rs` file under `server/`, relative to it.
fn files() -> Vec<PathBuf> {
    fn walk(dir: &Path, base: &Path, out: &mut Vec<PathBuf>) {
        let mut entries: Vec<_> = std::fs::read_dir(dir).unwrap().flatten().collect();
        entries.sort_by_key(|e| e.path());
        for e in entries {
            let p = e.path();
            if p.is_dir() {
                walk(&p, base, out);
            } else if p.extension().is_some_and(|x| x == "rs") {
                out.push(p.strip_prefix(base).unwrap().to_path_buf());
            }
        }
    }
    let mut out = Vec::new();
    walk(&root(), &root(), &mut out);
    out
}

/// The module path of a file: `engine/vision/mod.rs` → `[engine, vision]`.
fn module_of(file: &Path) -> Vec<String> {
    let mut segs: Vec<String> = file
        .iter()
        .map(|s| s.to_string_lossy().trim_end_matches(".rs").to_string())
        .collect();
    if segs
        .last()
        .is_some_and(|s| s == "mod" || s == "lib" || s == "main")
    {
        segs.pop();
    }
    segs
}

/// The file that defines the longest prefix of `path` (a module path from the root).
fn resolve(path: &[String], known: &BTreeSet<PathBuf>) -> Option<PathBuf> {
    for k in (1..=path.len()).rev() {
        let stem = path[..k].join("/");
        for candidate in [format!("{stem}.rs"), format!("{stem}/mod.rs")] {
            let p = PathBuf::from(candidate);
            if known.contains(&p) {
                return Some(p);
            }
        }
    }
    None
}

/// Strips comments (line and block) and string literals' contents, keeping line structure.
fn code_only(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let b: Vec<char> = text.chars().collect();
    let mut i = 0;
    while i < b.len() {
        if b[i] == '/' && b.get(i + 1) == Some(&'/') {
            while i < b.len() && b[i] != '\n' {
                i += 1;
            }
        } else if b[i] == '/' && b.get(i + 1) == Some(&'*') {
            i += 2;
            while i + 1 < b.len() && !(b[i] == '*' && b[i + 1] == '/') {
                if b[i] == '\n' {
                    out.push('\n');
                }
                i += 1;
            }
            i += 2;
        } else if b[i] == '"' {
            out.push('"');
            i += 1;
            while i < b.len() && b[i] != '"' {
                if b[i] == '\\' {
                    i += 1;
                }
                if i < b.len() && b[i] == '\n' {
                    out.push('\n');
                }
                i += 1;
            }
            out.push('"');
            i += 1;
        } else if b[i] == '\'' && b.get(i + 2) == Some(&'\'') {
            out.push_str("' '");
            i += 3;
        } else {
            out.push(b[i]);
            i += 1;
        }
    }
    out
}

/// Expands a use tree (`a::{b, c::{d, e}}`) into paths.
fn expand(tree: &str) -> Vec<String> {
    let tree = tree.trim();
    let Some(open) = tree.find('{') else {
        let t = tree.split(" as ").next().unwrap_or("").trim();
        return if t.is_empty() {
            vec![]
        } else {
            vec![t.to_string()]
        };
    };
    let prefix = &tree[..open];
    let inner = &tree[open + 1..tree.rfind('}').unwrap_or(tree.len())];
    let mut parts = Vec::new();
    let (mut depth, mut start) = (0, 0);
    for (i, c) in inner.char_indices() {
        match c {
            '{' => depth += 1,
            '}' => depth -= 1,
            ',' if depth == 0 => {
                parts.push(&inner[start..i]);
                start = i + 1;
            }
            _ => {}
        }
    }
    parts.push(&inner[start..]);
    parts
        .into_iter()
        .flat_map(expand)
        .map(|p| {
            if p == "self" {
                prefix.trim_end_matches("::").to_string()
            } else {
                format!("{prefix}{p}")
            }
        })
        .collect()
}

/// A path as written in `file`, as a module path from the root (`None`: another crate).
fn absolute(path: &str, file: &Path, in_binary: bool) -> Option<Vec<String>> {
    let segs: Vec<String> = path.split("::").map(|s| s.trim().to_string()).collect();
    let here = module_of(file);
    let (base, rest): (Vec<String>, &[String]) = match segs.first()?.as_str() {
        "crate" => (Vec::new(), &segs[1..]),
        "tubedock" if in_binary => (Vec::new(), &segs[1..]),
        "self" => (here, &segs[1..]),
        "super" => {
            let mut base = here;
            let mut n = 0;
            while segs.get(n).is_some_and(|s| s == "super") {
                base.pop();
                n += 1;
            }
            (base, &segs[n..])
        }
        _ => return None,
    };
    let mut out = base;
    out.extend(rest.iter().cloned());
    Some(out)
}

struct Source {
    file: PathBuf,
    /// Code without comments and strings' contents.
    code: String,
    /// The same without its tests (what the file needs to build, not to be tested).
    code_without_tests: String,
}

fn sources() -> Vec<Source> {
    files()
        .into_iter()
        .map(|file| {
            let raw = std::fs::read_to_string(root().join(&file)).unwrap();
            let cut = |t: &str| {
                t.find("#[cfg(test)]")
                    .map_or(t.to_string(), |i| t[..i].to_string())
            };
            let test_file = file.file_name().is_some_and(|n| n == "tests.rs");
            let code = code_only(&raw);
            Source {
                code_without_tests: if test_file { String::new() } else { cut(&code) },
                code,
                file,
            }
        })
        .collect()
}

/// Every file `source` takes something from (resolved), with the paths that say so.
fn imports(
    source: &Source,
    known: &BTreeSet<PathBuf>,
    with_tests: bool,
) -> BTreeMap<PathBuf, BTreeSet<String>> {
    let in_binary = source.file.starts_with("cli") || source.file == Path::new("main.rs");
    let mut paths = Vec::new();
    let code = if with_tests {
        &source.code
    } else {
        &source.code_without_tests
    };
    // `use` declarations, possibly over several lines.
    let mut rest = code.as_str();
    while let Some(i) = rest.find("use ") {
        let before = rest[..i].chars().last();
        let after = &rest[i + 4..];
        if before.is_none_or(|c| !c.is_alphanumeric() && c != '_')
            && let Some(end) = after.find(';')
        {
            let tree: String = after[..end]
                .split_whitespace()
                .collect::<Vec<_>>()
                .join(" ");
            if !tree.contains('(') && !tree.contains('=') {
                paths.extend(expand(&tree));
            }
        }
        rest = after;
    }
    // `crate::a::b`, `super::a::b`, `self::a::b` (and `tubedock::a` in the binary) written in
    // code.
    for anchor in ["crate::", "super::", "self::", "tubedock::"] {
        let mut rest = code.as_str();
        while let Some(i) = rest.find(anchor) {
            let before = rest[..i].chars().last();
            let tail: String = rest[i..]
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_' || *c == ':')
                .collect();
            // Not the inner part of a longer path (`super::super::x`, `a::crate::x`).
            if before.is_none_or(|c| !c.is_alphanumeric() && c != '_' && c != ':') {
                paths.push(tail.trim_end_matches(':').to_string());
            }
            rest = &rest[i + anchor.len()..];
        }
    }
    let mut out: BTreeMap<PathBuf, BTreeSet<String>> = BTreeMap::new();
    for p in paths {
        if let Some(abs) = absolute(&p, &source.file, in_binary)
            && let Some(target) = resolve(&abs, known)
            && target != source.file
        {
            out.entry(target).or_default().insert(p);
        }
    }
    out
}

/// The top-level module a file belongs to (`serve` for serve.rs, `cli` for the binary's).
fn top(file: &Path) -> String {
    let m = module_of(file);
    m.first().cloned().unwrap_or_else(|| "root".into())
}

#[test]
fn dependencies_point_one_way() {
    let sources = sources();
    let known: BTreeSet<PathBuf> = sources.iter().map(|s| s.file.clone()).collect();
    // (module, modules it must not use).
    let rules: &[(&str, &[&str])] = &[
        (
            "engine",
            &[
                "protocol", "docking", "api", "record", "store", "sim", "drivers", "serve", "cli",
                "tools", "hub", "net", "config", "setup",
            ],
        ),
        (
            "protocol",
            &[
                "docking", "api", "record", "store", "sim", "drivers", "serve", "cli", "tools",
                "hub", "net", "config", "setup",
            ],
        ),
        ("docking", &["api", "record", "sim", "serve", "cli"]),
        ("record", &["api"]),
        ("store", &["docking", "api", "record"]),
        ("api", &["sim"]),
    ];
    let mut broken = Vec::new();
    for s in &sources {
        let from = top(&s.file);
        let Some((_, forbidden)) = rules.iter().find(|(m, _)| *m == from) else {
            continue;
        };
        for (target, how) in imports(s, &known, true) {
            let to = top(&target);
            if forbidden.contains(&to.as_str()) {
                broken.push(format!(
                    "{} ({from}) uses {} ({to}): {}",
                    s.file.display(),
                    target.display(),
                    how.into_iter().collect::<Vec<_>>().join(", ")
                ));
            }
        }
    }
    assert!(
        broken.is_empty(),
        "directions broken:\n{}",
        broken.join("\n")
    );
}

#[test]
fn no_import_circle_between_files() {
    let sources = sources();
    let known: BTreeSet<PathBuf> = sources.iter().map(|s| s.file.clone()).collect();
    let graph: BTreeMap<PathBuf, BTreeSet<PathBuf>> = sources
        .iter()
        .map(|s| {
            // A module's file and its own submodules are one place (`mod.rs` declares them).
            let own = module_of(&s.file);
            let targets = imports(s, &known, false)
                .into_keys()
                .filter(|t| {
                    let m = module_of(t);
                    !(s.file.ends_with("mod.rs") || s.file.ends_with("lib.rs"))
                        || !m.starts_with(&own)
                })
                .collect();
            (s.file.clone(), targets)
        })
        .collect();
    // Tarjan's strongly connected components.
    struct State<'a> {
        graph: &'a BTreeMap<PathBuf, BTreeSet<PathBuf>>,
        index: BTreeMap<&'a PathBuf, usize>,
        low: BTreeMap<&'a PathBuf, usize>,
        stack: Vec<&'a PathBuf>,
        on_stack: BTreeSet<&'a PathBuf>,
        next: usize,
        circles: Vec<Vec<&'a PathBuf>>,
    }
    fn visit<'a>(s: &mut State<'a>, v: &'a PathBuf) {
        s.index.insert(v, s.next);
        s.low.insert(v, s.next);
        s.next += 1;
        s.stack.push(v);
        s.on_stack.insert(v);
        for w in s.graph.get(v).into_iter().flatten() {
            let Some((w, _)) = s.graph.get_key_value(w) else {
                continue;
            };
            if !s.index.contains_key(w) {
                visit(s, w);
                let lw = s.low[w];
                let lv = s.low[v];
                s.low.insert(v, lv.min(lw));
            } else if s.on_stack.contains(w) {
                let iw = s.index[w];
                let lv = s.low[v];
                s.low.insert(v, lv.min(iw));
            }
        }
        if s.low[v] == s.index[v] {
            let mut component = Vec::new();
            while let Some(w) = s.stack.pop() {
                s.on_stack.remove(w);
                component.push(w);
                if w == v {
                    break;
                }
            }
            if component.len() > 1 {
                s.circles.push(component);
            }
        }
    }
    let mut state = State {
        graph: &graph,
        index: BTreeMap::new(),
        low: BTreeMap::new(),
        stack: Vec::new(),
        on_stack: BTreeSet::new(),
        next: 0,
        circles: Vec::new(),
    };
    for v in graph.keys() {
        if !state.index.contains_key(v) {
            visit(&mut state, v);
        }
    }
    let circles: Vec<String> = state
        .circles
        .iter()
        .map(|c| {
            c.iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(" ↔ ")
        })
        .collect();
    assert!(
        circles.is_empty(),
        "import circles:\n{}",
        circles.join("\n")
    );
}

#[test]
fn no_hand_built_wire_message_outside_protocol() {
    // Every Rust file of the server (test modules included) and of tests/: a `json!` object
    // whose `type` is one of the stream's tags (a JSON Schema's `"type": "object"` is not a
    // message). Tests build their messages from the typed events too.
    let mut paths: Vec<PathBuf> = files()
        .into_iter()
        .filter(|f| !f.starts_with("protocol"))
        .map(|f| root().join(f))
        .collect();
    let tests = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests");
    let mut dirs = vec![tests];
    while let Some(dir) = dirs.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                dirs.push(path);
            } else if path.extension().is_some_and(|e| e == "rs") {
                paths.push(path);
            }
        }
    }
    let mut found = Vec::new();
    for path in paths {
        let raw = std::fs::read_to_string(&path).unwrap();
        let squeezed: String = raw.split_whitespace().collect();
        let tags = tubedock::protocol::Event::KINDS
            .iter()
            .chain(["auth"].iter());
        for tag in tags {
            if squeezed.contains(&format!("json!({{\"type\":\"{tag}\"")) {
                found.push(format!("{} ({tag})", path.display()));
            }
        }
    }
    assert!(
        found.is_empty(),
        "hand-built wire messages (json!({{\"type\": ...) outside server/protocol/:\n{}",
        found.join("\n")
    );
}

#[test]
fn api_never_publishes_to_the_hub() {
    // `api/` translates HTTP to calls into the cell and back: what reaches the hub is the
    // cell's to say (the runtime, the lease, the runner), never a handler's.
    let found: Vec<String> = sources()
        .into_iter()
        .filter(|s| s.file.starts_with("api"))
        .filter(|s| s.code_without_tests.contains("publish"))
        .map(|s| s.file.display().to_string())
        .collect();
    assert!(
        found.is_empty(),
        "api/ files that publish (or call a publish_* function): {found:?}"
    );
}

#[test]
fn the_reader_finds_what_it_must() {
    // The rules above are only as good as the reading: check it on known facts.
    let sources = sources();
    let known: BTreeSet<PathBuf> = sources.iter().map(|s| s.file.clone()).collect();
    let of = |f: &str| sources.iter().find(|s| s.file == Path::new(f)).unwrap();
    let hub = imports(of("hub.rs"), &known, false);
    assert!(hub.contains_key(Path::new("protocol/mod.rs")), "{hub:?}");
    let stream = imports(of("api/stream.rs"), &known, false);
    assert!(
        stream.contains_key(Path::new("api/mod.rs")),
        "super:: resolves: {stream:?}"
    );
    assert!(
        stream.contains_key(Path::new("protocol/mod.rs")),
        "{stream:?}"
    );
    assert_eq!(
        expand("crate::a::{b, c::{d, e as f}, self}"),
        [
            "crate::a::b",
            "crate::a::c::d",
            "crate::a::c::e",
            "crate::a"
        ]
    );
}
