//! `diffrefiner-train gen`: writes generated scenes and sensor samples to disk.

use super::Split;

#[derive(clap::Args, Debug)]
pub struct GenArgs {
    /// Which split to generate.
    #[arg(long, value_enum)]
    pub split: Split,
    /// Number of scenes.
    #[arg(long)]
    pub count: u64,
    /// Dataset seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output directory.
    #[arg(long)]
    pub out: std::path::PathBuf,
}

pub fn run(args: &GenArgs) -> anyhow::Result<()> {
    anyhow::bail!("gen is not implemented yet ({args:?})")
}
