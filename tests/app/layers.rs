//! The layering of `src/`, checked: every module may use only the layers
//! below its own (and, inside its layer, the modules listed before it), so
//! the dependencies run one way and a reader can stop at any layer. The
//! table is the one the README draws; change both together.

use std::collections::BTreeSet;
use std::path::Path;

/// Bottom to top. Inside a layer, a module may use those listed before it,
/// unless the layer's modules are peers that must not use each other.
const LAYERS: &[(&str, Peers, &[&str])] = &[
    (
        "core",
        Peers::Ordered,
        &["error", "json", "kinematics", "track"],
    ),
    (
        "numerics",
        Peers::Ordered,
        &["solver", "rates", "accuracy", "model"],
    ),
    (
        "documents",
        Peers::Ordered,
        &["report", "job", "actuator", "tenant"],
    ),
    ("pictures", Peers::Ordered, &["plot"]),
    ("wire", Peers::Ordered, &["proto", "telemetry"]),
    ("storage", Peers::Ordered, &["storage"]),
    ("pool", Peers::Ordered, &["workers"]),
    ("service", Peers::Ordered, &["service"]),
    ("front ends", Peers::Independent, &["http", "grpc"]),
    ("application", Peers::Ordered, &["config", "server", "cli"]),
];

#[derive(Clone, Copy, PartialEq)]
enum Peers {
    /// A module may use the layer's modules listed before it.
    Ordered,
    /// No module of the layer may use another.
    Independent,
}

/// (layer index, position in the layer) of a top-level module.
fn rank(module: &str) -> Option<(usize, usize)> {
    LAYERS
        .iter()
        .enumerate()
        .find_map(|(l, (_, _, modules))| modules.iter().position(|m| *m == module).map(|p| (l, p)))
}

/// Whether `from` may use `to`.
fn allowed(from: &str, to: &str) -> bool {
    let (Some((lf, pf)), Some((lt, pt))) = (rank(from), rank(to)) else {
        return false;
    };
    lt < lf || (lt == lf && LAYERS[lf].1 == Peers::Ordered && pt < pf)
}

/// The top-level modules `text` names through `crate::` paths (grouped
/// `use crate::{a, b::c}` included), comments left out.
fn uses(text: &str) -> BTreeSet<String> {
    let code: String = text
        .lines()
        .filter(|l| !l.trim_start().starts_with("//"))
        .collect::<Vec<_>>()
        .join("\n");
    let mut found = BTreeSet::new();
    let mut rest = code.as_str();
    while let Some(at) = rest.find("crate::") {
        let before = rest[..at].chars().next_back();
        rest = &rest[at + "crate::".len()..];
        if matches!(before, Some(c) if c.is_alphanumeric() || c == '_' || c == '$') {
            continue; // `$crate::`, or part of a longer name
        }
        if let Some(group) = rest.strip_prefix('{') {
            let mut depth = 0;
            let mut item = String::new();
            for c in group.chars() {
                match c {
                    '{' => depth += 1,
                    '}' if depth == 0 => break,
                    '}' => depth -= 1,
                    ',' if depth == 0 => {
                        found.insert(ident(&item));
                        item.clear();
                        continue;
                    }
                    _ => {}
                }
                if depth == 0 {
                    item.push(c);
                }
            }
            found.insert(ident(&item));
        } else {
            found.insert(ident(rest));
        }
    }
    found.remove("");
    found
}

fn ident(s: &str) -> String {
    s.trim_start()
        .chars()
        .take_while(|c| c.is_alphanumeric() || *c == '_')
        .collect()
}

/// Every `.rs` file under `dir`, with the top-level module it belongs to.
fn sources(dir: &Path, top: Option<&str>, out: &mut Vec<(String, std::path::PathBuf)>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_stem().unwrap().to_string_lossy().into_owned();
        if path.is_dir() {
            sources(&path, Some(top.unwrap_or(&name)), out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push((top.unwrap_or(&name).to_string(), path));
        }
    }
}

#[test]
fn every_module_uses_only_the_layers_below_it() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    sources(&src, None, &mut files);
    let mut modules = BTreeSet::new();
    let mut wrong = Vec::new();
    for (module, path) in &files {
        if module == "lib" || module == "main" {
            continue;
        }
        modules.insert(module.clone());
        assert!(
            rank(module).is_some(),
            "{}: module `{module}` is in no layer; add it to LAYERS here and to the README",
            path.display()
        );
        for used in uses(&std::fs::read_to_string(path).unwrap()) {
            if used != *module && !allowed(module, &used) {
                wrong.push(format!(
                    "{}: `{module}` uses `{used}`",
                    path.strip_prefix(&src).unwrap().display()
                ));
            }
        }
    }
    assert!(
        wrong.is_empty(),
        "imports against the layering (bottom to top: {}):\n{}",
        LAYERS
            .iter()
            .map(|(name, _, m)| format!("{name} [{}]", m.join(", ")))
            .collect::<Vec<_>>()
            .join(" < "),
        wrong.join("\n")
    );
    let listed: BTreeSet<String> = LAYERS
        .iter()
        .flat_map(|(_, _, m)| m.iter().map(|s| s.to_string()))
        .collect();
    assert_eq!(listed, modules, "LAYERS lists exactly the modules of src/");
}

#[test]
fn the_checker_sees_what_it_must() {
    let text = "use crate::storage::Store;\n// use crate::http;\nuse crate::{job::JobStatus, rates::{self, TipRates}};\n$crate::ignored::x;\nlet x = crate::server::run;";
    let found: Vec<String> = uses(text).into_iter().collect();
    assert_eq!(found, ["job", "rates", "server", "storage"]);
    assert!(allowed("service", "workers"));
    assert!(!allowed("workers", "service"));
    assert!(!allowed("grpc", "http"));
    assert!(!allowed("kinematics", "track"));
    assert!(allowed("track", "kinematics"));
}
