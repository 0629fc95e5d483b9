//! README.md is the front door and docs/ holds the rest (issue 26). Read from the text, so
//! a moved file, a renamed heading or a new error kind fails here rather than for a reader:
//! every relative link in README.md and docs/*.md resolves, the README stays short, and
//! the error table of docs/api.md is exactly what `src/server/error.rs` answers.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

const README_MAX_LINES: usize = 250;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// README.md and every docs/*.md, sorted.
fn markdown_files() -> Vec<PathBuf> {
    let mut files = vec![root().join("README.md")];
    let mut docs: Vec<PathBuf> = std::fs::read_dir(root().join("docs"))
        .expect("docs/ exists")
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file() && p.extension().is_some_and(|e| e == "md"))
        .collect();
    docs.sort();
    files.extend(docs);
    files
}

fn relative(path: &Path) -> String {
    path.strip_prefix(root()).unwrap_or(path).display().to_string()
}

// ---------------------------------------------------------------------------------------
// Markdown: prose lines, code spans, links, headings.

/// Each line outside fenced code blocks, with its 1-based number.
fn prose_lines(text: &str) -> Vec<(usize, &str)> {
    let mut fence: Option<&str> = None;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let trimmed = line.trim_start();
        let marker = ["```", "~~~"].into_iter().find(|m| trimmed.starts_with(m));
        match (fence, marker) {
            (None, Some(m)) => fence = Some(m),
            (Some(open), Some(m)) if open == m => fence = None,
            (None, None) => out.push((i + 1, line)),
            _ => {}
        }
    }
    out
}

/// The line with its code spans (`` `...` ``, any number of backticks) removed: what is
/// written in them is code, not a link.
fn without_code_spans(line: &str) -> String {
    let mut out = String::new();
    let mut rest = line;
    while let Some(start) = rest.find('`') {
        out.push_str(&rest[..start]);
        let ticks = rest[start..].chars().take_while(|&c| c == '`').count();
        let after = &rest[start + ticks..];
        let closing = "`".repeat(ticks);
        match after.find(&closing) {
            Some(end) => rest = &after[end + ticks..],
            // An unclosed run is literal text.
            None => {
                out.push_str(&rest[start..]);
                return out;
            }
        }
    }
    out.push_str(rest);
    out
}

/// The targets of the inline links and images `[text](target)` / `![alt](target)` of one
/// line (code spans already removed), and of a reference definition `[label]: target`.
fn link_targets(line: &str) -> Vec<String> {
    let mut targets = Vec::new();
    let mut from = 0;
    while let Some(at) = line[from..].find("](") {
        let open = from + at + 2;
        let mut depth = 1;
        let mut end = None;
        for (i, c) in line[open..].char_indices() {
            match c {
                '(' => depth += 1,
                ')' => {
                    depth -= 1;
                    if depth == 0 {
                        end = Some(open + i);
                        break;
                    }
                }
                _ => {}
            }
        }
        let Some(end) = end else { break };
        targets.push(clean_target(&line[open..end]));
        from = end;
    }
    let trimmed = line.trim_start();
    if let Some(rest) = trimmed.strip_prefix('[') {
        if let Some(close) = rest.find("]:") {
            targets.push(clean_target(&rest[close + 2..]));
        }
    }
    targets.retain(|t| !t.is_empty());
    targets
}

/// `<path> "title"` or `path "title"` -> `path`.
fn clean_target(raw: &str) -> String {
    let raw = raw.trim();
    if let Some(inner) = raw.strip_prefix('<') {
        return inner.split('>').next().unwrap_or("").to_string();
    }
    raw.split_whitespace().next().unwrap_or("").to_string()
}

fn is_external(target: &str) -> bool {
    let lower = target.to_ascii_lowercase();
    lower.starts_with("http://") || lower.starts_with("https://") || lower.starts_with("mailto:")
}

/// GitHub's anchor of a heading: lower case, everything but letters, digits, spaces, `-`
/// and `_` dropped, spaces as `-`.
fn slug(heading: &str) -> String {
    heading
        .trim()
        .to_lowercase()
        .chars()
        .filter(|c| c.is_alphanumeric() || *c == ' ' || *c == '-' || *c == '_')
        .map(|c| if c == ' ' { '-' } else { c })
        .collect()
}

