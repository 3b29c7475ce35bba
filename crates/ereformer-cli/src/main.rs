//! `ereformer`: event-camera recordings to dense depth maps with the EReFormer network.

#[macro_use]
mod console;
mod commands;

use clap::{Parser, Subcommand};

/// The recording formats every command that takes a recording reads, one command each.
pub const FORMATS_HELP: &str = "\
Recordings (told apart by their content, not their names):
  MCAP (ROS 1 or ROS 2 event messages)    ereformer infer drive.mcap -w W -o depth.mcap
  rosbag2 folder (sqlite3 .db3 or split MCAP), or a lone .db3
                                          ereformer infer rosbag2_2024_05_01/ -w W -o depth.mcap
  ROS 1 bag 2.0 (MVSEC's .bag)            ereformer infer outdoor_day1.bag --topic /davis/left/events -w W -o depth.mcap
  Prophesee RAW (EVT 2.0, 2.1, 3.0)       ereformer infer recording.raw -w W -o depth.mcap
  Prophesee DAT (CD events)               ereformer infer recording_td.dat -w W -o depth.mcap
  iniVation AEDAT 4                       ereformer infer dvSave.aedat4 -w W -o depth.mcap
  HDF5, DSEC layout (events/x,y,p,t)      ereformer infer events.h5 --sensor-size 640x480 -w W -o depth.mcap
  HDF5, MVSEC layout (davis/left/events)  ereformer infer outdoor_day1_data.hdf5 --sensor-size 346x260 -w W -o depth.mcap
Depth for eval, train and ground-truth previews: a depth sensor_msgs/Image topic of an MCAP, ROS 1
bag or rosbag2 recording, or MVSEC's NAME_gt.hdf5 (found beside NAME_data.hdf5).";

#[derive(Parser)]
#[command(name = "ereformer", version, about, long_about = None, after_help = FORMATS_HELP)]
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
        // The reader of our stdout has gone (`… | head`): it has what it wanted.
        Err(err) if console::is_closed_pipe(&err) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            note!("error: {}", error_chain(&err));
            std::process::ExitCode::FAILURE
        }
    }
}

/// The error and its causes joined by ": ", leaving out a cause whose text the message already
/// holds: the library's errors name their cause in their own message (for callers that print
/// only that) and also return it as `source()`, so anyhow's `{:#}` would print it twice.
fn error_chain(err: &anyhow::Error) -> String {
    let mut message = String::new();
    for cause in err.chain() {
        let text = cause.to_string();
        if message.is_empty() {
            message = text;
        } else if !message.contains(&text) {
            message.push_str(": ");
            message.push_str(&text);
        }
    }
    message
}

#[cfg(test)]
mod tests {
    use super::error_chain;

    #[test]
    fn a_cause_already_in_the_message_is_not_repeated() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        let named = anyhow::Error::new(io).context("w.safetensors: cannot read: no such file");
        let err = named.context("loading weights w.safetensors");
        assert_eq!(
            error_chain(&err),
            "loading weights w.safetensors: w.safetensors: cannot read: no such file"
        );
        let plain = anyhow::anyhow!("bad magic").context("reading x.raw");
        assert_eq!(error_chain(&plain), "reading x.raw: bad magic");
    }
}
