//! The documentation's own checks: every relative link in the README and `docs/` resolves
//! (the file, and the heading or anchor it names), and nothing in the repository points
//! outside it for its numerics or its tests.

use std::collections::BTreeSet;
use std::path::PathBuf;

use lmoe_tests::repo_root;

/// Markdown files whose links are checked: the README, every page under `docs/`, and the
/// READMEs beside the code they describe.
fn pages() -> Vec<PathBuf> {
    let root = repo_root();
    let mut v = vec![root.join("README.md")];
    for d in ["docs", "deploy", "client/python", "client/examples", "bench/results"] {
        let Ok(rd) = std::fs::read_dir(root.join(d)) else { continue };
        for e in rd.flatten() {
            if e.path().extension().is_some_and(|x| x == "md") {
                v.push(e.path());
            }
        }
    }
    v.sort();
    v
}

/// GitHub's anchor for a heading: lower case, punctuation dropped (hyphens and underscores
/// kept), spaces to hyphens; a repeated anchor gets `-1`, `-2`, ...
fn slug(heading: &str) -> String {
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

/// The lines of a page outside its fenced code blocks.
fn prose(text: &str) -> impl Iterator<Item = &str> {
    let mut fenced = false;
    text.lines().filter(move |line| {
        if line.trim_start().starts_with("```") {
            fenced = !fenced;
            return false;
        }
        !fenced
    })
}

/// The anchors a page defines: its headings' slugs (outside code blocks) and `<a id="...">`.
fn anchors(text: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    for line in prose(text) {
        if let Some(h) = line.strip_prefix('#') {
            let base = slug(h.trim_start_matches('#'));
            let mut s = base.clone();
            let mut n = 0;
            while out.contains(&s) {
                n += 1;
                s = format!("{base}-{n}");
            }
            out.insert(s);
        }
        let mut rest = line;
        while let Some(i) = rest.find("<a id=\"") {
            rest = &rest[i + 7..];
            if let Some(j) = rest.find('"') {
                out.insert(rest[..j].to_string());
            }
        }
    }
    out
}

/// The targets of a page's inline links `[text](target)`, outside code blocks and spans.
fn links(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    for line in prose(text) {
        // Drop code spans: a `[x](y)` inside backticks is not a link.
        let plain: String = line.split('`').step_by(2).collect();
        let mut rest = plain.as_str();
        while let Some(i) = rest.find("](") {
            rest = &rest[i + 2..];
            let Some(j) = rest.find(')') else { break };
            out.push(rest[..j].to_string());
            rest = &rest[j..];
        }
    }
    out
}

#[test]
fn every_relative_link_in_the_readme_and_docs_resolves() {
    let root = repo_root();
    let mut broken = Vec::new();
    let mut checked = 0;
    for page in pages() {
        let text = std::fs::read_to_string(&page).unwrap();
        for link in links(&text) {
            let link = link.split_whitespace().next().unwrap_or("").to_string();
            if link.is_empty() || link.contains("://") || link.starts_with("mailto:") {
                continue;
            }
            checked += 1;
            let (file, anchor) = match link.split_once('#') {
                Some((f, a)) => (f, Some(a)),
                None => (link.as_str(), None),
            };
            let target = if file.is_empty() { page.clone() } else { page.parent().unwrap().join(file) };
            let shown = format!("{}: {link}", page.strip_prefix(&root).unwrap_or(&page).display());
            if !target.exists() {
                broken.push(format!("{shown} (no such file)"));
                continue;
            }
            if let Some(a) = anchor {
                let target_text = std::fs::read_to_string(&target).unwrap_or_default();
                if !anchors(&target_text).contains(a) {
                    broken.push(format!("{shown} (no such heading or anchor)"));
                }
            }
        }
    }
    assert!(checked > 50, "only {checked} links found: is the parser right?");
    assert!(broken.is_empty(), "broken links:\n{}", broken.join("\n"));
}

#[test]
fn the_link_checker_finds_headings_anchors_and_links() {
    let text = "# Two hosts: `lmoe bridge` over Zenoh\n## A\n## A\n<a id=\"x-y\"></a>\n```\n# not a heading\n[no](link)\n```\nsee [b](c.md#d) and `[e](f)`\n";
    let a = anchors(text);
    for want in ["two-hosts-lmoe-bridge-over-zenoh", "a", "a-1", "x-y"] {
        assert!(a.contains(want), "{want} in {a:?}");
    }
    assert!(!a.contains("not-a-heading"));
    assert_eq!(links(text), vec!["c.md#d".to_string()]);
}

/// The README stays short enough for a newcomer to read in five minutes.
#[test]
fn the_readme_is_a_five_minute_read() {
    let n = std::fs::read_to_string(repo_root().join("README.md")).unwrap().lines().count();
    assert!(n <= 250, "README.md has {n} lines; move detail into docs/");
}

/// No file of the repository refers to a directory beside it: the numerics are
/// docs/model.md, the fixtures are committed, and nothing reads outside the checkout.
#[test]
fn nothing_in_the_repository_points_outside_it() {
    let root = repo_root();
    let needle = concat!("..", "/shared");
    let mut hits = Vec::new();
    let mut todo = vec![root.clone()];
    let mut files = 0;
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            let name = e.file_name();
            let name = name.to_string_lossy();
            if p.is_dir() {
                if !matches!(name.as_ref(), "target" | ".git" | "venv" | "node_modules" | "__pycache__" | "build") {
                    todo.push(p);
                }
                continue;
            }
            let Ok(text) = std::fs::read_to_string(&p) else { continue };
            files += 1;
            if text.contains(needle) {
                hits.push(p.strip_prefix(&root).unwrap_or(&p).display().to_string());
            }
        }
    }
    assert!(files > 100, "only {files} text files walked");
    assert!(hits.is_empty(), "files that point outside the repository: {hits:?}");
}

/// bench/results/README.md lists every file and folder of bench/results, with the lmoe or
/// lmoe-bench command that writes it.
#[test]
fn the_results_index_lists_every_results_file() {
    let dir = repo_root().join("bench/results");
    let index = std::fs::read_to_string(dir.join("README.md")).unwrap();
    let mut missing = Vec::new();
    for e in std::fs::read_dir(&dir).unwrap().flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let shown = if e.path().is_dir() { format!("{name}/") } else { name.clone() };
        if name != "README.md" && !index.contains(&format!("| [`{shown}`]({shown}) | `lmoe")) {
            missing.push(shown);
        }
    }
    assert!(missing.is_empty(), "bench/results/README.md does not list {missing:?}");
}
