//! The `diffrefiner-train` command line.

use clap::{Parser, Subcommand};
use diffrefiner_train::{
    bench_peer, drive, eval, export, quantize, render, scene_json, scorer, train, world,
};

#[derive(Parser)]
#[command(
    name = "diffrefiner-train",
    version,
    about = "Synthetic driving world, expert, scorer and trainer for diffrefiner"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Generate scenes (and their sensor samples) deterministically from (split, seed, index).
    Gen(world::gen::GenArgs),
    /// Score a planner over test scenes with NAVSIM-style PDM metrics.
    Score(scorer::cli::ScoreArgs),
    /// Draw a scene in BEV (map, agents, expert) beside its sensor raster, as PNG.
    Render(render::RenderArgs),
    /// Write a generated scene in the JSON scene format.
    ExportJson(scene_json::ExportArgs),
    /// Read and validate a JSON scene file (and optionally write it back out).
    ImportJson(scene_json::ImportArgs),
    /// Export the float weight blob, reference outputs and demo scenes.
    Export(export::ExportArgs),
    /// Write a JSON scene's model inputs (raster + ego) as a runtime input file.
    Input(export::InputArgs),
    /// Score the model's stages (anchor, proposal, refined) and cv on test scenes.
    Eval(eval::EvalArgs),
    /// Calibrate on Train-split scenes and write the int8 weight blob.
    Quantize(quantize::QuantizeArgs),
    /// Train the float DiffRefiner (k-means anchors, perception stage, end-to-end stage).
    Train(train::TrainArgs),
    /// Time the runtime's plans against candle's forward pass (interleaved medians).
    BenchPeer(bench_peer::BenchPeerArgs),
    /// Drive routes through generated towns in closed loop (Bench2Drive-style DS, SR, RC).
    Drive(drive::DriveArgs),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    // Every command that runs the core's kernels honours the cap.
    let v = std::env::var(diffrefiner::kernels::opt::isa::ENV_VAR).ok();
    diffrefiner::kernels::opt::isa::cap_from_env_value(v.as_deref()).map_err(|e| {
        anyhow::anyhow!(
            "{}={}: {e}",
            diffrefiner::kernels::opt::isa::ENV_VAR,
            v.unwrap_or_default()
        )
    })?;
    match cli.cmd {
        Cmd::Gen(a) => world::gen::run(&a),
        Cmd::Score(a) => scorer::cli::run(&a),
        Cmd::Render(a) => render::run(&a),
        Cmd::ExportJson(a) => scene_json::export_cmd(&a),
        Cmd::ImportJson(a) => scene_json::import_cmd(&a),
        Cmd::Export(a) => export::run(&a),
        Cmd::Input(a) => export::input_cmd(&a),
        Cmd::Eval(a) => eval::run(&a),
        Cmd::Quantize(a) => quantize::run(&a),
        Cmd::Train(a) => train::run(&a),
        Cmd::BenchPeer(a) => bench_peer::run(&a),
        Cmd::Drive(a) => drive::run(&a),
    }
}
