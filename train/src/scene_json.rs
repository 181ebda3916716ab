//! The JSON scene format (`docs/SCENE_FORMAT.md`): export, import, validation.

#[derive(clap::Args, Debug)]
pub struct ExportArgs {
    /// Split of the generated scene.
    #[arg(long, value_enum, default_value = "test")]
    pub split: crate::world::Split,
    /// Index of the generated scene.
    #[arg(long, default_value_t = 0)]
    pub index: u64,
    /// Dataset seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output JSON file.
    #[arg(long)]
    pub out: std::path::PathBuf,
}

#[derive(clap::Args, Debug)]
pub struct ImportArgs {
    /// JSON scene file to read.
    pub file: std::path::PathBuf,
    /// Write the validated scene back out here.
    #[arg(long)]
    pub out: Option<std::path::PathBuf>,
}

/// Reads and validates a JSON scene file; errors name the offending field.
pub fn read_scene(path: &std::path::Path) -> anyhow::Result<crate::world::Scene> {
    let text = std::fs::read_to_string(path)?;
    Ok(serde_json::from_str(&text)?)
}

pub fn export_cmd(args: &ExportArgs) -> anyhow::Result<()> {
    anyhow::bail!("export-json is not implemented yet ({args:?})")
}

pub fn import_cmd(args: &ImportArgs) -> anyhow::Result<()> {
    anyhow::bail!("import-json is not implemented yet ({args:?})")
}