/// The anchors of a file's headings, repeated headings numbered as GitHub numbers them
/// (`x`, `x-1`, `x-2`).
fn anchors(text: &str) -> BTreeSet<String> {
    let mut seen: BTreeMap<String, usize> = BTreeMap::new();
    let mut out = BTreeSet::new();
    for (_, line) in prose_lines(text) {
        let hashes = line.chars().take_while(|&c| c == '#').count();
        if !(1..=6).contains(&hashes) || !line[hashes..].starts_with(' ') {
            continue;
        }
        let base = slug(line[hashes..].trim().trim_end_matches('#'));
        let n = seen.entry(base.clone()).or_insert(0);
        out.insert(if *n == 0 { base.clone() } else { format!("{base}-{n}") });
        *n += 1;
    }
    out
}

#[test]
fn every_relative_link_resolves() {
    let mut broken = Vec::new();
    let mut checked = 0;
    for file in markdown_files() {
        let text = read(&file);
        let own_anchors = anchors(&text);
        let dir = file.parent().unwrap();
        for (n, line) in prose_lines(&text) {
            for target in link_targets(&without_code_spans(line)) {
                if is_external(&target) {
                    continue;
                }
                checked += 1;
                let (path, anchor) = match target.split_once('#') {
                    Some((p, a)) => (p, Some(a)),
                    None => (target.as_str(), None),
                };
                let at = format!("{}:{n}: {target}", relative(&file));
                if path.is_empty() {
                    if let Some(a) = anchor {
                        if !own_anchors.contains(a) {
                            broken.push(format!("{at} (no heading with that anchor in this file)"));
                        }
                    }
                    continue;
                }
                let resolved = dir.join(path);
                if !resolved.exists() {
                    broken.push(format!("{at} (no such file or directory)"));
                    continue;
                }
                if let Some(a) = anchor {
                    if resolved.extension().is_some_and(|e| e == "md") && !anchors(&read(&resolved)).contains(a) {
                        broken.push(format!("{at} (no heading with that anchor in {path})"));
                    }
                }
            }
        }
    }
    assert!(checked > 0, "no relative links found at all: is the link parser broken?");
    assert!(broken.is_empty(), "broken links in the documentation:\n{}", broken.join("\n"));
}

#[test]
fn readme_is_short() {
    let lines = read(&root().join("README.md")).lines().count();
    assert!(
        lines <= README_MAX_LINES,
        "README.md has {lines} lines, at most {README_MAX_LINES}: move the detail into docs/ and link it"
    );
}

// ---------------------------------------------------------------------------------------
// src/server/error.rs: which error_type goes with which status.

/// The source with `//` comments removed (string literals kept whole).
fn strip_comments(src: &str) -> String {
    let mut out = String::with_capacity(src.len());
    let mut chars = src.chars().peekable();
    let mut in_string = false;
    while let Some(c) = chars.next() {
        if in_string {
            out.push(c);
            match c {
                '\\' => out.extend(chars.next()),
                '"' => in_string = false,
                _ => {}
            }
        } else if c == '\'' && chars.peek() == Some(&'"') {
            // The character literal '"' opens no string.
            out.push(c);
            out.extend(chars.next());
        } else if c == '/' && chars.peek() == Some(&'/') {
            for c in chars.by_ref() {
                if c == '\n' {
                    out.push('\n');
                    break;
                }
            }
        } else {
            in_string = c == '"';
            out.push(c);
        }
    }
    out
}

/// Index just past the bracket closing the one that opens at `open` (string literals skipped).
fn close_of(src: &str, open: usize) -> usize {
    let mut depth = 0usize;
    let mut in_string = false;
    let mut escaped = false;
    for (i, c) in src[open..].char_indices() {
        if in_string {
            match (escaped, c) {
                (true, _) => escaped = false,
                (false, '\\') => escaped = true,
                (false, '"') => in_string = false,
                _ => {}
            }
            continue;
        }
        match c {
            '"' => in_string = true,
            '(' | '[' | '{' => depth += 1,
            ')' | ']' | '}' => {
                depth -= 1;
                if depth == 0 {
                    return open + i + 1;
                }
            }
            _ => {}
        }
    }
    panic!("unbalanced brackets in src/server/error.rs from byte {open}");
}

/// `s` cut at each `sep` that stands at bracket depth 0, outside string literals.
fn split_top(s: &str, sep: &str) -> Vec<String> {
    let mut parts = Vec::new();
    let (mut depth, mut start, mut in_string) = (0i32, 0, false);
    let bytes = s.as_bytes();
    let mut i = 0;
    while i < bytes.len() {
        let c = bytes[i];
        if in_string {
            if c == b'\\' {
                i += 1;
            } else if c == b'"' {
                in_string = false;
            }
        } else {
            match c {
                b'"' => in_string = true,
                b'(' | b'[' | b'{' => depth += 1,
                b')' | b']' | b'}' => depth -= 1,
                _ if depth == 0 && bytes[i..].starts_with(sep.as_bytes()) => {
                    parts.push(s[start..i].to_string());
                    i += sep.len();
                    start = i;
                    continue;
                }
                _ => {}
            }
        }
        i += 1;
    }
    parts.push(s[start..].to_string());
    parts
}

