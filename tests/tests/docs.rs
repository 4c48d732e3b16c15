//! The docs say what the code does: every relative link in README.md, CONTRIBUTING.md, docs/ and examples/
//! resolves (to a file, and to a heading when it names one), every `orchestrator`, `actor` and
//! `learner` subcommand and flag the docs show exists in that command's `--help`, and every
//! configuration key has its row in docs/CONFIG.md.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

use integration_tests::{bin, repo_root};

/// README.md, CONTRIBUTING.md and every Markdown file under docs/ and examples/.
fn documents() -> Vec<PathBuf> {
    let root = repo_root();
    let mut docs = vec![root.join("README.md"), root.join("CONTRIBUTING.md")];
    let mut dirs = vec![root.join("docs"), root.join("examples")];
    while let Some(dir) = dirs.pop() {
        for entry in std::fs::read_dir(&dir).expect("docs/").flatten() {
            let path = entry.path();
            if path.is_dir() {
                dirs.push(path);
            } else if path.extension().is_some_and(|e| e == "md") {
                docs.push(path);
            }
        }
    }
    docs.sort();
    docs
}

/// GitHub's anchor of a heading: lower case, spaces to '-', punctuation but '-' and '_' dropped.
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

/// A Markdown text's lines outside fenced code blocks, and its code: the fenced lines and the
/// inline `code` spans of the other lines.
fn prose_and_code(text: &str) -> (Vec<&str>, Vec<String>) {
    let (mut prose, mut code) = (Vec::new(), Vec::new());
    let mut fenced = false;
    for line in text.lines() {
        if line.starts_with("```") {
            fenced = !fenced;
        } else if fenced {
            code.push(line.to_string());
        } else {
            prose.push(line);
            code.extend(line.split('`').skip(1).step_by(2).map(str::to_string));
        }
    }
    (prose, code)
}

/// The anchors of a Markdown file's headings.
fn anchors(text: &str) -> BTreeSet<String> {
    let (prose, _) = prose_and_code(text);
    (prose.iter())
        .filter(|l| l.starts_with('#'))
        .map(|l| slug(l.trim_start_matches('#')))
        .collect()
}

/// The targets of the inline links `[text](target)` of a Markdown text, outside code blocks.
fn links(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    for line in prose_and_code(text).0 {
        let mut rest = line;
        while let Some(i) = rest.find("](") {
            let after = &rest[i + 2..];
            let Some(end) = after.find(')') else { break };
            out.push(after[..end].to_string());
            rest = &after[end..];
        }
    }
    out
}

#[test]
fn every_relative_link_in_the_docs_resolves() {
    let mut broken = Vec::new();
    for doc in documents() {
        let text = std::fs::read_to_string(&doc).expect("read doc");
        for link in links(&text) {
            if link.contains("://") || link.starts_with("mailto:") {
                continue;
            }
            let (file, anchor) = link.split_once('#').unwrap_or((&link, ""));
            let target = if file.is_empty() {
                doc.clone()
            } else {
                doc.parent().expect("doc dir").join(file)
            };
            if !target.exists() {
                broken.push(format!(
                    "{}: {link} (no {})",
                    doc.display(),
                    target.display()
                ));
                continue;
            }
            if !anchor.is_empty() {
                let text = std::fs::read_to_string(&target).unwrap_or_default();
                if !anchors(&text).contains(anchor) {
                    broken.push(format!("{}: {link} (no heading #{anchor})", doc.display()));
                }
            }
        }
    }
    assert!(broken.is_empty(), "broken links:\n{}", broken.join("\n"));
}

/// What `--help` says a command has: its subcommands and its flags.
#[derive(Default)]
struct Help {
    subcommands: BTreeSet<String>,
    flags: BTreeSet<String>,
}

/// The long flags (`--name`) in a text.
fn flags_in(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = text;
    while let Some(i) = rest.find("--") {
        let name: String = rest[i + 2..]
            .chars()
            .take_while(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || *c == '-')
            .collect();
        let before = rest[..i].chars().last();
        if name.chars().next().is_some_and(|c| c.is_ascii_lowercase())
            && !before.is_some_and(|c| c.is_alphanumeric() || c == '-')
        {
            out.push(format!("--{name}"));
        }
        rest = &rest[i + 2 + name.len()..];
    }
    out
}

