//! The module graph of `src/` points one way (README, "Where things are"): each top-level
//! module imports only the layers below it, and inside a module no two files import each
//! other, directly or round a cycle. Read from the source text, so a new import that breaks
//! the layering fails here rather than in review.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// What each top-level module may import.
const ALLOWED: &[(&str, &[&str])] = &[
    ("main", &["cli", "server", "model"]),
    ("cli", &["eval", "graph", "model", "pipeline", "engine"]),
    ("server", &["viewer", "service", "engine", "model", "graph", "store", "pipeline"]),
    ("viewer", &["service", "graph", "model", "pipeline"]),
    ("service", &["engine", "model", "graph", "store", "pipeline"]),
    ("engine", &["model"]),
    ("store", &["graph"]),
    ("pipeline", &["graph", "model"]),
    ("eval", &["graph", "model"]),
    ("graph", &[]),
    ("model", &[]),
    ("lib", &[]),
];

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// The source without comments (doc links name other modules without importing them).
fn code_of(path: &Path) -> String {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| match l.find("//") {
            Some(i) if !l[..i].contains('"') => &l[..i],
            _ => l,
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// Identifiers following `prefix` in `code` (`crate::graph::x` -> `graph`).
fn names_after(code: &str, prefix: &str) -> BTreeSet<String> {
    code.match_indices(prefix)
        .map(|(i, _)| code[i + prefix.len()..].chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect())
        .filter(|n: &String| !n.is_empty())
        .collect()
}

struct Source {
    /// Top-level module (`server`, `model`, ...; `main` and `lib` for the crate roots).
    top: String,
    /// The file's module inside its top-level one (`routes`, `gemm`, ...), if any.
    sub: Option<String>,
    code: String,
}

fn sources() -> Vec<Source> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&root, &mut files);
    files
        .into_iter()
        .map(|p| {
            let rel: Vec<String> = p
                .strip_prefix(&root)
                .unwrap()
                .components()
                .map(|c| c.as_os_str().to_string_lossy().trim_end_matches(".rs").to_string())
                .collect();
            let sub = rel.get(1).filter(|s| s.as_str() != "mod").cloned();
            Source { top: rel[0].clone(), sub, code: code_of(&p) }
        })
        .collect()
}

#[test]
fn top_level_modules_import_only_the_layers_below() {
    let allowed: BTreeMap<&str, &[&str]> = ALLOWED.iter().copied().collect();
    let mut bad = Vec::new();
    let mut seen_tops = BTreeSet::new();
    for s in sources() {
        seen_tops.insert(s.top.clone());
        let Some(ok) = allowed.get(s.top.as_str()) else {
            bad.push(format!("src/{}: a top-level module this test does not know; add it to ALLOWED", s.top));
            continue;
        };
        let mut used = names_after(&s.code, "crate::");
        used.extend(names_after(&s.code, "msg_server::"));
        for m in used {
            if m != s.top && allowed.contains_key(m.as_str()) && !ok.contains(&m.as_str()) {
                bad.push(format!("{} ({:?}) imports {m}", s.top, s.sub));
            }
        }
    }
    assert!(seen_tops.contains("service") && seen_tops.contains("server"), "found {seen_tops:?}");
    assert!(bad.is_empty(), "layering broken:\n{}", bad.join("\n"));
}

/// A cycle in `edges`, if any (depth-first search).
fn find_cycle(edges: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        n: &str,
        edges: &BTreeMap<String, BTreeSet<String>>,
        state: &mut BTreeMap<String, u8>,
        path: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        match state.get(n) {
            Some(2) => return None,
            Some(1) => {
                let start = path.iter().position(|p| p == n).unwrap_or(0);
                let mut cycle = path[start..].to_vec();
                cycle.push(n.to_string());
                return Some(cycle);
            }
            _ => {}
        }
        state.insert(n.to_string(), 1);
        path.push(n.to_string());
        for next in edges.get(n).into_iter().flatten() {
            if let Some(c) = visit(next, edges, state, path) {
                return Some(c);
            }
        }
        path.pop();
        state.insert(n.to_string(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for n in edges.keys() {
        if let Some(c) = visit(n, edges, &mut state, &mut Vec::new()) {
            return Some(c);
        }
    }
    None
}

#[test]
fn no_import_cycles_between_the_files_of_a_module() {
    let all = sources();
    let tops: BTreeSet<String> = all.iter().map(|s| s.top.clone()).collect();
    for top in tops {
        let files: Vec<&Source> = all.iter().filter(|s| s.top == top && s.sub.is_some()).collect();
        let subs: BTreeSet<String> = files.iter().filter_map(|s| s.sub.clone()).collect();
        let mut edges: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
        for f in &files {
            let me = f.sub.clone().unwrap_or_default();
            let mut used = names_after(&f.code, &format!("crate::{top}::"));
            used.extend(names_after(&f.code, "super::"));
            let targets = edges.entry(me.clone()).or_default();
            targets.extend(used.into_iter().filter(|u| *u != me && subs.contains(u)));
        }
        if let Some(cycle) = find_cycle(&edges) {
            panic!("src/{top}: import cycle {}", cycle.join(" -> "));
        }
    }
}

#[test]
fn the_cycle_finder_finds_cycles() {
    let edge = |a: &str, b: &str| (a.to_string(), BTreeSet::from([b.to_string()]));
    let cyclic: BTreeMap<_, _> = [edge("a", "b"), edge("b", "c"), edge("c", "a")].into_iter().collect();
    assert_eq!(find_cycle(&cyclic).map(|c| c.len()), Some(4));
    let acyclic: BTreeMap<_, _> = [edge("a", "b"), edge("b", "c")].into_iter().collect();
    assert_eq!(find_cycle(&acyclic), None);
}
