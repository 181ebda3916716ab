//! Host tools of the `diffrefiner` core, as examples and benches of this
//! package (`cargo run --release --example plan`, `cargo build --release
//! --example instructions`, `cargo bench --bench plan`, all from the
//! repository root): their dependencies (clap, serde_json, criterion) stay
//! out of the core's own test builds.
