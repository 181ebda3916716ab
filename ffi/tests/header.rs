//! The committed `include/diffrefiner.h` is what cbindgen generates from
//! `ffi/capi/src/lib.rs` (the crate diffrefiner-capi, which this package's
//! staticlib and cdylib re-export) with `ffi/cbindgen.toml`. Regenerate it
//! with `DIFFREFINER_BLESS=1 cargo test -p diffrefiner-ffi --test header`.

use std::path::Path;

#[test]
fn committed_header_matches_cbindgen() {
    let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let header = crate_dir.join("../include/diffrefiner.h");
    let config = cbindgen::Config::from_file(crate_dir.join("cbindgen.toml"))
        .expect("reading ffi/cbindgen.toml");
    let mut generated = Vec::new();
    cbindgen::Builder::new()
        .with_crate(crate_dir.join("capi"))
        .with_config(config)
        .generate()
        .expect("cbindgen failed on ffi/capi/src/lib.rs")
        .write(&mut generated);
    let generated = String::from_utf8(generated).expect("header is UTF-8");
    if std::env::var_os("DIFFREFINER_BLESS").is_some() {
        std::fs::write(&header, &generated).expect("writing include/diffrefiner.h");
        return;
    }
    let committed = std::fs::read_to_string(&header).unwrap_or_default();
    if committed != generated {
        let first = committed
            .lines()
            .zip(generated.lines())
            .position(|(a, b)| a != b)
            .unwrap_or(committed.lines().count().min(generated.lines().count()));
        panic!(
            "include/diffrefiner.h is stale (first difference at line {}:\n  committed: {:?}\n  generated: {:?}).\n\
             Regenerate: DIFFREFINER_BLESS=1 cargo test -p diffrefiner-ffi --test header",
            first + 1,
            committed.lines().nth(first).unwrap_or("<end>"),
            generated.lines().nth(first).unwrap_or("<end>"),
        );
    }
}
