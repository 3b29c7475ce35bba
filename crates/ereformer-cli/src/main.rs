//! `ereformer`: event-camera recordings to dense depth maps with the EReFormer network.

mod commands;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "ereformer", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Benchmark one network step on random inputs.
    Bench(commands::bench::BenchArgs),
    /// Convert a checkpoint to safetensors (with its configuration in the metadata).
    Convert(commands::convert::ConvertArgs),
    /// Estimate depth from an event recording (the main job).
    Infer(commands::infer::InferArgs),
    /// Write untrained, seeded weights for a preset.
    Init(commands::init::InitArgs),
    /// Run the network over a .npy stack of event tensors.
    Predict(commands::predict::PredictArgs),
    /// Score predicted depth against ground truth with the reference's metrics.
    Eval(commands::eval::EvalArgs),
    /// Train the network on recordings with ground-truth depth.
    Train(commands::train::TrainArgs),
    /// Topics, message types, event counts, sensor size and time span of a recording.
    Info(commands::info::InfoArgs),
    /// Simulate an event camera in a procedural street: events, depth and poses as MCAP.
    Simulate(commands::simulate::SimulateArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Bench(args) => commands::bench::run(args),
        Command::Convert(args) => commands::convert::run(args),
        Command::Infer(args) => commands::infer::run(args),
        Command::Init(args) => commands::init::run(args),
        Command::Predict(args) => commands::predict::run(args),
        Command::Eval(args) => commands::eval::run(args),
        Command::Info(args) => commands::info::run(args),
        Command::Simulate(args) => commands::simulate::run(args),
        Command::Train(args) => commands::train::run_command(args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
