//! Host tools of the `diffrefiner` core, as examples and benches of this
//! package (`cargo run --release --example plan`, `cargo build --release
//! --example instructions`, `cargo bench --bench plan`, all from the
//! repository root): their dependencies (clap, serde_json, criterion) stay
//! out of the core's own test builds.

use diffrefiner::kernels::opt::isa::{self, Isa};

/// Applies the instruction-set cap named by `DIFFREFINER_ISA`
/// (`diffrefiner::kernels::opt::isa`; unset: the machine's best) and
/// returns the level the kernels now use. An unknown level, or one this
/// machine cannot run, is an error that names the value.
pub fn isa_from_env() -> Result<Isa, String> {
    let v = std::env::var(isa::ENV_VAR).ok();
    isa::cap_from_env_value(v.as_deref())
        .map_err(|e| format!("{}={}: {e}", isa::ENV_VAR, v.unwrap_or_default()))
}
