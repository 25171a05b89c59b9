//! The layering of docs/ARCHITECTURE.md, checked: the core crate depends on no async runtime,
//! HTTP, database or OpenAPI crate, and no module of either crate imports, through any chain
//! of imports, a module that imports it back.
//!
//! The module graph is read from the sources: a file's `use` declarations and the
//! `crate::`/`super::`/`self::` paths in its code (test modules left out), each resolved to the
//! deepest module it names, and through `pub use` re-exports to where the item is defined.
//! Edges between a folder's `mod.rs` and the modules inside that folder are the folder's own
//! business (a façade re-exporting its children, children sharing their parent's private
//! helpers) and are not counted; every other edge is.
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

type Module = Vec<String>;

struct Crate {
    /// The name other crates use for it (`tlscarbon_core`).
    name: &'static str,
    files: BTreeMap<Module, String>,
    /// Per module: re-exported name → the path it re-exports.
    reexports: BTreeMap<Module, BTreeMap<String, String>>,
}

fn rs_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).expect("source folder") {
        let p = e.expect("entry").path();
        if p.is_dir() {
            rs_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// Source without comments, string contents and `#[cfg(test)]` modules.
fn code(src: &str) -> String {
    let mut out = String::with_capacity(src.len());
    let b = src.as_bytes();
    let mut i = 0;
    while i < b.len() {
        if src[i..].starts_with("//") {
            while i < b.len() && b[i] != b'\n' {
                i += 1;
            }
        } else if src[i..].starts_with("/*") {
            i += src[i..].find("*/").map_or(b.len() - i, |k| k + 2);
        } else if b[i] == b'"' {
            out.push('"');
            i += 1;
            while i < b.len() && b[i] != b'"' {
                i += if b[i] == b'\\' { 2 } else { 1 };
            }
            out.push('"');
            i += 1;
        } else {
            let c = src[i..].chars().next().expect("char");
            out.push(c);
            i += c.len_utf8();
        }
    }
    match out.find("#[cfg(test)]\nmod ") {
        Some(k) => out[..k].to_string(),
        None => out,
    }
}

/// `a::{b, c::{d, e}}` → `a::b`, `a::c::d`, `a::c::e`.
fn expand(tree: &str) -> Vec<String> {
    let tree = tree.trim();
    let Some(open) = tree.find('{') else {
        return vec![tree.to_string()];
    };
    let prefix = &tree[..open];
    let inner = &tree[open + 1..tree.rfind('}').expect("closing brace")];
    let (mut parts, mut depth, mut cur) = (Vec::new(), 0, String::new());
    for ch in inner.chars() {
        match ch {
            '{' => depth += 1,
            '}' => depth -= 1,
            _ => {}
        }
        if ch == ',' && depth == 0 {
            parts.push(std::mem::take(&mut cur));
        } else {
            cur.push(ch);
        }
    }
    parts.push(cur);
    parts
        .iter()
        .map(|p| p.trim())
        .filter(|p| !p.is_empty())
        .flat_map(|p| expand(p).into_iter().map(move |e| format!("{prefix}{e}")))
        .collect()
}

/// Every `use` tree of a file, expanded, with whether it is `pub`.
fn uses(code: &str) -> Vec<(bool, String)> {
    let mut out = Vec::new();
    let mut rest = code;
    while let Some(k) = rest.find("use ") {
        let before = rest[..k].trim_end();
        let at_item = k == 0
            || rest[..k].ends_with(|c: char| c.is_whitespace())
                && (before.is_empty()
                    || before.ends_with([';', '{', '}', ']'])
                    || before.ends_with("pub")
                    || before.ends_with(')'));
        let public = before.ends_with("pub") || before.ends_with(')') && before.contains("pub(");
        let Some(end) = rest[k..].find(';') else {
            break;
        };
        if at_item {
            for p in expand(&rest[k + 4..k + end]) {
                out.push((public, p));
            }
        }
        rest = &rest[k + end..];
    }
    out
}

/// `crate::…`, `super::…`, `self::…` and `<crate name>::…` paths in code.
fn paths(code: &str, name: &str) -> Vec<String> {
    let mut out = Vec::new();
    for start in ["crate::", "super::", "self::", &format!("{name}::")] {
        let mut from = 0;
        while let Some(k) = code[from..].find(start) {
            let at = from + k;
            let prev = code[..at].chars().next_back();
            let end = code[at..]
                .find(|c: char| !(c.is_alphanumeric() || c == '_' || c == ':'))
                .map_or(code.len(), |e| at + e);
            if !prev.is_some_and(|c| c.is_alphanumeric() || c == '_' || c == ':') {
                out.push(code[at..end].trim_end_matches(':').to_string());
            }
            from = end.max(at + 1);
        }
    }
    out
}

impl Crate {
    fn read(name: &'static str, src: &Path) -> Crate {
        let mut list = Vec::new();
        rs_files(src, &mut list);
        let mut files = BTreeMap::new();
        for f in list {
            let rel = f.strip_prefix(src).expect("inside src").with_extension("");
            let mut m: Module = rel
                .iter()
                .map(|s| s.to_string_lossy().into_owned())
                .collect();
            if matches!(m.last().map(String::as_str), Some("mod" | "lib" | "main")) {
                m.pop();
            }
            files.insert(m, code(&std::fs::read_to_string(&f).expect("source")));
        }
        let mut c = Crate {
            name,
            files,
            reexports: BTreeMap::new(),
        };
        for (m, code) in &c.files {
            let mut names = BTreeMap::new();
            for (public, p) in uses(code) {
                let last = p.rsplit("::").next().unwrap_or("").trim();
                let alias = last.rsplit(" as ").next().unwrap_or(last).trim();
                if public && !matches!(alias, "self" | "*" | "") {
                    names.insert(alias.to_string(), p.clone());
                }
            }
            c.reexports.insert(m.clone(), names);
        }
        c
    }

    /// The module `path` (seen from module `me`) names, following re-exports.
    fn resolve(&self, me: &Module, path: &str, depth: usize) -> Option<Module> {
        let segs: Vec<&str> = path
            .split("::")
            .map(|s| s.split(" as ").next().unwrap_or(s).trim())
            .collect();
        let (mut cur, rest): (Module, &[&str]) = match segs[0] {
            "crate" => (vec![], &segs[1..]),
            s if s == self.name => (vec![], &segs[1..]),
            "self" => (me.clone(), &segs[1..]),
            "super" => {
                let mut base = me.clone();
                let mut k = 0;
                while segs.get(k) == Some(&"super") {
                    base.pop();
                    k += 1;
                }
                (base, &segs[k..])
            }
            s => {
                let mut child = me.clone();
                child.push(s.to_string());
                if !self.files.contains_key(&child) {
                    return None;
                }
                (me.clone(), &segs[..])
            }
        };
        let mut k = 0;
        while let Some(s) = rest.get(k) {
            let mut next = cur.clone();
            next.push(s.to_string());
            if !self.files.contains_key(&next) {
                break;
            }
            cur = next;
            k += 1;
        }
        if let Some(item) = rest.get(k)
            && depth < 8
            && let Some(target) = self.reexports.get(&cur).and_then(|r| r.get(*item))
        {
            return self.resolve(&cur, target, depth + 1).or(Some(cur));
        }
        Some(cur)
    }

    fn edges(&self) -> BTreeMap<Module, BTreeSet<Module>> {
        let mut edges: BTreeMap<Module, BTreeSet<Module>> = BTreeMap::new();
        for (me, code) in &self.files {
            let mut all: Vec<String> = uses(code).into_iter().map(|(_, p)| p).collect();
            all.extend(paths(code, self.name));
            for p in all {
                let Some(t) = self.resolve(me, &p, 0) else {
                    continue;
                };
                let related = t.starts_with(me) || me.starts_with(&t);
                if !related {
                    edges.entry(me.clone()).or_default().insert(t);
                }
            }
        }
        edges
    }
}

/// Strongly connected components with more than one module (Tarjan).
fn cycles(edges: &BTreeMap<Module, BTreeSet<Module>>, nodes: &[Module]) -> Vec<Vec<String>> {
    struct T<'a> {
        edges: &'a BTreeMap<Module, BTreeSet<Module>>,
        index: BTreeMap<Module, usize>,
        low: BTreeMap<Module, usize>,
        stack: Vec<Module>,
        on: BTreeSet<Module>,
        out: Vec<Vec<String>>,
    }
    fn visit(t: &mut T, v: &Module) {
        let n = t.index.len();
        t.index.insert(v.clone(), n);
        t.low.insert(v.clone(), n);
        t.stack.push(v.clone());
        t.on.insert(v.clone());
        let next: Vec<Module> = t.edges.get(v).into_iter().flatten().cloned().collect();
        for w in next {
            if !t.index.contains_key(&w) {
                visit(t, &w);
                let lw = t.low[&w];
                let lv = t.low.get_mut(v).expect("low");
                *lv = (*lv).min(lw);
            } else if t.on.contains(&w) {
                let iw = t.index[&w];
                let lv = t.low.get_mut(v).expect("low");
                *lv = (*lv).min(iw);
            }
        }
        if t.low[v] == t.index[v] {
            let mut comp = Vec::new();
            while let Some(w) = t.stack.pop() {
                t.on.remove(&w);
                let done = &w == v;
                comp.push(if w.is_empty() {
                    "lib".into()
                } else {
                    w.join("::")
                });
                if done {
                    break;
                }
            }
            if comp.len() > 1 {
                comp.sort();
                t.out.push(comp);
            }
        }
    }
    let mut t = T {
        edges,
        index: BTreeMap::new(),
        low: BTreeMap::new(),
        stack: Vec::new(),
        on: BTreeSet::new(),
        out: Vec::new(),
    };
    for v in nodes {
        if !t.index.contains_key(v) {
            visit(&mut t, v);
        }
    }
    t.out
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn cycles_of(name: &'static str, src: &Path) -> Vec<Vec<String>> {
    let c = Crate::read(name, src);
    let nodes: Vec<Module> = c.files.keys().cloned().collect();
    cycles(&c.edges(), &nodes)
}

#[test]
fn no_module_of_the_core_imports_one_that_imports_it_back() {
    let found = cycles_of("tlscarbon_core", &root().join("crates/core/src"));
    assert!(found.is_empty(), "import cycles in the core: {found:?}");
}

#[test]
fn no_module_of_the_service_imports_one_that_imports_it_back() {
    let found = cycles_of("tlscarbon", &root().join("src"));
    assert!(found.is_empty(), "import cycles in the service: {found:?}");
}

#[test]
fn the_checker_finds_a_cycle_where_there_is_one() {
    let dir = tempfile::tempdir().expect("tempdir");
    let src = dir.path();
    std::fs::create_dir_all(src.join("b")).expect("dir");
    std::fs::write(src.join("lib.rs"), "pub mod a;\npub mod b;\n").expect("lib");
    std::fs::write(src.join("a.rs"), "use crate::b::Thing;\npub struct A;\n").expect("a");
    std::fs::write(src.join("b/mod.rs"), "mod c;\npub use c::Thing;\n").expect("b");
    // The cycle runs through a re-export: b's façade names c's item, and c uses a.
    std::fs::write(
        src.join("b/c.rs"),
        "use crate::a::A;\npub struct Thing(A);\n",
    )
    .expect("c");
    let found = cycles_of("x", src);
    assert_eq!(found, vec![vec!["a".to_string(), "b::c".to_string()]]);
    // A parent and its child depending on each other is the folder's own business.
    std::fs::write(src.join("a.rs"), "pub struct A;\n").expect("a");
    std::fs::write(src.join("b/c.rs"), "use super::Other;\npub struct Thing;\n").expect("c");
    assert!(cycles_of("x", src).is_empty());
}

#[test]
fn the_core_depends_on_no_runtime_http_database_or_openapi_crate() {
    let out = Command::new(env!("CARGO"))
        .args(["tree", "--locked", "--offline", "-p", "tlscarbon-core"])
        .args(["-e", "normal", "--prefix", "none", "--format", "{p}"])
        .current_dir(root())
        .output()
        .expect("cargo tree runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let tree = String::from_utf8_lossy(&out.stdout);
    let names: BTreeSet<&str> = tree.lines().filter_map(|l| l.split(' ').next()).collect();
    assert!(
        names.contains("las") && names.contains("nalgebra"),
        "{tree}"
    );
    for banned in [
        "tokio",
        "axum",
        "hyper",
        "sqlx",
        "utoipa",
        "reqwest",
        "object_store",
    ] {
        assert!(
            !names.contains(banned),
            "the core depends on {banned}:\n{tree}"
        );
    }
}
