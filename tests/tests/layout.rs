//! The house stays in order: no crate has an import circle between its modules. A module's
//! imports are the paths of its production code (each `#[cfg(test)]` item aside) that name a
//! module of its crate: `crate::…`, `super::…`, `self::…`, and relative paths that start with
//! one of its child modules (`use compile::Resolver;` in `task/mod.rs`), each resolved to the
//! module file it names. A circle is a path of imports that comes back to where it started: a
//! parent that imports its child while the child imports it back is one.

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

/// `text` with its comments and its string and character literals blanked (newlines kept), so
/// that neither a `crate::` in a doc comment nor a `{` in a string is taken for code.
fn code_only(text: &str) -> String {
    let b = text.as_bytes();
    let mut out = String::with_capacity(text.len());
    let mut i = 0;
    let blank =
        |out: &mut String, s: &str| out.extend(s.chars().map(|c| if c == '\n' { c } else { ' ' }));
    while i < b.len() {
        let rest = &text[i..];
        let end = if rest.starts_with("//") {
            rest.find('\n').unwrap_or(rest.len())
        } else if rest.starts_with("/*") {
            rest.find("*/").map_or(rest.len(), |e| e + 2)
        } else if let Some(raw) = raw_string_len(rest, i == 0 || !is_ident(b[i - 1] as char)) {
            raw
        } else if rest.starts_with('"') {
            let mut j = 1;
            while j < rest.len() && rest.as_bytes()[j] != b'"' {
                j += if rest.as_bytes()[j] == b'\\' { 2 } else { 1 };
            }
            (j + 1).min(rest.len())
        } else if let Some(n) = char_literal_len(rest) {
            n
        } else {
            let c = rest.chars().next().expect("not at the end");
            out.push(c);
            i += c.len_utf8();
            continue;
        };
        blank(&mut out, &rest[..end]);
        i += end;
    }
    out
}

fn is_ident(c: char) -> bool {
    c.is_alphanumeric() || c == '_'
}

/// The length of a raw string literal (`r"…"`, `r#"…"#`) at the start of `s`.
fn raw_string_len(s: &str, at_token_start: bool) -> Option<usize> {
    let hashes = s
        .strip_prefix('r')?
        .bytes()
        .take_while(|&c| c == b'#')
        .count();
    if !at_token_start || s.as_bytes().get(1 + hashes) != Some(&b'"') {
        return None;
    }
    let close = format!("\"{}", "#".repeat(hashes));
    let body = 2 + hashes;
    Some(
        s[body..]
            .find(&close)
            .map_or(s.len(), |e| body + e + close.len()),
    )
}

/// The length of a character literal (`'a'`, `'\n'`, `'\u{1F600}'`) at the start of `s`; a
/// lifetime (`'a`) is none.
fn char_literal_len(s: &str) -> Option<usize> {
    let mut chars = s.char_indices().skip(1);
    let (_, c) = chars.next()?;
    if c == '\\' {
        return s[2..].find('\'').map(|e| e + 3);
    }
    let (j, close) = chars.next()?;
    (close == '\'').then_some(j + 1)
}

/// `code` without its test items: each `#[cfg(test)]`, the attributes after it and the one
/// item it guards (a `mod tests { … }`, a `#[test] fn`, a `use`), and nothing else of the file.
fn without_test_items(code: &str) -> String {
    let mut out = String::with_capacity(code.len());
    let mut rest = code;
    while let Some(i) = rest.find("#[cfg(test)]") {
        out.push_str(&rest[..i]);
        let item = &rest[i..];
        let mut j = "#[cfg(test)]".len();
        // The item ends at its first `;` outside braces or at the `}` closing its first `{`.
        let mut depth = 0usize;
        let mut in_attr = 0usize;
        for (k, c) in item[j..].char_indices() {
            match c {
                '[' => in_attr += 1,
                ']' => in_attr = in_attr.saturating_sub(1),
                '{' => depth += 1,
                '}' => {
                    depth -= 1;
                    if depth == 0 {
                        j += k + 1;
                        break;
                    }
                }
                ';' if depth == 0 && in_attr == 0 => {
                    j += k + 1;
                    break;
                }
                _ => {}
            }
        }
        out.extend(item[..j].chars().filter(|&c| c == '\n'));
        rest = &item[j..];
    }
    out.push_str(rest);
    out
}