fn help<'a>(cache: &'a mut BTreeMap<Vec<String>, Help>, command: &[String]) -> &'a Help {
    cache.entry(command.to_vec()).or_insert_with(|| {
        let out = Command::new(bin(&command[0]))
            .args(&command[1..])
            .arg("--help")
            .output()
            .expect("run --help");
        assert!(out.status.success(), "{command:?} --help failed");
        let text = String::from_utf8_lossy(&out.stdout).to_string();
        let mut h = Help::default();
        let mut in_commands = false;
        for line in text.lines() {
            if line.ends_with(':') && !line.starts_with(' ') {
                in_commands = line == "Commands:";
                continue;
            }
            if in_commands && let Some(name) = line.split_whitespace().next() {
                h.subcommands.insert(name.to_string());
            }
            h.flags.extend(flags_in(line));
        }
        h
    })
}

/// Each invocation of one of our binaries in a line of code: the binary and the words after it,
/// up to a shell comment or the next command.
fn invocations(line: &str) -> Vec<(String, Vec<String>)> {
    let line = line.split(" #").next().unwrap_or_default();
    let mut out = Vec::new();
    for part in line.split(['|', ';']).flat_map(|p| p.split("&&")) {
        let words: Vec<&str> = part.split_whitespace().collect();
        for (i, w) in words.iter().enumerate() {
            let name = w.rsplit('/').next().unwrap_or_default();
            let is_path = *w == name || w.ends_with(&format!("release/{name}"));
            if ["orchestrator", "actor", "learner"].contains(&name) && is_path {
                let rest = words[i + 1..].iter().map(|s| s.to_string()).collect();
                out.push((name.to_string(), rest));
            }
        }
    }
    out
}

#[test]
fn every_subcommand_and_flag_the_docs_show_exists() {
    let mut cache = BTreeMap::new();
    let mut missing = BTreeSet::new();
    let mut checked = 0;
    for doc in documents() {
        let text = std::fs::read_to_string(&doc).expect("read doc");
        for line in prose_and_code(&text).1 {
            for (binary, words) in invocations(&line) {
                let mut command = vec![binary];
                let mut flags = Vec::new();
                for word in &words {
                    let bare = word.trim_matches(|c| "[]()".contains(c));
                    let sub = help(&mut cache, &command).subcommands.contains(bare);
                    if flags.is_empty() && sub && !bare.is_empty() {
                        command.push(bare.to_string());
                    }
                    flags.extend(flags_in(word));
                }
                let known = &help(&mut cache, &command).flags;
                for flag in flags {
                    checked += 1;
                    if !known.contains(&flag) {
                        let doc = doc.strip_prefix(repo_root()).unwrap_or(&doc).to_owned();
                        missing.insert(format!(
                            "{}: `{} {flag}`",
                            doc.display(),
                            command.join(" ")
                        ));
                    }
                }
            }
        }
    }
    assert!(
        checked > 100,
        "only {checked} flags found in the docs: is the parser broken?"
    );
    assert!(
        missing.is_empty(),
        "flags the docs show that --help does not know:\n{}",
        missing.into_iter().collect::<Vec<_>>().join("\n")
    );
}

#[test]
fn every_config_key_has_its_row_in_docs_config() {
    let text = std::fs::read_to_string(repo_root().join("docs/CONFIG.md")).expect("CONFIG.md");
    let rows: BTreeSet<&str> = text
        .lines()
        .filter_map(|l| l.strip_prefix("| "))
        .filter_map(|l| l.split(" |").next())
        .flat_map(|keys| keys.split(", "))
        .collect();
    let defaults = protocol::config::PpoConfig::default().to_toml();
    let keys: Vec<&str> = defaults
        .lines()
        .filter(|l| !l.starts_with('[') && l.contains(" = "))
        .filter_map(|l| l.split(" = ").next())
        .collect();
    assert!(keys.len() > 30, "{defaults}");
    let missing: Vec<&&str> = keys.iter().filter(|k| !rows.contains(**k)).collect();
    assert!(
        missing.is_empty(),
        "config keys without a row in docs/CONFIG.md: {missing:?}"
    );
}

#[test]
fn the_parsers_find_what_they_should() {
    assert_eq!(
        slug("Measuring: `orchestrator bench`"),
        "measuring-orchestrator-bench"
    );
    assert_eq!(
        slug("More actors: `orchestrator attach`"),
        "more-actors-orchestrator-attach"
    );
    assert_eq!(
        links("see [a](b.md#c) and [d](https://e)"),
        ["b.md#c", "https://e"]
    );
    assert_eq!(
        flags_in("up [--set K=V] --x2-y -- z a--b"),
        ["--set", "--x2-y"]
    );
    let inv = invocations("target/release/orchestrator up --task T   # a comment --nope");
    assert_eq!(
        inv,
        [(
            "orchestrator".into(),
            vec!["up".into(), "--task".into(), "T".into()]
        )]
    );
    assert!(invocations("actor/ the crate").is_empty());
    assert!(Path::new(&repo_root()).join("docs/CONFIG.md").is_file());
}