/// One arm of a `match`: its pattern and its value, both as source text.
struct Arm {
    pattern: String,
    value: String,
}

/// The arms of the first `match` in a function body.
fn match_arms(body: &str, fn_name: &str) -> Vec<Arm> {
    let at = body.find("match ").unwrap_or_else(|| panic!("error.rs: fn {fn_name} has no match"));
    let open = at + body[at..].find('{').unwrap();
    let close = close_of(body, open);
    let mut rest = &body[open + 1..close - 1];
    let mut arms = Vec::new();
    loop {
        rest = rest.trim_start_matches(|c: char| c.is_whitespace() || c == ',');
        if rest.is_empty() {
            return arms;
        }
        let arrow = split_top(rest, "=>");
        assert!(arrow.len() > 1, "error.rs: fn {fn_name}: an arm without `=>` at {rest:?}");
        let pattern = arrow[0].trim().to_string();
        let after = rest[arrow[0].len() + 2..].trim_start();
        let (value, len) = if after.starts_with('{') {
            let end = close_of(after, 0);
            (after[1..end - 1].trim().to_string(), end)
        } else {
            let value = &split_top(after, ",")[0];
            (value.trim().to_string(), value.len())
        };
        arms.push(Arm { pattern, value });
        rest = &after[len..];
    }
}

/// Every function of the file: name -> (return type, body).
fn functions(src: &str) -> BTreeMap<String, (String, String)> {
    let mut out = BTreeMap::new();
    let mut from = 0;
    while let Some(at) = src[from..].find("fn ") {
        let start = from + at;
        from = start + 3;
        if start > 0 && src[..start].chars().last().is_some_and(|c| c.is_alphanumeric() || c == '_') {
            continue;
        }
        let name: String = src[start + 3..].chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
        let Some(brace) = src[start..].find('{').map(|b| start + b) else { break };
        let signature = &src[start..brace];
        let returns = signature.split_once("->").map(|(_, r)| r.trim().to_string()).unwrap_or_default();
        let end = close_of(src, brace);
        out.insert(name, (returns, src[brace..end].to_string()));
        from = end;
    }
    out
}

/// `A | B(C | D)` -> `A`, `B(C)`, `B(D)`, whitespace removed.
fn alternatives(pattern: &str) -> Vec<String> {
    let mut out = Vec::new();
    for alt in split_top(&pattern.split_whitespace().collect::<String>(), "|") {
        let Some(open) = alt.find('(') else {
            out.push(alt);
            continue;
        };
        let close = close_of(&alt, open);
        let (head, inner, tail) = (&alt[..open], &alt[open + 1..close - 1], &alt[close..]);
        for i in alternatives(inner) {
            out.push(format!("{head}({i}){tail}"));
        }
    }
    out
}

/// A pattern's variant name (last path segment) and its tuple arguments (`{..}` fields are
/// not compared).
fn head_and_args(p: &str) -> (String, Option<Vec<String>>) {
    let cut = p.find(['(', '{']).unwrap_or(p.len());
    let head = p[..cut].rsplit("::").next().unwrap().to_string();
    let args = p[cut..].starts_with('(').then(|| split_top(&p[cut + 1..close_of(p, cut) - 1], ","));
    (head, args)
}

fn is_wildcard(p: &str) -> bool {
    p == "_" || p == ".." || p.chars().next().is_some_and(|c| c.is_lowercase() || c == '_')
}

/// Whether the (single-alternative) pattern `p` matches every value the pattern `k` does.
fn covers(p: &str, k: &str) -> bool {
    if is_wildcard(p) {
        return true;
    }
    let ((ph, pa), (kh, ka)) = (head_and_args(p), head_and_args(k));
    if ph != kh {
        return false;
    }
    match (pa, ka) {
        (None, _) => true,
        (Some(pa), Some(ka)) => pa.len() == ka.len() && pa.iter().zip(&ka).all(|(p, k)| covers(p, k)),
        (Some(pa), None) => pa.iter().all(|p| is_wildcard(p)),
    }
}

