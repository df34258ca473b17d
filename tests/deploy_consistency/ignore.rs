//! The build context's filter and the files the build needs.

use std::collections::BTreeMap;
use std::path::Path;

use crate::read;

/// The build context's filter, as BuildKit applies it: the last pattern that
/// matches a path or one of its parent directories decides.
pub(crate) struct DockerIgnore {
    patterns: Vec<(bool, Vec<String>)>,
}

impl DockerIgnore {
    pub(crate) fn parse(text: &str) -> DockerIgnore {
        let patterns = text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty() && !l.starts_with('#'))
            .map(|line| {
                let (negated, pattern) = match line.strip_prefix('!') {
                    Some(p) => (true, p.trim()),
                    None => (false, line),
                };
                let segments = pattern
                    .split('/')
                    .filter(|s| !s.is_empty() && *s != ".")
                    .map(String::from)
                    .collect();
                (negated, segments)
            })
            .collect();
        DockerIgnore { patterns }
    }

    pub(crate) fn excludes(&self, path: &str) -> bool {
        let segments: Vec<&str> = path.split('/').collect();
        let mut excluded = false;
        for (negated, pattern) in &self.patterns {
            if (1..=segments.len()).any(|n| glob(pattern, &segments[..n])) {
                excluded = !negated;
            }
        }
        excluded
    }
}

pub(crate) fn glob(pattern: &[String], path: &[&str]) -> bool {
    match pattern.split_first() {
        None => path.is_empty(),
        Some((first, rest)) if first == "**" => (0..=path.len()).any(|i| glob(rest, &path[i..])),
        Some((first, rest)) => {
            !path.is_empty()
                && wildcard(first.as_bytes(), path[0].as_bytes())
                && glob(rest, &path[1..])
        }
    }
}

pub(crate) fn wildcard(pattern: &[u8], name: &[u8]) -> bool {
    match pattern.split_first() {
        None => name.is_empty(),
        Some((b'*', rest)) => (0..=name.len()).any(|i| wildcard(rest, &name[i..])),
        Some((b'?', rest)) => !name.is_empty() && wildcard(rest, &name[1..]),
        Some((c, rest)) => name.first() == Some(c) && wildcard(rest, &name[1..]),
    }
}

/// Files below `dir`, relative to the crate, with `/` separators.
pub(crate) fn files_below(dir: &str) -> Vec<String> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = Vec::new();
    let mut pending = vec![root.join(dir)];
    while let Some(dir) = pending.pop() {
        for entry in std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
            let path = entry.unwrap().path();
            if path.is_dir() {
                pending.push(path);
            } else {
                let relative = path.strip_prefix(root).unwrap();
                files.push(relative.to_string_lossy().replace('\\', "/"));
            }
        }
    }
    files
}

/// The files of the targets Cargo.toml declares with `[[bench]]`, `[[test]]`,
/// `[[example]]` or `[[bin]]`: cargo refuses the manifest if one is missing,
/// whereas targets it only discovers may be absent.
pub(crate) fn declared_target_files() -> Vec<String> {
    let manifest = read("Cargo.toml");
    let mut targets: Vec<(String, BTreeMap<String, String>)> = Vec::new();
    let mut in_target = false;
    for line in manifest.lines().map(str::trim) {
        if let Some(kind) = line.strip_prefix("[[").and_then(|l| l.strip_suffix("]]")) {
            targets.push((kind.trim().to_string(), BTreeMap::new()));
            in_target = true;
        } else if line.starts_with('[') {
            in_target = false;
        } else if let (true, Some((key, value))) = (in_target, line.split_once('=')) {
            let value = value.trim().trim_matches('"').to_string();
            targets
                .last_mut()
                .unwrap()
                .1
                .insert(key.trim().to_string(), value);
        }
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    targets
        .into_iter()
        .map(|(kind, keys)| {
            if let Some(path) = keys.get("path") {
                return path.clone();
            }
            let dir = match kind.as_str() {
                "bench" => "benches",
                "test" => "tests",
                "example" => "examples",
                "bin" => "src/bin",
                other => panic!("Cargo.toml: unexpected [[{other}]]"),
            };
            let name = &keys[&"name".to_string()];
            let single = format!("{dir}/{name}.rs");
            if root.join(&single).exists() {
                single
            } else {
                format!("{dir}/{name}/main.rs")
            }
        })
        .collect()
}
