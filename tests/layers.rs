//! The engine's folders are layers: each imports only the folders below it,
//! and no two modules import each other, directly or round a longer cycle.
//! A fitness function over the source text — rustc allows both, so nothing
//! else would notice when a change breaks the rule.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Lowest first. A folder may import any folder before it in this list.
const LAYERS: [&str; 6] = ["num", "expr", "nn", "model", "verify", "learn"];

/// The crate's other top-level modules; the engine must import none of them.
const OUTSIDE_ENGINE: [&str; 5] = ["cli", "export", "service", "plot", "sim"];

/// A module of the engine as a path below `engine`: `["verify", "certify"]`,
/// `["verify"]` for a folder's `mod.rs`, `[]` for the engine's own `mod.rs`.
type ModPath = Vec<String>;

fn rank(layer: Option<&String>) -> usize {
    match layer {
        Some(name) => LAYERS
            .iter()
            .position(|l| l == name)
            .unwrap_or_else(|| panic!("folder `{name}` is not in LAYERS")),
        None => LAYERS.len(),
    }
}

/// Every `crate::engine::…` and `super::…` path a file names, resolved to a
/// module path, with the `crate::…` roots outside the engine kept as
/// `["..", root]`.
fn references(module: &ModPath, source: &str) -> Vec<ModPath> {
    let mut found = Vec::new();
    // A file's inline test module is one level deeper: its `super` is the
    // file itself, so only the text before it resolves `super` as the file's.
    let before_tests = source.split("#[cfg(test)]").next().unwrap_or("");
    for (n, line) in source.lines().map(str::trim).enumerate() {
        if line.starts_with("//") {
            continue;
        }
        for (i, _) in line.match_indices("crate::") {
            let rest = &line[i + "crate::".len()..];
            match rest.strip_prefix("engine::") {
                Some(inner) => found.extend(expand(&[], inner)),
                None => found.push(vec!["..".into(), ident(rest)]),
            }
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

/// What one file may not import, in words; empty when it keeps the rule.
fn violations(module: &ModPath, refs: &[ModPath]) -> Vec<String> {
    let own = rank(module.first());
    let mut wrong = Vec::new();
    for target in refs {
        if target.first().map(String::as_str) == Some("..") {
            if OUTSIDE_ENGINE.contains(&target[1].as_str()) {
                wrong.push(format!(
                    "imports crate::{} from inside the engine",
                    target[1]
                ));
            }
            continue;
        }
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

fn engine_sources() -> Vec<(ModPath, String)> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("src/engine");
    let mut files = Vec::new();
    collect(&root, &mut files);
    files
        .into_iter()
        .map(|path| {
            let rel = path.strip_prefix(&root).unwrap().with_extension("");
            let mut module: ModPath = rel
                .components()
                .map(|c| c.as_os_str().to_string_lossy().into_owned())
                .collect();
            if module.last().map(String::as_str) == Some("mod") {
                module.pop();
            }
            (module, std::fs::read_to_string(&path).unwrap())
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

#[test]
fn every_engine_module_imports_only_layers_below_its_own() {
    let mut wrong = Vec::new();
    for (module, source) in engine_sources() {
        let refs = references(&module, &source);
        for why in violations(&module, &refs) {
            wrong.push(format!("engine::{}: {why}", module.join("::")));
        }
    }
    assert!(wrong.is_empty(), "layer rule broken:\n{}", wrong.join("\n"));
}

/// Edges between the files of the engine (a folder's `mod.rs` counts as
/// its folder), and a search for a cycle among them.
#[test]
fn no_two_engine_modules_import_each_other() {
    let sources = engine_sources();
    let modules: BTreeSet<ModPath> = sources.iter().map(|(m, _)| m.clone()).collect();
    let mut edges: BTreeMap<ModPath, BTreeSet<ModPath>> = BTreeMap::new();
    for (module, source) in &sources {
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
    if let Some(cycle) = find_cycle(&edges) {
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

/// The checks above must be able to fail: these are the mistakes they guard.
#[test]
fn the_rule_catches_an_upward_import_and_a_cycle() {
    let num = module("num::grid");
    let upward = references(&num, "use crate::engine::verify::certify::Certifier;");
    assert_eq!(violations(&num, &upward).len(), 1);
    let grouped = references(
        &num,
        "use crate::engine::{num::sets::BoxN, model::job::Job};",
    );
    assert_eq!(violations(&num, &grouped).len(), 1, "{grouped:?}");
    let to_root = references(&num, "use crate::engine::EngineError;");
    assert_eq!(violations(&num, &to_root).len(), 1);
    let outside = references(&num, "use crate::service::db::Db;");
    assert_eq!(violations(&num, &outside).len(), 1);
    let folder_root = module("verify");
    let via_super = references(&folder_root, "use super::Progress;");
    assert_eq!(violations(&folder_root, &via_super).len(), 1);

    let downward = references(
        &module("verify::certify"),
        "use crate::engine::num::grid::Grid;",
    );
    assert!(violations(&module("verify::certify"), &downward).is_empty());
    let sibling = references(&module("expr::eval"), "use super::tape::Op;");
    assert_eq!(sibling, vec![module("expr::tape::Op")]);

    let (a, b) = (module("verify::a"), module("verify::b"));
    let edges = BTreeMap::from([
        (a.clone(), BTreeSet::from([b.clone()])),
        (b.clone(), BTreeSet::from([a.clone()])),
    ]);
    assert!(find_cycle(&edges).is_some());
    assert!(find_cycle(&BTreeMap::from([(a, BTreeSet::from([b]))])).is_none());
}
