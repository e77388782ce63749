//! The house rules of `ARCHITECTURE.md` that a reader cannot see at a glance: no module circle in
//! any crate (no two modules that use each other, directly or through others), and no source file
//! over 650 lines unless its top says why it is long (`//! Long because ...`).

use crate::common;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The source roots: each crate's `src/` (and the integration tests' crate).
fn crate_roots() -> Vec<PathBuf> {
    let root = common::repo();
    [
        "src",
        "core/src",
        "gen/src",
        "align/src",
        "train/src",
        "track/src",
        "tests/it",
    ]
    .iter()
    .map(|r| root.join(r))
    .filter(|p| p.is_dir())
    .collect()
}

/// Every `.rs` file under `dir`.
fn rust_files(dir: &Path) -> Vec<PathBuf> {
    common::files_with_extension(dir, "rs")
}

/// The crate-level module a file belongs to (`graph.rs` and `graph/chain.rs`: `graph`); `None`
/// for the crate root.
fn module_of(root: &Path, file: &Path) -> Option<String> {
    let rel = file.strip_prefix(root).ok()?;
    let first = rel.components().next()?.as_os_str().to_str()?.to_string();
    let name = first.strip_suffix(".rs").unwrap_or(&first).to_string();
    (!matches!(name.as_str(), "lib" | "main")).then_some(name)
}

/// The crate-level modules `text` names through `crate::` (`crate::a::b`, `crate::{a, b::c}`),
/// its `#[cfg(test)]` part left out (a test may use what it likes).
fn crate_uses(text: &str) -> BTreeSet<String> {
    let code = text.split("#[cfg(test)]").next().unwrap_or("");
    let ident = |s: &str| -> String {
        s.trim_start()
            .chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_')
            .collect()
    };
    let mut out = BTreeSet::new();
    for (i, _) in code.match_indices("crate::") {
        // `relockit_core::...` ends in "core::", not "crate::": only this crate's paths count.
        if code[..i].ends_with(|c: char| c.is_alphanumeric() || c == '_') {
            continue;
        }
        let rest = &code[i + "crate::".len()..];
        if let Some(group) = rest.strip_prefix('{') {
            let mut depth = 0usize;
            let mut start = 0;
            for (k, c) in group.char_indices() {
                match c {
                    '{' => depth += 1,
                    '}' if depth == 0 => {
                        out.insert(ident(&group[start..k]));
                        break;
                    }
                    '}' => depth -= 1,
                    ',' if depth == 0 => {
                        out.insert(ident(&group[start..k]));
                        start = k + 1;
                    }
                    _ => {}
                }
            }
        } else {
            out.insert(ident(rest));
        }
    }
    out.retain(|m| !m.is_empty() && m.chars().next().is_some_and(char::is_lowercase));
    out
}

/// A circle in `graph` (module -> the modules it uses), as the modules along it.
fn a_circle(graph: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        m: &str,
        graph: &BTreeMap<String, BTreeSet<String>>,
        state: &mut BTreeMap<String, u8>,
        path: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        state.insert(m.to_string(), 1);
        path.push(m.to_string());
        for n in graph.get(m).into_iter().flatten() {
            match state.get(n.as_str()).copied() {
                Some(1) => {
                    let at = path.iter().position(|p| p == n).unwrap_or(0);
                    let mut c = path[at..].to_vec();
                    c.push(n.clone());
                    return Some(c);
                }
                Some(_) => {}
                None => {
                    if let Some(c) = visit(n, graph, state, path) {
                        return Some(c);
                    }
                }
            }
        }
        path.pop();
        state.insert(m.to_string(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for m in graph.keys() {
        if !state.contains_key(m.as_str())
            && let Some(c) = visit(m, graph, &mut state, &mut Vec::new())
        {
            return Some(c);
        }
    }
    None
}

#[test]
fn the_circle_finder_finds_a_circle_through_a_brace_group() {
    let uses = crate_uses(
        "use crate::{a::X, b};\nuse relockit_core::c;\nfn f() { crate::d::g() }\n#[cfg(test)]\nuse crate::e;",
    );
    assert_eq!(uses.into_iter().collect::<Vec<_>>(), ["a", "b", "d"]);
    let mut g: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    g.entry("a".into()).or_default().insert("b".into());
    g.entry("b".into()).or_default().insert("c".into());
    assert_eq!(a_circle(&g), None);
    g.entry("c".into()).or_default().insert("a".into());
    assert_eq!(
        a_circle(&g),
        Some(vec!["a".into(), "b".into(), "c".into(), "a".into()])
    );
}

#[test]
fn no_module_uses_itself_through_others() {
    let mut circles = Vec::new();
    for root in crate_roots() {
        let mut graph: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
        for f in rust_files(&root) {
            let Some(m) = module_of(&root, &f) else {
                continue;
            };
            let text = std::fs::read_to_string(&f).expect("a source file");
            let uses = graph.entry(m.clone()).or_default();
            uses.extend(crate_uses(&text).into_iter().filter(|u| *u != m));
        }
        if let Some(c) = a_circle(&graph) {
            circles.push(format!("{}: {}", root.display(), c.join(" -> ")));
        }
    }
    assert!(
        circles.is_empty(),
        "module circles (move the shared types into a leaf module both use):\n{}",
        circles.join("\n")
    );
}

#[test]
fn no_source_file_is_long_without_saying_why() {
    let mut long = Vec::new();
    let mut files = 0;
    for root in crate_roots() {
        for f in rust_files(&root) {
            files += 1;
            let text = std::fs::read_to_string(&f).expect("a source file");
            let lines = text.lines().count();
            let says_why = text
                .lines()
                .take(60)
                .any(|l| l.starts_with("//! Long because"));
            if lines > 650 && !says_why {
                long.push(format!("{} ({lines} lines)", f.display()));
            }
        }
    }
    assert!(files > 50, "only {files} source files found");
    assert!(
        long.is_empty(),
        "split these by responsibility, or say at the top why they are one file (`//! Long because ...`):\n{}",
        long.join("\n")
    );
}