/// The value of the first arm of `arms` whose pattern covers `key` (Rust's first match).
fn value_for<'a>(arms: &'a [Arm], key: &str) -> Option<&'a str> {
    arms.iter().find(|a| alternatives(&a.pattern).iter().any(|p| covers(p, key))).map(|a| a.value.as_str())
}

fn status_code(value: &str) -> Option<u16> {
    if let Some(i) = value.find("from_u16(") {
        let digits: String = value[i + 9..].chars().take_while(|c| c.is_ascii_digit()).collect();
        return digits.parse().ok();
    }
    let name: String =
        value.strip_prefix("StatusCode::")?.chars().take_while(|c| c.is_ascii_uppercase() || *c == '_').collect();
    let codes = [
        ("BAD_REQUEST", 400),
        ("UNAUTHORIZED", 401),
        ("FORBIDDEN", 403),
        ("NOT_FOUND", 404),
        ("METHOD_NOT_ALLOWED", 405),
        ("NOT_ACCEPTABLE", 406),
        ("REQUEST_TIMEOUT", 408),
        ("CONFLICT", 409),
        ("GONE", 410),
        ("LENGTH_REQUIRED", 411),
        ("PRECONDITION_FAILED", 412),
        ("PAYLOAD_TOO_LARGE", 413),
        ("URI_TOO_LONG", 414),
        ("UNSUPPORTED_MEDIA_TYPE", 415),
        ("RANGE_NOT_SATISFIABLE", 416),
        ("UNPROCESSABLE_ENTITY", 422),
        ("TOO_MANY_REQUESTS", 429),
        ("REQUEST_HEADER_FIELDS_TOO_LARGE", 431),
        ("INTERNAL_SERVER_ERROR", 500),
        ("NOT_IMPLEMENTED", 501),
        ("BAD_GATEWAY", 502),
        ("SERVICE_UNAVAILABLE", 503),
        ("GATEWAY_TIMEOUT", 504),
        ("INSUFFICIENT_STORAGE", 507),
    ];
    let code = codes.iter().find(|(n, _)| *n == name).map(|(_, c)| *c);
    Some(code.unwrap_or_else(|| panic!("docs_links: add StatusCode::{name} to the test's table")))
}

/// `f(x)` -> `f`: an arm that hands the error to another mapping function.
fn delegate(value: &str) -> Option<&str> {
    let (name, rest) = value.split_once('(')?;
    let ident = !name.is_empty() && name.chars().all(|c| c.is_alphanumeric() || c == '_');
    (ident && rest.ends_with(')') && !rest.contains('(')).then_some(name)
}

/// Every `error_type` the type function `types` can return, with the status its paired
/// function `statuses` gives the same variants, following the delegations of both.
fn resolve(
    fns: &BTreeMap<String, (String, String)>,
    types: &str,
    statuses: &str,
    out: &mut BTreeMap<String, BTreeSet<u16>>,
) {
    let arms_of = |name: &str| {
        let (_, body) = fns.get(name).unwrap_or_else(|| panic!("error.rs: no fn {name}"));
        match_arms(body, name)
    };
    let (type_arms, status_arms) = (arms_of(types), arms_of(statuses));
    for arm in &type_arms {
        for key in alternatives(&arm.pattern) {
            let status = value_for(&status_arms, &key)
                .unwrap_or_else(|| panic!("error.rs: {statuses} has no arm for {key} (from {types})"));
            if let Some(name) = arm.value.strip_prefix('"').and_then(|v| v.strip_suffix('"')) {
                let code = status_code(status)
                    .unwrap_or_else(|| panic!("error.rs: {statuses}: cannot read a status from {status:?} for {key}"));
                out.entry(name.to_string()).or_default().insert(code);
            } else {
                let (Some(t), Some(s)) = (delegate(&arm.value), delegate(status)) else {
                    panic!(
                        "error.rs: {types}: {key} => {:?} / {statuses}: {status:?} is neither a literal nor a call",
                        arm.value
                    )
                };
                resolve(fns, t, s, out);
            }
        }
    }
}

/// error_type -> statuses, as `ApiError::error_type` and `ApiError::status` give them.
fn code_error_types() -> BTreeMap<String, BTreeSet<u16>> {
    let src = strip_comments(&read(&root().join("src/server/error.rs")));
    let fns = functions(&src);
    let (returns, _) = fns.get("error_type").expect("error.rs: fn error_type (ApiError's) is the root");
    assert_eq!(returns, "&'static str");
    let mut out = BTreeMap::new();
    resolve(&fns, "error_type", "status", &mut out);
    // Every type literal of the file was reached: no mapping function left out.
    let literals: BTreeSet<String> =
        src.match_indices("=> \"").map(|(i, _)| src[i + 4..].chars().take_while(|&c| c != '"').collect()).collect();
    let reached: BTreeSet<String> = out.keys().cloned().collect();
    assert_eq!(literals, reached, "error.rs: type literals the walk from ApiError::error_type did not reach");
    out
}

