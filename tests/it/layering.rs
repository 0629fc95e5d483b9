//! The module graph of `src/` points one way (README, "Where things are"): each top-level
//! module imports only the layers below it, and inside a module no two files import each
//! other, directly or round a cycle. Read from the source text, so a new import that breaks
//! the layering fails here rather than in review.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// What each top-level module may import.
const ALLOWED: &[(&str, &[&str])] = &[
    ("main", &["cli", "server", "model"]),
    // The command line's flags parse into the server's and the model's plain configuration.
    ("cli", &["server", "service", "eval", "graph", "model", "pipeline", "engine", "store"]),
    ("server", &["viewer", "service", "engine", "model", "graph", "store", "pipeline"]),
    ("viewer", &["service", "graph", "model", "pipeline"]),
    ("service", &["engine", "model", "graph", "store", "pipeline"]),
    ("engine", &["model"]),
    ("store", &["graph"]),
    ("pipeline", &["graph", "model"]),
    ("eval", &["graph", "model"]),
    // Only the CPU-feature check of model::kernels (narrowed below).
    ("graph", &["model"]),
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

/// Identifiers following `prefix` in `code` (`crate::graph::x` -> `graph`): paths written
/// inline in expressions and types.
fn names_after(code: &str, prefix: &str) -> BTreeSet<String> {
    code.match_indices(prefix)
        .map(|(i, _)| code[i + prefix.len()..].chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect())
        .filter(|n: &String| !n.is_empty())
        .collect()
}

/// Every path a `use` declaration of `code` brings in, braces expanded:
/// `use crate::server::{metrics, openapi::{self, Doc}};` gives `crate::server::metrics`,
/// `crate::server::openapi::self` and `crate::server::openapi::Doc`.
fn use_paths(code: &str) -> Vec<Vec<String>> {
    let mut out = Vec::new();
    let bytes = code.as_bytes();
    for (i, _) in code.match_indices("use ") {
        let boundary = i == 0 || !(bytes[i - 1].is_ascii_alphanumeric() || bytes[i - 1] == b'_');
        let Some(end) = code[i..].find(';') else { continue };
        if !boundary {
            continue;
        }
        // `x as y` keeps only `x`: the rename is marked before the spaces go.
        let tree = code[i + 4..i + end].split_whitespace().collect::<Vec<_>>().join(" ").replace(" as ", "@");
        let tree: String = tree.chars().filter(|c| !c.is_whitespace()).collect();
        expand_use_tree(&tree, &mut Vec::new(), &mut out);
    }
    out
}

/// Appends the paths of one use tree (`a::b::{c, d::e}`) under `prefix` to `out`.
fn expand_use_tree(tree: &str, prefix: &mut Vec<String>, out: &mut Vec<Vec<String>>) {
    let depth = prefix.len();
    let mut rest = tree;
    loop {
        if let Some(inner) = rest.strip_prefix('{') {
            let inner = inner.strip_suffix('}').unwrap_or(inner);
            for item in split_top_level(inner) {
                expand_use_tree(item, prefix, out);
            }
            break;
        }
        match rest.find("::") {
            Some(j) => {
                prefix.push(rest[..j].to_string());
                rest = &rest[j + 2..];
            }
            None => {
                let name = rest.split('@').next().unwrap_or(rest);
                if !name.is_empty() {
                    let mut path = prefix.clone();
                    path.push(name.to_string());
                    out.push(path);
                }
                break;
            }
        }
    }
    prefix.truncate(depth);
}

/// `a, b::{c, d}, e` split at the commas outside braces.
fn split_top_level(s: &str) -> Vec<&str> {
    let (mut parts, mut depth, mut start) = (Vec::new(), 0i32, 0);
    for (i, c) in s.char_indices() {
        match c {
            '{' => depth += 1,
            '}' => depth -= 1,
            ',' if depth == 0 => {
                parts.push(&s[start..i]);
                start = i + 1;
            }
            _ => {}
        }
    }
    parts.push(&s[start..]);
    parts.into_iter().filter(|p| !p.is_empty()).collect()
}

/// The modules `code` names below `root` (`["crate"]` gives top-level modules,
/// `["crate", "server"]` the files of `server`), through `use` trees and inline paths alike.
fn modules_named(code: &str, root: &[&str]) -> BTreeSet<String> {
    let mut names: BTreeSet<String> = use_paths(code)
        .into_iter()
        .filter(|p| p.len() > root.len() && p.iter().zip(root).all(|(a, b)| a == b))
        .map(|p| p[root.len()].clone())
        .collect();
    names.extend(names_after(code, &format!("{}::", root.join("::"))));
    names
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
        let mut used = modules_named(&s.code, &["crate"]);
        used.extend(modules_named(&s.code, &["msg_server"]));
        for m in used {
            if m != s.top && allowed.contains_key(m.as_str()) && !ok.contains(&m.as_str()) {
                bad.push(format!("{} ({:?}) imports {m}", s.top, s.sub));
            }
        }
    }
    assert!(seen_tops.contains("service") && seen_tops.contains("server"), "found {seen_tops:?}");
    assert!(bad.is_empty(), "layering broken:\n{}", bad.join("\n"));
}

