//! The library's top-level modules and folders are layers: the top-level
//! modules (the engine imports none of the others), the engine's six
//! folders, lowest first, and the service's floors. Each imports only what
//! lies below it, nothing below the service's HTTP floor knows HTTP, no
//! two modules of the library import each other, directly or round a longer
//! cycle, and the outside enters the engine only by its front door. A
//! fitness function over the source text — rustc allows all of it, so
//! nothing else would notice when a change breaks a rule.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Lowest first. An engine folder may import any folder before it here.
const LAYERS: [&str; 6] = ["num", "expr", "nn", "model", "verify", "learn"];

/// The crate's other top-level modules; the engine must import none of them.
const OUTSIDE_ENGINE: [&str; 4] = ["export", "service", "plot", "sim"];

/// What each top-level module of the library may import besides itself.
const TOP_LEVEL: [(&str, &[&str]); 5] = [
    ("engine", &[]),
    ("sim", &["engine"]),
    ("export", &["engine"]),
    ("plot", &["engine"]),
    ("service", &["engine", "sim", "export", "plot"]),
];

/// The service's floors, lowest first: a floor imports only the floors
/// before it. Everything else at the service's top (`app`, `cli`, `config`,
/// `telemetry`, `mod.rs`) may import any floor, and no floor names it.
const FLOORS: [&str; 4] = ["store", "metrics", "run", "http"];

/// What only the HTTP floor and the top may name: the web framework, its
/// layers and server, and status codes.
const HTTP_NAMES: [&str; 6] = [
    "axum",
    "tower",
    "tower_http",
    "hyper",
    "StatusCode",
    "IntoResponse",
];

/// A module as a path below the crate root: `["engine", "verify", "certify"]`,
/// `["service", "http"]` for a folder's `mod.rs`, `[]` for `lib.rs`.
type ModPath = Vec<String>;

/// Every `crate::…` and `super::…` path a file names, resolved to a path
/// below the crate root.
fn references(module: &ModPath, source: &str) -> Vec<ModPath> {
    let mut found = Vec::new();
    // A file's inline test module is one level deeper: its `super` is the
    // file itself, so only the text before it resolves `super` as the file's.
    let before_tests = source.split("#[cfg(test)]").next().unwrap_or("");
    for (n, line) in code_lines(source) {
        for (i, _) in line.match_indices("crate::") {
            found.extend(expand(&[], &line[i + "crate::".len()..]));
        }
        for (i, _) in line.match_indices("super::") {
            let in_tests = n >= before_tests.lines().count();
            if in_tests || line[..i].ends_with("super::") || line[..i].ends_with("crate::") {
                continue;
            }
            let rest = &line[i + "super::".len()..];
            // `super` of `verify/certify.rs` (module verify::certify) and of
            // `verify/mod.rs` (module verify) is one step up either way.
            let mut base = module.clone();
            base.pop();
            let mut rest = rest;
            while let Some(r) = rest.strip_prefix("super::") {
                base.pop();
                rest = r;
            }
            // `use super::*` in a file's test module names the file itself.
            if rest.starts_with('*') {
                continue;
            }
            found.extend(expand(&base, rest));
        }
    }
    found
}

/// The lines that are code, numbered, without comment lines.
fn code_lines(source: &str) -> impl Iterator<Item = (usize, &str)> {
    source
        .lines()
        .map(str::trim)
        .enumerate()
        .filter(|(_, line)| !line.starts_with("//"))
}

/// `a::b::{c, d::e}` below `base` → the module paths `base/a/b/c`,
/// `base/a/b/d`; identifiers that are items rather than modules are harmless
/// extra segments, cut off by the comparisons below.
fn expand(base: &[String], path: &str) -> Vec<ModPath> {
    let mut segments = base.to_vec();
    let mut rest = path;
    loop {
        if let Some(group) = rest.strip_prefix('{') {
            let inner = &group[..matching_brace(group)];
            return split_top_level(inner)
                .into_iter()
                .flat_map(|item| expand(&segments, item.trim()))
                .collect();
        }
        let name = ident(rest);
        if name.is_empty() || name == "self" {
            return vec![segments];
        }
        rest = &rest[name.len()..];
        segments.push(name);
        match rest.strip_prefix("::") {
            Some(r) => rest = r,
            None => return vec![segments],
        }
    }
}

