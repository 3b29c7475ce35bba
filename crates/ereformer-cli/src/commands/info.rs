//! `ereformer info FILE [--topic T] [--json]`: what a recording holds (`docs/formats.md` §10). The
//! facts come from `ereformer_core::events::file_info`; this file only formats them.

use std::path::PathBuf;

use anyhow::Context;
use ereformer_core::events::{file_info, FileInfo, InfoOptions};

#[derive(clap::Args, Debug)]
#[command(after_help = crate::FORMATS_HELP)]
pub struct InfoArgs {
    /// A recording: MCAP, a rosbag2 folder (or its .db3), a ROS 1 .bag, Prophesee .raw
    /// (EVT 2.0, 2.1, 3.0) or .dat, AEDAT 4 (.aedat4), HDF5 (DSEC or MVSEC layout). The format
    /// is told from the content, not the name.
    pub file: PathBuf,
    /// Report only this topic (for single-stream files: the AEDAT4 stream, or the MVSEC
    /// camera `davis/right`).
    #[arg(long)]
    pub topic: Option<String>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Skip damaged chunks (counted in the warnings) instead of stopping at the first.
    #[arg(long)]
    pub lenient: bool,
}

pub fn run(args: InfoArgs) -> anyhow::Result<()> {
    let outcome = file_info(
        &args.file,
        &InfoOptions {
            topic: args.topic.clone(),
            lenient: args.lenient,
        },
    );
    // What was read, then the warnings and the error (stderr), whether or not stdout took it.
    let written = if args.json {
        let text = serde_json::to_string_pretty(&outcome.info).context("formatting JSON")?;
        outln!("{text}")
    } else {
        out!("{}", table(&outcome.info))
    };
    for w in &outcome.info.warnings {
        note!("warning: {w}");
    }
    match outcome.error {
        Some(e) => Err(anyhow::Error::new(e).context(format!("reading {}", args.file.display()))),
        None => Ok(written?),
    }
}

fn opt<T: std::fmt::Display>(v: &Option<T>) -> String {
    v.as_ref()
        .map(|v| v.to_string())
        .unwrap_or_else(|| "-".into())
}

fn table(info: &FileInfo) -> String {
    let mut out = format!(
        "{}  ({})\n",
        info.file,
        info.format.unwrap_or("unknown format")
    );
    for t in &info.topics {
        match (&t.topic, t.messages) {
            (Some(topic), messages) => {
                out += &format!(
                    "  {}  [{} / {}{}]  {} messages\n",
                    topic,
                    t.schema,
                    t.message_encoding,
                    if t.schema_encoding.is_empty() {
                        String::new()
                    } else {
                        format!(", schema {}", t.schema_encoding)
                    },
                    messages.unwrap_or(0)
                );
            }
            (None, _) => {
                out += &format!(
                    "  events{}  [{}]\n",
                    t.stream
                        .as_ref()
                        .map(|s| format!(" of stream {s}"))
                        .unwrap_or_default(),
                    t.schema
                );
            }
        }
        for s in &t.skipped {
            out += &format!("    skipped {} {} packets\n", s.count, s.kind);
        }
        if let Some(e) = &t.events {
            out += &format!(
                "    encoding {}  sensor {}x{}  frame_id {}\n",
                opt(&e.encoding),
                opt(&e.width),
                opt(&e.height),
                opt(&e.frame_id)
            );
            out += &format!(
                "    events {} (on {}, off {})  triggers {}  dropped out of sensor {}\n",
                e.events, e.on, e.off, e.triggers, e.dropped
            );
            out += &format!(
                "    t {} .. {} us  span {} s  mean rate {} ev/s\n",
                opt(&e.first_t_us),
                opt(&e.last_t_us),
                e.duration_s
                    .map(|d| format!("{d:.6}"))
                    .unwrap_or_else(|| "-".into()),
                e.mean_rate_ev_per_s
                    .map(|r| format!("{r:.0}"))
                    .unwrap_or_else(|| "-".into())
            );
        }
    }
    out
}