/// Flags are the command line's business: the layers under it take plain values, so a
/// library user or a test builds a configuration without a parser.
#[test]
fn only_the_command_line_knows_clap() {
    let mut bad: Vec<String> = sources()
        .into_iter()
        .filter(|s| s.top != "cli" && s.top != "main")
        .filter(|s| s.code.contains("clap::") || s.code.contains("#[arg(") || s.code.contains("#[command("))
        .map(|s| format!("src/{} ({:?})", s.top, s.sub))
        .collect();
    bad.dedup();
    assert!(bad.is_empty(), "clap outside src/cli and src/main.rs:\n{}", bad.join("\n"));
    assert!(sources().iter().any(|s| s.top == "cli" && s.code.contains("#[arg(")), "the check sees cli's flags");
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
            let mut used = modules_named(&f.code, &["crate", &top]);
            used.extend(modules_named(&f.code, &["super"]));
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

/// Where the table above lets a layer import a module only in part: (layer, module, the
/// one path inside it that it may use).
const NARROWED: &[(&str, &str, &str)] = &[("graph", "model", "kernels::cpu")];

/// The rooms of `src/model/` and what each may import of the others: the kernels know no
/// network and no checkpoint; the weight readers build the networks they load.
const MODEL_ROOMS: &[(&str, &[&str])] = &[("kernels", &[]), ("weights", &["kernels", "aomsg", "dinov2"])];

/// Every `crate::model::...` path a file names, as the text after `crate::model::`.
fn model_paths(code: &str) -> BTreeSet<String> {
    let mut paths: BTreeSet<String> = use_paths(code)
        .into_iter()
        .filter(|p| p.len() > 2 && p[0] == "crate" && p[1] == "model")
        .map(|p| p[2..].join("::"))
        .collect();
    paths.extend(code.match_indices("crate::model::").map(|(i, _)| {
        code[i + "crate::model::".len()..]
            .chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_' || *c == ':')
            .collect()
    }));
    paths.into_iter().filter(|p| !p.is_empty()).collect()
}

#[test]
fn narrowed_imports_stay_inside_their_one_path() {
    let mut bad = Vec::new();
    for s in sources() {
        for (layer, module, only) in NARROWED {
            if s.top != *layer {
                continue;
            }
            assert_eq!(*module, "model", "model_paths reads crate::model:: paths only");
            for path in model_paths(&s.code) {
                if !path.starts_with(only) {
                    bad.push(format!(
                        "src/{} ({:?}) uses {module}::{path}; only {module}::{only} is allowed",
                        s.top, s.sub
                    ));
                }
            }
        }
    }
    assert!(bad.is_empty(), "{}", bad.join("\n"));
}

#[test]
fn model_rooms_import_only_what_their_row_allows() {
    let rooms: BTreeMap<&str, &[&str]> = MODEL_ROOMS.iter().copied().collect();
    let mut bad = Vec::new();
    let mut seen = BTreeSet::new();
    for s in sources().into_iter().filter(|s| s.top == "model") {
        let Some(room) = s.sub.as_deref() else { continue };
        let Some(ok) = rooms.get(room) else { continue };
        seen.insert(room.to_string());
        for path in model_paths(&s.code) {
            let first = path.split("::").next().unwrap_or_default();
            if first != room && !ok.contains(&first) {
                bad.push(format!("src/model/{room}: imports model::{path}"));
            }
        }
    }
    assert_eq!(seen.len(), MODEL_ROOMS.len(), "rooms found: {seen:?}");
    assert!(bad.is_empty(), "{}", bad.join("\n"));
}

#[test]
fn braced_and_nested_imports_are_seen() {
    let code = "use crate::{graph::Mapper, model};\npub(crate) use crate::server::{metrics, openapi::{self, Doc as D}};\nfn f() { crate::store::open(); }\nlet reuse = 1;";
    assert_eq!(
        modules_named(code, &["crate"]),
        BTreeSet::from(["graph", "model", "server", "store"].map(String::from))
    );
    assert_eq!(modules_named(code, &["crate", "server"]), BTreeSet::from(["metrics", "openapi"].map(String::from)));
    let paths = use_paths(code);
    assert!(paths.contains(&vec!["crate".into(), "server".into(), "openapi".into(), "Doc".into()]), "{paths:?}");
}

/// `pub` fields of a struct (one per line, as rustfmt writes them): `pub(in ...)` and
/// `pub(crate)` ones are not public.
fn public_fields(code: &str, name: &str) -> Vec<String> {
    let start = code.find(&format!("pub struct {name} {{")).unwrap_or_else(|| panic!("no struct {name}"));
    let body = &code[start..start + code[start..].find("\n}").expect("struct end")];
    body.lines()
        .skip(1)
        .map(str::trim)
        .filter(|l| l.starts_with("pub ") && l.contains(':'))
        .map(|l| l.trim_start_matches("pub ").split(':').next().unwrap_or_default().to_string())
        .collect()
}

/// The service is HTTP's only door to the engine and the store (issue 26): its fields are
/// private outside the service layer, so handlers go through its methods.
#[test]
fn service_has_no_public_fields() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("src/service/registry.rs");
    let fields = public_fields(&code_of(&path), "Service");
    assert!(fields.is_empty(), "Service has public fields {fields:?}: add a method instead");
    let probe = "pub struct Service {\n    pub limits: Limits,\n    pub(crate) applier: Applier,\n    engine: E,\n}\n";
    assert_eq!(public_fields(probe, "Service"), ["limits"], "the check itself");
}
