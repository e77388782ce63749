//! The documents: every relative link in README.md, ARCHITECTURE.md, CHANGELOG.md and docs/
//! resolves (the file exists; an anchor names a heading of it, as GitHub makes anchors), the
//! README stays a guide (at most 12 KB), and no document names a machine's own folders.

use crate::common;

use std::path::PathBuf;

/// The Markdown files checked.
fn documents() -> Vec<PathBuf> {
    let root = common::repo();
    let mut out: Vec<PathBuf> = ["README.md", "ARCHITECTURE.md", "CHANGELOG.md"]
        .iter()
        .map(|f| root.join(f))
        .filter(|p| p.is_file())
        .collect();
    out.extend(common::files_with_extension(&root.join("docs"), "md"));
    for c in ["core", "gen", "align", "train", "track"] {
        let p = root.join(c).join("README.md");
        if p.is_file() {
            out.push(p);
        }
    }
    out.sort();
    out
}

/// GitHub's anchor of a heading: lower case, spaces as `-`, punctuation other than `-` and `_`
/// dropped.
fn anchor(heading: &str) -> String {
    heading
        .trim()
        .to_lowercase()
        .chars()
        .filter_map(|c| match c {
            ' ' => Some('-'),
            c if c.is_alphanumeric() || c == '-' || c == '_' => Some(c),
            _ => None,
        })
        .collect()
}

/// The anchors of a Markdown file's headings (outside code blocks).
fn anchors(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut code = false;
    for line in text.lines() {
        if line.trim_start().starts_with("```") {
            code = !code;
        } else if !code && line.starts_with('#') {
            out.push(anchor(line.trim_start_matches('#')));
        }
    }
    out
}

/// The `](target)` links of a Markdown text outside code blocks.
fn links(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut code = false;
    for line in text.lines() {
        if line.trim_start().starts_with("```") {
            code = !code;
            continue;
        }
        if code {
            continue;
        }
        let mut rest = line;
        while let Some(i) = rest.find("](") {
            let after = &rest[i + 2..];
            let Some(j) = after.find(')') else { break };
            out.push(after[..j].to_string());
            rest = &after[j..];
        }
    }
    out
}

#[test]
fn every_link_in_the_documents_resolves() {
    let mut broken = Vec::new();
    let docs = documents();
    assert!(docs.len() >= 8, "{docs:?}");
    for doc in &docs {
        let text = std::fs::read_to_string(doc).expect("read");
        for link in links(&text) {
            if link.starts_with("http://")
                || link.starts_with("https://")
                || link.starts_with("mailto:")
            {
                continue;
            }
            let (file, frag) = match link.split_once('#') {
                Some((f, a)) => (f, Some(a)),
                None => (link.as_str(), None),
            };
            let target = if file.is_empty() {
                doc.clone()
            } else {
                doc.parent().expect("parent").join(file)
            };
            if !target.exists() {
                broken.push(format!("{}: {link} (no such file)", doc.display()));
                continue;
            }
            if let Some(a) = frag
                && target.is_file()
            {
                let t = std::fs::read_to_string(&target).expect("read");
                if !anchors(&t).iter().any(|x| x == a) {
                    broken.push(format!("{}: {link} (no such heading)", doc.display()));
                }
            }
        }
    }
    assert!(broken.is_empty(), "broken links:\n{}", broken.join("\n"));
}

#[test]
fn the_readme_is_a_guide_and_no_document_names_a_machines_folders() {
    let root = common::repo();
    let readme = std::fs::read_to_string(root.join("README.md")).expect("README");
    assert!(
        readme.len() <= 12 * 1024,
        "README.md is {} bytes",
        readme.len()
    );
    let first: String = readme.lines().take(150).collect::<Vec<_>>().join("\n");
    for needle in [
        "reproduce smoke",
        "scripts/test.sh",
        "relockit view",
        "cargo install",
        "own drives",
    ] {
        assert!(
            first.contains(needle),
            "the README's first 150 lines lack {needle:?}"
        );
    }
    for doc in documents() {
        let text = std::fs::read_to_string(&doc).expect("read");
        for bad in ["/work/", "/home/", "/root/", "/tmp/", "../shared/"] {
            assert!(!text.contains(bad), "{} names {bad}", doc.display());
        }
    }
}
