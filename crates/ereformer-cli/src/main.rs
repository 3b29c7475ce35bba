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
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
