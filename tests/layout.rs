//! The code's layout rules, checked on the source itself: no file of a
//! crate imports one that imports it back (directly or around a loop), and
//! pd-sim, the physics crate, links no tensor library (docs/design.md,
//! "Crate graph").

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ sits in the repository")
        .to_path_buf()
}

/// The workspace members, from the root Cargo.toml's `members = [...]`.
fn members() -> Vec<PathBuf> {
    let manifest = fs::read_to_string(root().join("Cargo.toml")).unwrap();
    let line = manifest
        .lines()
        .find(|l| l.trim_start().starts_with("members"))
        .expect("the root Cargo.toml lists its members on one line");
    line.split('"')
        .skip(1)
        .step_by(2)
        .map(|member| root().join(member))
        .collect()
}

/// Each module of the crate under `src` (`a::b` for src/a/b.rs or
/// src/a/b/mod.rs) with its source, comments and unit tests removed.
fn modules(src: &Path) -> BTreeMap<String, String> {
    let mut found = BTreeMap::new();
    let mut dirs = vec![src.to_path_buf()];
    while let Some(dir) = dirs.pop() {
        for entry in fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                dirs.push(path);
                continue;
            }
            if path.extension().is_none_or(|e| e != "rs") {
                continue;
            }
            let rel = path.strip_prefix(src).unwrap().with_extension("");
            let mut name = rel.to_string_lossy().replace('/', "::");
            if let Some(parent) = name.strip_suffix("::mod") {
                name = parent.to_string();
            }
            if name == "lib" || name == "main" {
                continue;
            }
            found.insert(name, code_of(&fs::read_to_string(&path).unwrap()));
        }
    }
    found
}

fn code_of(text: &str) -> String {
    let text = match text.find("#[cfg(test)]\nmod tests {") {
        Some(at) => &text[..at],
        None => text,
    };
    text.lines()
        .map(|l| l.split("//").next().unwrap_or(""))
        .collect::<Vec<_>>()
        .join("\n")
}

/// The module paths after every `crate::` in `code` (`a::b` of
/// `crate::a::b::Item`), each item of a `crate::{a, b::c}` group included.
fn imported_heads(code: &str) -> BTreeSet<String> {
    // The leading `a::b::c` of `s`: module-like segments, up to an item or a group.
    let ident = |s: &str| -> String {
        let mut path = Vec::new();
        for segment in s.trim_start().split("::") {
            let name: String = segment
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            if name.is_empty() || !name.starts_with(|c: char| c.is_ascii_lowercase()) {
                break;
            }
            let whole = name.len() == segment.len();
            path.push(name);
            if !whole {
                break;
            }
        }
        path.join("::")
    };
    let mut heads = BTreeSet::new();
    for (at, _) in code.match_indices("crate::") {
        let rest = &code[at + "crate::".len()..];
        let Some(group) = rest.strip_prefix('{') else {
            heads.insert(ident(rest));
            continue;
        };
        let (mut depth, mut item_start) = (0usize, 0usize);
        for (i, c) in group.char_indices() {
            match c {
                '{' => depth += 1,
                '}' if depth == 0 => {
                    heads.insert(ident(&group[item_start..i]));
                    break;
                }
                '}' => depth -= 1,
                ',' if depth == 0 => {
                    heads.insert(ident(&group[item_start..i]));
                    item_start = i + 1;
                }
                _ => {}
            }
        }
    }
    heads
}

/// Which modules each module of `sources` uses (a child's `super::` counts
/// as using its parent).
fn module_graph(sources: &BTreeMap<String, String>) -> BTreeMap<String, BTreeSet<String>> {
    sources
        .iter()
        .map(|(name, code)| {
            // A path names the longest module it starts with.
            let module_of = |path: &str| -> Option<String> {
                let mut path = path.to_string();
                loop {
                    if sources.contains_key(&path) {
                        return Some(path);
                    }
                    path = path.rsplit_once("::")?.0.to_string();
                }
            };
            let mut uses: BTreeSet<String> = imported_heads(code)
                .iter()
                .filter_map(|path| module_of(path))
                .filter(|module| module != name)
                .collect();
            if let Some((parent, _)) = name.rsplit_once("::")
                && code.contains("super::")
            {
                uses.insert(parent.to_string());
            }
            (name.clone(), uses)
        })
        .collect()
}

/// One import cycle of `graph` (its modules in order, the first repeated
/// at the end), if there is any.
fn find_cycle(graph: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        node: &str,
        graph: &BTreeMap<String, BTreeSet<String>>,
        path: &mut Vec<String>,
        done: &mut BTreeSet<String>,
    ) -> Option<Vec<String>> {
        if let Some(at) = path.iter().position(|n| n == node) {
            let mut cycle = path[at..].to_vec();
            cycle.push(node.to_string());
            return Some(cycle);
        }
        if done.contains(node) {
            return None;
        }
        path.push(node.to_string());
        for next in &graph[node] {
            if let Some(cycle) = visit(next, graph, path, done) {
                return Some(cycle);
            }
        }
        path.pop();
        done.insert(node.to_string());
        None
    }
    let mut done = BTreeSet::new();
    graph
        .keys()
        .find_map(|node| visit(node, graph, &mut Vec::new(), &mut done))
}

#[test]
fn no_file_of_any_crate_imports_one_that_imports_it_back() {
    let mut checked = 0;
    for member in members() {
        let src = member.join("src");
        if !src.is_dir() {
            continue;
        }
        let graph = module_graph(&modules(&src));
        checked += graph.len();
        if let Some(cycle) = find_cycle(&graph) {
            panic!(
                "{}: import cycle {}; move what both sides need into a module of its own",
                member.strip_prefix(root()).unwrap().display(),
                cycle.join(" -> ")
            );
        }
    }
    assert!(
        checked > 50,
        "only {checked} modules found: is the workspace layout read right?"
    );
}

#[test]
fn the_cycle_check_finds_cycles_through_groups_and_parents() {
    let sources = |files: &[(&str, &str)]| -> BTreeMap<String, String> {
        files
            .iter()
            .map(|(name, text)| (name.to_string(), code_of(text)))
            .collect()
    };
    let looped = sources(&[
        ("a", "use crate::{b::Thing, c};"),
        ("b", "use crate::c::run;"),
        ("c", "fn f() { crate::a::go() }"),
    ]);
    assert_eq!(
        find_cycle(&module_graph(&looped)),
        Some(vec!["a".into(), "b".into(), "c".into(), "a".into()])
    );
    let parent_and_child = sources(&[
        ("m", "use crate::m::child::X;"),
        ("m::child", "use super::Y;"),
    ]);
    assert!(find_cycle(&module_graph(&parent_and_child)).is_some());
    let commented = sources(&[("a", "use crate::b;"), ("b", "// see crate::a\nfn g() {}")]);
    assert_eq!(find_cycle(&module_graph(&commented)), None);
}

#[test]
fn the_physics_crate_links_no_tensor_library() {
    let manifest = fs::read_to_string(root().join("shared/sim/Cargo.toml")).unwrap();
    let dependencies = manifest
        .split("[dependencies]")
        .nth(1)
        .expect("shared/sim/Cargo.toml has [dependencies]")
        .split("\n[")
        .next()
        .unwrap();
    for heavy in ["candle", "gemm", "rayon", "safetensors"] {
        assert!(
            !dependencies.contains(heavy),
            "shared/sim depends on {heavy}: numerics go to shared/numerics, experts to shared/experts"
        );
    }
}