fn ident(s: &str) -> String {
    s.chars()
        .take_while(|c| c.is_alphanumeric() || *c == '_')
        .collect()
}

fn matching_brace(s: &str) -> usize {
    let mut depth = 0;
    for (i, c) in s.char_indices() {
        match c {
            '{' => depth += 1,
            '}' if depth == 0 => return i,
            '}' => depth -= 1,
            _ => {}
        }
    }
    s.len()
}

fn split_top_level(s: &str) -> Vec<&str> {
    let (mut depth, mut start, mut items) = (0, 0, Vec::new());
    for (i, c) in s.char_indices() {
        match c {
            '{' => depth += 1,
            '}' => depth -= 1,
            ',' if depth == 0 => {
                items.push(&s[start..i]);
                start = i + 1;
            }
            _ => {}
        }
    }
    items.push(&s[start..]);
    items
}

/// `path` without its first segment when that is `root`.
fn below<'a>(root: &str, path: &'a [String]) -> Option<&'a [String]> {
    path.split_first()
        .filter(|(first, _)| first.as_str() == root)
        .map(|(_, rest)| rest)
}

fn rank(layer: Option<&String>) -> usize {
    match layer {
        Some(name) => LAYERS
            .iter()
            .position(|l| l == name)
            .unwrap_or_else(|| panic!("folder `{name}` is not in LAYERS")),
        None => LAYERS.len(),
    }
}

/// What one engine file (`module` below `engine`) may not import, in
/// words; empty when it keeps the rule.
fn engine_violations(module: &[String], refs: &[ModPath]) -> Vec<String> {
    let own = rank(module.first());
    let mut wrong = Vec::new();
    for target in refs {
        let Some(target) = below("engine", target) else {
            if let Some(root) = target
                .first()
                .filter(|r| OUTSIDE_ENGINE.contains(&r.as_str()))
            {
                wrong.push(format!("imports crate::{root} from inside the engine"));
            }
            continue;
        };
        let layer = target.first().filter(|l| LAYERS.contains(&l.as_str()));
        let higher = match layer {
            Some(_) => rank(layer) > own,
            // An item of the engine's own mod.rs (or a re-export there).
            None => !module.is_empty(),
        };
        if higher {
            wrong.push(format!(
                "imports engine::{} from a lower layer",
                target.join("::")
            ));
        }
    }
    wrong
}

/// The floor of a service module: its position in [`FLOORS`], or
/// `FLOORS.len()` for the top.
fn floor(first: Option<&String>) -> usize {
    first
        .and_then(|name| FLOORS.iter().position(|f| f == name))
        .unwrap_or(FLOORS.len())
}

/// What one service file (`module` below `service`, its text `source`) may
/// not import or name, in words; empty when it keeps the rules.
fn service_violations(module: &[String], refs: &[ModPath], source: &str) -> Vec<String> {
    let own = floor(module.first());
    if own == FLOORS.len() {
        return Vec::new();
    }
    let mut wrong = Vec::new();
    for target in refs.iter().filter_map(|t| below("service", t)) {
        let theirs = floor(target.first());
        if theirs == FLOORS.len() {
            wrong.push(format!(
                "names service::{}, the top, from a floor",
                target.join("::")
            ));
        } else if theirs > own {
            wrong.push(format!(
                "imports service::{} from a lower floor",
                target.join("::")
            ));
        }
    }
    let http = floor(Some(&"http".to_string()));
    if own < http {
        for name in names(source).intersection(&HTTP_NAMES.iter().map(|n| n.to_string()).collect())
        {
            wrong.push(format!("names `{name}` below the HTTP floor"));
        }
    }
    wrong
}

/// The identifiers of a file's code (comments left out).
fn names(source: &str) -> BTreeSet<String> {
    code_lines(source)
        .flat_map(|(_, line)| {
            let code = line.split("//").next().unwrap_or("");
            code.split(|c: char| !(c.is_alphanumeric() || c == '_'))
                .filter(|word| !word.is_empty())
                .map(String::from)
                .collect::<Vec<_>>()
        })
        .collect()
}

