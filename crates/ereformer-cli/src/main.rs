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
    /// Score predicted depth against ground truth with the reference's metrics.
    Eval(commands::eval::EvalArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Eval(args) => commands::eval::run(args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