/// Every path in `code` whose first segment is `first` (a whole identifier, not after `::` or
/// `.`), as its segments after `first`, with where it starts; `{a, b::c}` groups give one path
/// each. A macro's path (`crate::simd_or_baseline!`) is none: `#[macro_export]` puts every such
/// macro at the crate's root, wherever it is written; a visibility (`pub(in crate::a)`) is none.
fn paths_after(code: &str, first: &str) -> Vec<(usize, Vec<String>)> {
    let mut out = Vec::new();
    let mut at = 0;
    while let Some(i) = code[at..].find(first).map(|i| i + at) {
        at = i + first.len();
        let before = code[..i].trim_end();
        let tail = &code[at..];
        if code[..i].chars().last().is_some_and(is_ident)
            || before.ends_with("::")
            || before.ends_with('.')
            || before.ends_with("pub(in")
            || !tail.starts_with("::")
        {
            continue;
        }
        let tail = &tail[2..];
        let path: String = tail
            .chars()
            .take_while(|&c| is_ident(c) || c == ':')
            .collect();
        let prefix: Vec<String> = path
            .split("::")
            .filter(|s| !s.is_empty())
            .map(String::from)
            .collect();
        let after = &tail[path.len()..];
        match after.strip_prefix('{') {
            Some(group) => {
                let end = group.find('}').unwrap_or(group.len());
                for item in group[..end].split(',') {
                    let item = item.trim().split("::").map(|s| s.trim().to_string());
                    out.push((i, prefix.iter().cloned().chain(item).collect()));
                }
            }
            None if after.starts_with('!') => {}
            None => out.push((i, prefix)),
        }
    }
    out
}

/// The inline modules (`mod small { … }`) of `code` enclosing `at`, outermost first.
fn inline_modules_at(code: &str, at: usize) -> Vec<String> {
    let mut chain = Vec::new();
    let mut search = 0;
    while let Some(i) = code[search..].find("mod ").map(|i| i + search) {
        search = i + 4;
        if code[..i].chars().last().is_some_and(is_ident) || i > at {
            if i > at {
                break;
            }
            continue;
        }
        let name: String = code[search..]
            .chars()
            .take_while(|&c| is_ident(c))
            .collect();
        let rest = code[search + name.len()..].trim_start();
        if name.is_empty() || !rest.starts_with('{') {
            continue;
        }
        let open = code.len() - rest.len();
        let mut depth = 0usize;
        let close = code[open..]
            .char_indices()
            .find_map(|(k, c)| {
                match c {
                    '{' => depth += 1,
                    '}' => depth -= 1,
                    _ => return None,
                }
                (depth == 0).then_some(open + k)
            })
            .unwrap_or(code.len());
        if at < close {
            chain.push(name);
        } else {
            search = close;
        }
    }
    chain
}

/// Each module's imports within its crate.
fn imports(src: &Path) -> BTreeMap<Module, BTreeSet<Module>> {
    let modules = modules(src);
    let mut graph = BTreeMap::new();
    for (module, file) in &modules {
        let text = std::fs::read_to_string(file).expect("read module");
        let code = without_test_items(&code_only(&text));
        // `super` is the parent module, for a file module and a folder's mod.rs alike.
        let parent: Module = module[..module.len().saturating_sub(1)].to_vec();
        let mut starts = vec![
            ("crate".to_string(), Vec::new()),
            ("self".to_string(), module.clone()),
        ];
        // `super::super::x` climbs twice: the paths after `super` that start with `super`.
        starts.push(("super".to_string(), parent));
        let children = modules
            .keys()
            .filter(|m| m.len() == module.len() + 1 && m.starts_with(module));
        for child in children {
            starts.push((
                child.last().expect("a child has a name").clone(),
                child.clone(),
            ));
        }
        let mut to = BTreeSet::new();
        for (first, base) in starts {
            for (at, mut path) in paths_after(&code, &first) {
                // Within an inline `mod small { … }`, `self` and `super` start from it.
                let inline = inline_modules_at(&code, at);
                let mut base = match first.as_str() {
                    "self" | "super" if !inline.is_empty() => {
                        let mut b = [module.clone(), inline].concat();
                        if first == "super" {
                            b.pop();
                        }
                        b
                    }
                    _ => base.clone(),
                };
                while first == "super" && path.first().is_some_and(|s| s == "super") {
                    path.remove(0);
                    base.pop();
                }
                let target = resolve(&modules, &[base, path].concat());
                if &target != module {
                    to.insert(target);
                }
            }
        }
        graph.insert(module.clone(), to);
    }
    graph
}

