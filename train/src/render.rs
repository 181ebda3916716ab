//! `diffrefiner-train render`: a scene drawn in BEV as PNG.

#[derive(clap::Args, Debug)]
pub struct RenderArgs {
    /// Split of the generated scene.
    #[arg(long, value_enum, default_value = "test")]
    pub split: crate::world::Split,
    /// Index of the generated scene.
    #[arg(long, default_value_t = 0)]
    pub index: u64,
    /// Dataset seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Render this JSON scene instead of a generated one.
    #[arg(long)]
    pub scene: Option<std::path::PathBuf>,
    /// Output PNG.
    #[arg(long)]
    pub out: std::path::PathBuf,
}

pub fn run(args: &RenderArgs) -> anyhow::Result<()> {
    anyhow::bail!("render is not implemented yet ({args:?})")
}