/// Every file of the library (`src/` without the binary's `main.rs` and
/// `cli/`), as its module path and text.
fn library_sources() -> Vec<(ModPath, String)> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    collect(&root, &mut files);
    files
        .into_iter()
        .filter_map(|path| {
            let rel = path.strip_prefix(&root).unwrap().with_extension("");
            let mut module: ModPath = rel
                .components()
                .map(|c| c.as_os_str().to_string_lossy().into_owned())
                .collect();
            if matches!(module.first().map(String::as_str), Some("main" | "cli")) {
                return None;
            }
            if matches!(module.last().map(String::as_str), Some("mod" | "lib")) {
                module.pop();
            }
            Some((module, std::fs::read_to_string(&path).unwrap()))
        })
        .collect()
}

fn collect(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            collect(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// What one file of the top-level module `root` may not import, in words.
fn top_level_violations(root: &str, refs: &[ModPath]) -> Vec<String> {
    let (_, allowed) = TOP_LEVEL
        .iter()
        .find(|(name, _)| *name == root)
        .unwrap_or_else(|| panic!("top-level module `{root}` is not in TOP_LEVEL"));
    refs.iter()
        .filter_map(|target| target.first())
        .filter(|name| name.as_str() != root && !allowed.contains(&name.as_str()))
        .filter(|name| TOP_LEVEL.iter().any(|(top, _)| top == name))
        .map(|name| format!("imports crate::{name}"))
        .collect()
}

#[test]
fn every_top_level_module_imports_only_the_modules_it_may() {
    let mut wrong = Vec::new();
    for (module, source) in library_sources() {
        let Some(root) = module.first() else {
            continue;
        };
        for why in top_level_violations(root, &references(&module, &source)) {
            wrong.push(format!("{}: {why}", module.join("::")));
        }
    }
    assert!(
        wrong.is_empty(),
        "import rule broken:\n{}",
        wrong.join("\n")
    );
}

#[test]
fn every_engine_module_imports_only_layers_below_its_own() {
    let mut wrong = Vec::new();
    for (module, source) in library_sources() {
        let Some(inner) = below("engine", &module) else {
            continue;
        };
        for why in engine_violations(inner, &references(&module, &source)) {
            wrong.push(format!("{}: {why}", module.join("::")));
        }
    }
    assert!(wrong.is_empty(), "layer rule broken:\n{}", wrong.join("\n"));
}

#[test]
fn every_service_floor_imports_only_floors_below_it_and_knows_no_http_below_http() {
    let mut wrong = Vec::new();
    for (module, source) in library_sources() {
        let Some(inner) = below("service", &module) else {
            continue;
        };
        for why in service_violations(inner, &references(&module, &source), &source) {
            wrong.push(format!("{}: {why}", module.join("::")));
        }
    }
    assert!(wrong.is_empty(), "floor rule broken:\n{}", wrong.join("\n"));
}

/// The engine's front door, what the outside names of it (`engine::*`,
/// from `src/` outside the engine, `tests/`, `benches/` and `examples/`):
/// the items and re-exports of `engine/mod.rs`, never a path through one of
/// its folders; `engine::internals`, what white-box tests and kernel
/// benches measure, only where `white_box`. Each such path found in
/// `source`, in words.
fn deep_engine_paths(source: &str, white_box: bool) -> Vec<String> {
    // The code as one text, so that a `use` group over several lines is
    // read whole.
    let code: Vec<&str> = code_lines(source)
        .map(|(_, line)| line.split("//").next().unwrap_or(""))
        .collect();
    let code = code.join("\n");
    let mut wrong = Vec::new();
    for (i, _) in code.match_indices("engine::") {
        let before = code[..i].chars().next_back();
        if before.is_some_and(|c| c.is_alphanumeric() || c == '_') {
            continue;
        }
        for path in expand(&[], &code[i + "engine::".len()..]) {
            // `engine::verify` alone is the front door's function.
            let through = path.len() > 1 || path.first().is_some_and(|l| l != "verify");
            let first = path.first().map(String::as_str);
            if through && first.is_some_and(|l| LAYERS.contains(&l)) {
                wrong.push(format!(
                    "names engine::{} beyond the front door",
                    path.join("::")
                ));
            } else if first == Some("internals") && !white_box {
                wrong.push(format!(
                    "names engine::{}, which only tests and benches may",
                    path.join("::")
                ));
            }
        }
    }
    wrong
}

/// Every Rust file outside the engine, relative to the crate root, with
/// its text: the rest of `src/`, the binary, the tests (this checker
/// aside: its samples name deep paths on purpose), benches and examples.
fn outside_engine_sources() -> Vec<(String, String)> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = Vec::new();
    for dir in ["src", "tests", "benches", "examples"] {
        collect(&root.join(dir), &mut files);
    }
    files
        .into_iter()
        .filter(|path| !path.starts_with(root.join("src/engine")))
        .filter(|path| *path != root.join("tests/layers.rs"))
        .map(|path| {
            let text = std::fs::read_to_string(&path).unwrap();
            let rel = path.strip_prefix(root).unwrap().display().to_string();
            (rel, text)
        })
        .collect()
}

#[test]
fn the_outside_enters_the_engine_only_by_its_front_door() {
    let mut wrong = Vec::new();
    for (file, source) in outside_engine_sources() {
        let white_box = file.starts_with("tests/") || file.starts_with("benches/");
        for why in deep_engine_paths(&source, white_box) {
            wrong.push(format!("{file}: {why}"));
        }
    }
    assert!(
        wrong.is_empty(),
        "front door rule broken:\n{}",
        wrong.join("\n")
    );
}

/// Edges between the library's files (a folder's `mod.rs` counts as its
/// folder), from each to the module it names.
fn edges(sources: &[(ModPath, String)]) -> BTreeMap<ModPath, BTreeSet<ModPath>> {
    let modules: BTreeSet<&ModPath> = sources.iter().map(|(m, _)| m).collect();
    let mut edges: BTreeMap<ModPath, BTreeSet<ModPath>> = BTreeMap::new();
    for (module, source) in sources {
        for target in references(module, source) {
            // The longest prefix of the path that is a module of ours.
            let hit = (1..=target.len())
                .rev()
                .map(|n| target[..n].to_vec())
                .find(|prefix| modules.contains(prefix));
            if let Some(hit) = hit.filter(|h| h != module && !module.starts_with(h)) {
                edges.entry(module.clone()).or_default().insert(hit);
            }
        }
    }
    edges
}

/// No cycle anywhere in the library: inside the engine, inside the
/// service, and between the top-level modules.
#[test]
fn no_two_library_modules_import_each_other() {
    if let Some(cycle) = find_cycle(&edges(&library_sources())) {
        let names: Vec<String> = cycle.iter().map(|m| m.join("::")).collect();
        panic!("module cycle: {}", names.join(" → "));
    }
}

fn find_cycle(edges: &BTreeMap<ModPath, BTreeSet<ModPath>>) -> Option<Vec<ModPath>> {
    fn visit(
        node: &ModPath,
        edges: &BTreeMap<ModPath, BTreeSet<ModPath>>,
        stack: &mut Vec<ModPath>,
        done: &mut BTreeSet<ModPath>,
    ) -> Option<Vec<ModPath>> {
        if let Some(at) = stack.iter().position(|m| m == node) {
            let mut cycle = stack[at..].to_vec();
            cycle.push(node.clone());
            return Some(cycle);
        }
        if !done.insert(node.clone()) {
            return None;
        }
        stack.push(node.clone());
        for next in edges.get(node).into_iter().flatten() {
            if let Some(cycle) = visit(next, edges, stack, done) {
                return Some(cycle);
            }
        }
        stack.pop();
        None
    }
    let mut done = BTreeSet::new();
    edges
        .keys()
        .find_map(|start| visit(start, edges, &mut Vec::new(), &mut done))
}

fn module(path: &str) -> ModPath {
    path.split("::").map(String::from).collect()
}

/// The engine's checks above must be able to fail: these are the mistakes
/// they guard.
#[test]
fn the_rule_catches_an_upward_import_and_a_cycle() {
    let num = module("engine::num::grid");
    let check = |module: &ModPath, line: &str| {
        engine_violations(&module[1..], &references(module, line)).len()
    };
    assert_eq!(
        check(&num, "use crate::engine::verify::certify::Certifier;"),
        1
    );
    let grouped = "use crate::engine::{num::sets::BoxN, model::job::Job};";
    assert_eq!(check(&num, grouped), 1, "{grouped}");
    assert_eq!(check(&num, "use crate::engine::EngineError;"), 1);
    assert_eq!(check(&num, "use crate::service::store::Database;"), 1);
    assert_eq!(check(&module("engine::verify"), "use super::Progress;"), 1);

    let certify = module("engine::verify::certify");
    assert_eq!(check(&certify, "use crate::engine::num::grid::Grid;"), 0);
    let sibling = references(&module("engine::expr::eval"), "use super::tape::Op;");
    assert_eq!(sibling, vec![module("engine::expr::tape::Op")]);

    let (a, b) = (module("engine::verify::a"), module("engine::verify::b"));
    let edges = BTreeMap::from([
        (a.clone(), BTreeSet::from([b.clone()])),
        (b.clone(), BTreeSet::from([a.clone()])),
    ]);
    assert!(find_cycle(&edges).is_some());
    assert!(find_cycle(&BTreeMap::from([(a, BTreeSet::from([b]))])).is_none());

    let plot = references(&module("plot::state"), "use crate::service::Settings;");
    assert_eq!(top_level_violations("plot", &plot).len(), 1);
    let engine = references(&module("plot::state"), "use crate::engine::Certificate;");
    assert!(top_level_violations("plot", &engine).is_empty());
}

/// The front door's check must be able to fail: deep paths as tests,
/// the service and the binary write them.
#[test]
fn the_front_door_rule_catches_a_deep_engine_path() {
    let deep = [
        "use cbc_transfer::engine::verify::certify::Certifier;",
        "use crate::engine::model::problem::summarize;",
        "use cbc_transfer::engine::{self, Job, verify::{constants, source_check}};",
        "let t = engine::learn::train::Trainer::new(&job, &c, &s);",
        "use cbc_transfer::engine::learn;",
        "use cbc_transfer::engine::{\n    self, Job,\n    verify::{constants, source_check},\n};",
    ];
    for line in deep {
        assert!(!deep_engine_paths(line, true).is_empty(), "{line}");
    }
    let white_box = "use cbc_transfer::engine::internals::{Certifier, constants};";
    assert_eq!(deep_engine_paths(white_box, false).len(), 2, "{white_box}");
    assert!(deep_engine_paths(white_box, true).is_empty(), "{white_box}");
    let front = [
        "use cbc_transfer::engine::{self, CheckReport, Job, Verdict};",
        "let r = engine::check(&job, None, &cancel);",
        "let c = engine::verify(&job, &k, json!({}), None, &cancel);",
        "// engine::verify::certify is where the local pass lives",
        "let engine_verify::x = 1; my_engine::verify::f();",
    ];
    for line in front {
        assert!(deep_engine_paths(line, false).is_empty(), "{line}");
    }
}

/// The service's checks must be able to fail too.
#[test]
fn the_floor_rule_catches_an_upward_import_the_top_http_below_http_and_a_cycle() {
    let check = |path: &str, source: &str| {
        let module = module(path);
        service_violations(&module[1..], &references(&module, source), source)
    };
    let store = "service::store::deployments";
    assert_eq!(
        check(store, "use crate::service::http::error::ServiceError;").len(),
        1
    );
    assert_eq!(
        check(store, "use crate::service::metrics::Metrics;").len(),
        1
    );
    assert_eq!(
        check("service::run::worker", "use crate::service::Settings;").len(),
        1
    );
    let grouped = "use crate::service::{store::Database, http::state::AppState};";
    assert_eq!(check("service::run::sweep", grouped).len(), 1);
    assert_eq!(
        check("service::store", "use super::config::Settings;").len(),
        1
    );
    let framework = "use axum::http::StatusCode;\nfn f() -> StatusCode { StatusCode::OK }";
    assert_eq!(check("service::run::snapshot", framework).len(), 2);
    assert!(check("service::run::snapshot", "// axum answers StatusCode::OK").is_empty());

    assert!(check("service::http::jobs", framework).is_empty());
    assert!(check("service::http::jobs", "use crate::service::run::RunError;").is_empty());
    assert!(check("service::metrics", "use crate::service::store::JobStatus;").is_empty());
    assert!(check("service::app", "use crate::service::http::router;").is_empty());

    let sources = vec![
        (
            module("service::http::control"),
            "use crate::service::http::deployments::existing_name;".to_string(),
        ),
        (
            module("service::http::deployments"),
            "use super::control::ControlAnswer;".to_string(),
        ),
    ];
    assert!(find_cycle(&edges(&sources)).is_some());
    assert!(find_cycle(&edges(&sources[..1])).is_none());
}
