//! `diffrefiner-train score`.

#[derive(clap::Args, Debug)]
pub struct ScoreArgs {
    /// Planner to score.
    #[arg(long, default_value = "expert")]
    pub planner: String,
    /// Split to score on.
    #[arg(long, value_enum, default_value = "test")]
    pub split: crate::world::Split,
    /// Number of scenes.
    #[arg(long, default_value_t = 100)]
    pub count: u64,
    /// Dataset seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: &ScoreArgs) -> anyhow::Result<()> {
    anyhow::bail!("score is not implemented yet ({args:?})")
}