/// One circle through each module that is on one (the shortest, found breadth-first), each
/// circle once.
fn circles(graph: &BTreeMap<Module, BTreeSet<Module>>) -> Vec<Vec<Module>> {
    let mut seen = BTreeSet::new();
    let mut out = Vec::new();
    for start in graph.keys() {
        let mut came_from: BTreeMap<&Module, &Module> = BTreeMap::new();
        let mut queue = std::collections::VecDeque::from([start]);
        let mut back = None;
        while let Some(m) = queue.pop_front() {
            for next in graph.get(m).into_iter().flatten() {
                if next == start {
                    back = Some(m);
                    break;
                }
                if !came_from.contains_key(next) {
                    came_from.insert(next, m);
                    queue.push_back(next);
                }
            }
            if back.is_some() {
                break;
            }
        }
        let Some(mut m) = back else { continue };
        let mut c = vec![m.clone()];
        while m != start {
            m = came_from[m];
            c.push(m.clone());
        }
        c.reverse();
        if seen.insert(c.iter().cloned().collect::<BTreeSet<_>>()) {
            out.push(c);
        }
    }
    out
}

#[test]
fn no_crate_has_an_import_circle() {
    let root = repo_root();
    let mut found = Vec::new();
    for krate in [
        "protocol",
        "policy",
        "stdio",
        "transport",
        "actor",
        "learner",
        "orchestrator",
        "tests",
    ] {
        let graph = imports(&root.join(krate).join("src"));
        assert!(
            graph.len() > 1 || ["tests", "stdio"].contains(&krate),
            "{krate}: no modules found"
        );
        for c in circles(&graph) {
            let names: Vec<String> = c.iter().map(|m| m.join("::")).collect();
            found.push(format!("{krate}: {}", names.join(" -> ")));
        }
    }
    assert!(
        found.is_empty(),
        "{} import circles (a module that imports one that imports it back, maybe through \
         others; import the item from the module that defines it):\n{}",
        found.len(),
        found.join("\n")
    );
}

#[test]
fn a_circle_is_found_when_there_is_one() {
    let m = |s: &str| vec![s.to_string()];
    let graph = BTreeMap::from([
        (m("a"), BTreeSet::from([m("b")])),
        (m("b"), BTreeSet::from([m("c")])),
        (m("c"), BTreeSet::from([m("a")])),
    ]);
    assert_eq!(circles(&graph), vec![vec![m("a"), m("b"), m("c")]]);
    let tree = BTreeMap::from([
        (m("a"), BTreeSet::from([m("b")])),
        (m("b"), BTreeSet::new()),
    ]);
    assert!(circles(&tree).is_empty());
    let paths: Vec<Vec<String>> = paths_after(
        "use crate::run::{metrics::Row, video}; x = crate::args::list(1);",
        "crate",
    )
    .into_iter()
    .map(|(_, p)| p)
    .collect();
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

#[test]
fn relative_paths_and_production_code_after_a_test_item_are_seen() {
    let code = without_test_items(&code_only(
        "use compile::Resolver;\n\
         #[cfg(test)]\n#[test]\nfn t() { let s = \"{\"; use crate::a; }\n\
         #[cfg(test)]\nuse crate::b;\n\
         // crate::c in a comment\n\
         fn f() -> char { let _ = r#\"crate::d\"#; '{' }\n\
         use crate::e;\n\
         #[cfg(test)]\nmod tests { use crate::f; fn g() { if x { } } }\n\
         pub fn h() { super::super::g::x(); }\n",
    ));
    let paths = |first| -> Vec<Vec<String>> {
        paths_after(&code, first)
            .into_iter()
            .map(|(_, p)| p)
            .collect()
    };
    assert_eq!(paths("crate"), vec![vec!["e".to_string()]], "{code}");
    assert_eq!(paths("compile"), vec![vec!["Resolver".to_string()]]);
    assert_eq!(
        paths("super"),
        vec![vec!["super".to_string(), "g".to_string(), "x".to_string()]]
    );
    let nested = "mod a { mod b { use super::x; } fn f() {} }\nuse super::y;";
    let at = |s: &str| nested.find(s).expect("in the text");
    assert_eq!(inline_modules_at(nested, at("super::x")), ["a", "b"]);
    assert!(inline_modules_at(nested, at("super::y")).is_empty());
    assert!(paths_after("crate::simd_or_baseline! { }", "crate").is_empty());
    assert!(paths_after("pub(in crate::ppo) struct S;", "crate").is_empty());
    assert_eq!(code.lines().count(), 12, "lines are kept");
}
