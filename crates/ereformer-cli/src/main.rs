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
    /// Topics, message types, event counts, sensor size and time span of a recording.
    Info(commands::info::InfoArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Info(args) => commands::info::run(args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
