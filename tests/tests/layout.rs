//! The house stays in order: no crate has an import circle between its modules. A module's
//! imports are the `crate::…` and `super::…` paths of its code (tests aside), each resolved to
//! the module file it names; a circle is a path of imports that comes back to where it started.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use integration_tests::repo_root;

type Module = Vec<String>;

/// Every module of a crate's `src/`, by its path (`run::supervise`), with its file.
fn modules(src: &Path) -> BTreeMap<Module, PathBuf> {
    let mut out = BTreeMap::new();
    let mut dirs = vec![src.to_path_buf()];
    while let Some(dir) = dirs.pop() {
        for entry in std::fs::read_dir(&dir).expect("src dir").flatten() {
            let path = entry.path();
            if path.is_dir() {
                dirs.push(path);
                continue;
            }
            if path.extension().is_none_or(|e| e != "rs") {
                continue;
            }
            let rel = path
                .strip_prefix(src)
                .expect("under src")
                .with_extension("");
            let mut parts: Module = rel.iter().map(|p| p.to_string_lossy().into()).collect();
            if ["mod", "lib", "main"].contains(&parts.last().expect("a name").as_str()) {
                parts.pop();
            }
            out.insert(parts, path);
        }
    }
    out
}

/// The module a path names: its longest prefix that is a module.
fn resolve(modules: &BTreeMap<Module, PathBuf>, path: &[String]) -> Module {
    (0..=path.len())
        .rev()
        .map(|n| path[..n].to_vec())
        .find(|p| modules.contains_key(p))
        .unwrap_or_default()
}

/// The identifiers of a path after `crate::` or `super::`, as written; `{a, b::c}` groups give
/// one path each.
fn paths_after(code: &str, keyword: &str) -> Vec<Vec<String>> {
    let mut out = Vec::new();
    let mut rest = code;
    while let Some(i) = rest.find(keyword) {
        let before = rest[..i].chars().last();
        rest = &rest[i + keyword.len()..];
        if before.is_some_and(|c| c.is_alphanumeric() || c == '_') || !rest.starts_with("::") {
            continue;
        }
        let tail = &rest[2..];
        let path: String = tail
            .chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_' || *c == ':')
            .collect();
        let prefix: Vec<String> = path
            .split("::")
            .filter(|s| !s.is_empty())
            .map(String::from)
            .collect();
        match tail[path.len()..].strip_prefix('{') {
            Some(group) => {
                let end = group.find('}').unwrap_or(group.len());
                for item in group[..end].split(',') {
                    let item = item.trim().split("::").map(|s| s.trim().to_string());
                    out.push(prefix.iter().cloned().chain(item).collect());
                }
            }
            None => out.push(prefix),
        }
    }
    out
}

/// Each module's imports within its crate.
fn imports(src: &Path) -> BTreeMap<Module, BTreeSet<Module>> {
    let modules = modules(src);
    let mut graph = BTreeMap::new();
    for (module, file) in &modules {
        let text = std::fs::read_to_string(file).expect("read module");
        let code: String = text
            .split("#[cfg(test)]")
            .next()
            .unwrap_or_default()
            .lines()
            .map(|l| l.split("//").next().unwrap_or_default())
            .collect::<Vec<_>>()
            .join("\n");
        // `super` is the parent module, for a file module and a folder's mod.rs alike.
        let parent: Module = module[..module.len().saturating_sub(1)].to_vec();
        let mut to = BTreeSet::new();
        for (keyword, base) in [("crate", Vec::new()), ("super", parent)] {
            for path in paths_after(&code, keyword) {
                let target = resolve(&modules, &[base.clone(), path].concat());
                if &target != module {
                    to.insert(target);
                }
            }
        }
        graph.insert(module.clone(), to);
    }
    graph
}

/// A circle of imports, if the graph has one.
fn circle(graph: &BTreeMap<Module, BTreeSet<Module>>) -> Option<Vec<Module>> {
    fn visit(
        m: &Module,
        graph: &BTreeMap<Module, BTreeSet<Module>>,
        path: &mut Vec<Module>,
        done: &mut BTreeSet<Module>,
    ) -> Option<Vec<Module>> {
        if let Some(i) = path.iter().position(|p| p == m) {
            return Some(path[i..].to_vec());
        }
        if done.contains(m) {
            return None;
        }
        path.push(m.clone());
        for next in graph.get(m).into_iter().flatten() {
            if let Some(c) = visit(next, graph, path, done) {
                return Some(c);
            }
        }
        path.pop();
        done.insert(m.clone());
        None
    }
    let mut done = BTreeSet::new();
    graph
        .keys()
        .find_map(|m| visit(m, graph, &mut Vec::new(), &mut done))
}

#[test]
fn no_crate_has_an_import_circle() {
    let root = repo_root();
    for krate in [
        "protocol",
        "policy",
        "transport",
        "actor",
        "learner",
        "orchestrator",
        "tests",
    ] {
        let graph = imports(&root.join(krate).join("src"));
        assert!(
            graph.len() > 1 || krate == "tests",
            "{krate}: no modules found"
        );
        if let Some(c) = circle(&graph) {
            let names: Vec<String> = c.iter().map(|m| m.join("::")).collect();
            panic!("{krate} has an import circle: {}", names.join(" -> "));
        }
    }
}

#[test]
fn a_circle_is_found_when_there_is_one() {
    let m = |s: &str| vec![s.to_string()];
    let graph = BTreeMap::from([
        (m("a"), BTreeSet::from([m("b")])),
        (m("b"), BTreeSet::from([m("c")])),
        (m("c"), BTreeSet::from([m("a")])),
    ]);
    assert_eq!(circle(&graph), Some(vec![m("a"), m("b"), m("c")]));
    let tree = BTreeMap::from([
        (m("a"), BTreeSet::from([m("b")])),
        (m("b"), BTreeSet::new()),
    ]);
    assert_eq!(circle(&tree), None);
    let paths = paths_after(
        "use crate::run::{metrics::Row, video}; x = crate::args::list(1);",
        "crate",
    );
    let want: Vec<Vec<String>> = [
        &["run", "metrics", "Row"][..],
        &["run", "video"],
        &["args", "list"],
    ]
    .iter()
    .map(|p| p.iter().map(|s| s.to_string()).collect())
    .collect();
    assert_eq!(paths, want);
}
