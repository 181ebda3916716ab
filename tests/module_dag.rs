//! The core's modules form a DAG in the documented layer order
//! (docs/ARCHITECTURE.md, "Module layers"): a module uses only modules of
//! its own layer or the layers below, and no two modules use each other.
//! Read from the source: every `crate::NAME` path outside comments, per
//! top-level module (`src/NAME.rs` or `src/NAME/`).

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// Bottom to top. A module may use those of its own and lower layers.
const LAYERS: &[&[&str]] = &[
    &["config", "hash"],
    &["types"],
    &["format"],
    &["kernels"],
    &["error"],
    &["plan", "fallback"],
    // The safety filter reads plans and perception outputs only.
    &["safety"],
    &["backend"],
    &["arena"],
    &["blocks"],
    &["perception"],
    &["proposal"],
    &["refiner"],
    &["workspace"],
    &["model"],
    &["planner"],
];

/// Names after `crate::` that are macros or the crate root, not modules.
const NOT_MODULES: &[&str] = &["aligned_bytes"];

fn rust_files(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The code of a line without its `//` comment (doc links are not uses).
fn code(line: &str) -> &str {
    line.find("//").map_or(line, |i| &line[..i])
}

/// Top-level module → the modules its code names as `crate::NAME`.
fn uses() -> BTreeMap<String, BTreeSet<String>> {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let mut deps: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for f in files {
        let rel = f.strip_prefix(&src).unwrap();
        let first = rel.components().next().unwrap().as_os_str();
        let module = first.to_str().unwrap().trim_end_matches(".rs").to_string();
        if module == "lib" {
            continue; // the root declares and re-exports every module
        }
        let text = std::fs::read_to_string(&f).unwrap();
        let entry = deps.entry(module.clone()).or_default();
        for line in text.lines() {
            let c = code(line);
            let mut rest = c;
            while let Some(i) = rest.find("crate::") {
                rest = &rest[i + "crate::".len()..];
                let name: String = rest
                    .chars()
                    .take_while(|ch| ch.is_ascii_alphanumeric() || *ch == '_')
                    .collect();
                // `use crate::{a, b}` groups name several modules.
                if name.is_empty() && rest.starts_with('{') {
                    let group = &rest[1..rest.find('}').unwrap_or(rest.len())];
                    for item in group.split(',') {
                        let m: String = item
                            .trim()
                            .chars()
                            .take_while(|ch| ch.is_ascii_alphanumeric() || *ch == '_')
                            .collect();
                        if !m.is_empty() && m != module {
                            entry.insert(m);
                        }
                    }
                } else if !name.is_empty()
                    && name != module
                    && !NOT_MODULES.contains(&name.as_str())
                {
                    entry.insert(name);
                }
            }
        }
    }
    deps
}

fn layer_of(m: &str) -> Option<usize> {
    LAYERS.iter().position(|l| l.contains(&m))
}

#[test]
fn core_modules_form_a_dag_in_layer_order() {
    let deps = uses();
    let mut wrong = Vec::new();
    for (m, ds) in &deps {
        let Some(lm) = layer_of(m) else {
            wrong.push(format!(
                "{m}: not in LAYERS (add it to the layer it belongs to)"
            ));
            continue;
        };
        for d in ds {
            match layer_of(d) {
                None => wrong.push(format!("{m} -> {d}: {d} is not in LAYERS")),
                Some(ld) if ld > lm => {
                    wrong.push(format!("{m} (layer {lm}) uses {d} (layer {ld}, above it)"))
                }
                Some(ld) if ld == lm && deps.get(d).is_some_and(|x| x.contains(m)) => {
                    wrong.push(format!("{m} <-> {d}: an import circle"))
                }
                _ => {}
            }
        }
    }
    assert!(
        wrong.is_empty(),
        "module layering broken:\n{}",
        wrong.join("\n")
    );
    // The check sees real uses (it is not vacuous).
    assert!(deps["model"].contains("workspace") && deps["workspace"].contains("perception"));
    assert!(deps.len() >= 15, "{:?}", deps.keys());
}

#[test]
fn the_reader_finds_uses_and_skips_comments() {
    assert_eq!(code("use crate::a; // crate::b"), "use crate::a; ");
    assert_eq!(code("/// [`crate::model`]"), "");
}