/// error_type -> statuses, from the table under docs/api.md's `Errors` heading (the
/// columns `status` and `error_type`; every code span of the error_type cell is a type).
fn documented_error_types() -> BTreeMap<String, BTreeSet<u16>> {
    let text = read(&root().join("docs/api.md"));
    let lines = prose_lines(&text);
    let heading = lines
        .iter()
        .position(|(_, l)| l.starts_with('#') && slug(l.trim_start_matches('#')) == "errors")
        .expect("docs/api.md has an `Errors` heading");
    let table: Vec<&str> = lines[heading + 1..]
        .iter()
        .map(|(_, l)| l.trim())
        .skip_while(|l| !l.starts_with('|'))
        .take_while(|l| l.starts_with('|'))
        .collect();
    assert!(table.len() > 2, "docs/api.md: no table under `Errors`");
    let cells = |row: &str| -> Vec<String> {
        row.trim_matches('|').split('|').map(|c| c.trim().trim_matches('`').to_string()).collect()
    };
    let header = cells(table[0]);
    let column = |name: &str| {
        header.iter().position(|h| h == name).unwrap_or_else(|| panic!("docs/api.md: error table has no {name} column"))
    };
    let (status_col, type_col) = (column("status"), column("error_type"));
    let mut out: BTreeMap<String, BTreeSet<u16>> = BTreeMap::new();
    for row in &table[2..] {
        let raw: Vec<&str> = row.trim_matches('|').split('|').collect();
        let status: u16 = raw[status_col]
            .trim()
            .parse()
            .unwrap_or_else(|_| panic!("docs/api.md: status {:?} is not a number in {row}", raw[status_col]));
        let names: Vec<&str> = raw[type_col].split('`').skip(1).step_by(2).collect();
        assert!(!names.is_empty(), "docs/api.md: no `error_type` in {row}");
        for name in names {
            out.entry(name.to_string()).or_default().insert(status);
        }
    }
    out
}

#[test]
fn the_error_table_is_the_codes() {
    let code = code_error_types();
    assert!(code.len() > 20, "only {} error types read from error.rs: is the parser broken?", code.len());
    let docs = documented_error_types();
    let mut wrong = Vec::new();
    for (name, statuses) in &code {
        match docs.get(name) {
            None => wrong.push(format!("`{name}` ({statuses:?}) is missing from docs/api.md's error table")),
            Some(d) if d != statuses => {
                wrong.push(format!("`{name}`: docs/api.md says {d:?}, src/server/error.rs gives {statuses:?}"))
            }
            _ => {}
        }
    }
    for name in docs.keys().filter(|n| !code.contains_key(*n)) {
        wrong.push(format!("`{name}` is in docs/api.md's error table but src/server/error.rs never emits it"));
    }
    assert!(wrong.is_empty(), "docs/api.md's error table and src/server/error.rs disagree:\n{}", wrong.join("\n"));
}

#[test]
fn the_parsers_read_what_they_should() {
    assert_eq!(without_code_spans("a `[x](y)` b [c](d.md)"), "a  b [c](d.md)");
    assert_eq!(link_targets("![v](docs/viewer.png) and [t](a.md#x \"title\")"), ["docs/viewer.png", "a.md#x"]);
    assert_eq!(slug(" The two commands"), "the-two-commands");
    assert_eq!(slug("Docker Compose (replicas)"), "docker-compose-replicas");
    assert_eq!(slug("`serve` flags, and more"), "serve-flags-and-more");
    assert!(anchors("# A\n## A\n```\n# B\n```\n").into_iter().eq(["a", "a-1"]));
    assert_eq!(alternatives("Store(StoreError::Database(_) | StoreError::LeaseLost(_)) | Model(_)").len(), 3);
    assert!(covers("Store(_)", "Store(StoreError::Replay{..})"));
    assert!(!covers("Store(StoreError::Database(_))", "Store(StoreError::LeaseLost(_))"));
    assert!(covers("ViewerError::ThumbnailNotFound{..}", "ViewerError::ThumbnailNotFound{..}"));
    assert_eq!(status_code("StatusCode::from_u16(499).unwrap_or(StatusCode::BAD_REQUEST)"), Some(499));
    assert_eq!(status_code("StatusCode::CONFLICT"), Some(409));
}
