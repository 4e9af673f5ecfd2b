//! `quovla`: inspect and print robot logs (MCAP, ROS1 bags, ROS2 bags), convert them to
//! training data, and train and sample QuoVLA policies.
//!
//! Exit codes: 0 success, 1 bad input (or validation findings), 2 usage errors.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Counts heap bytes so the memory plan can measure a step's activations (crates/train plan).
#[global_allocator]
static ALLOCATOR: quovla_train::plan::CountingAlloc = quovla_train::plan::CountingAlloc;

mod cat;
mod chunk_cmd;
mod convert;
mod export_cmd;
mod forward_cmd;
mod init_cmd;
mod inspect;
mod objective_cmd;
mod process;
mod report_cmd;
mod serve_cmd;
mod stale;
mod stats_cmd;
mod timefmt;
mod train_cmd;
mod validate_cmd;

#[derive(Parser)]
#[command(
    name = "quovla",
    version,
    about = "Robot logs to VLA training data, and QuoVLA training"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Summarize a log: format, time range, topics with types, counts, rates and gaps.
    Inspect {
        /// An .mcap file, a ROS1 .bag, a ROS2 bag folder, or its .db3/.mcap file.
        path: PathBuf,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Print every message, decoded from the definitions embedded in the log, in log-time order.
    Cat {
        /// An .mcap file, a ROS1 .bag, a ROS2 bag folder, or its .db3/.mcap file.
        path: PathBuf,
        /// Only these topics (repeatable).
        #[arg(long = "topic", value_name = "TOPIC")]
        topics: Vec<String>,
        /// One JSON object per line (`{"topic","type","log_time_ns","message"}`).
        #[arg(long)]
        json: bool,
        /// Folders of .msg files, for bags that embed no definitions (ROS2 Foxy/Galactic).
        #[arg(long = "msg-path", value_name = "DIR")]
        msg_path: Vec<PathBuf>,
    },
    /// Draft a commented convert config from logs: cameras, state, action, task and fps
    /// chosen from their topics, types and first messages.
    Init(init_cmd::Args),
    /// Convert logs into a LeRobot v3.0 frame dataset (time-synced at a fixed fps, one episode
    /// per log by default), with exact stats and a sync report.
    Convert(convert::ConvertArgs),
    /// Join shard datasets (`convert --shard K/N`) into one, byte-identical to a single
    /// conversion of all inputs.
    Merge(convert::MergeArgs),
    /// Write a LeRobot v3.0 dataset again as LeRobot v2.1 (what openpi's LeRobot reads).
    Export(export_cmd::Args),
    /// Recompute meta/stats.json exactly and write openpi meta/norm_stats.json.
    Stats(stats_cmd::Args),
    /// Frame dataset to a training-ready chunk dataset (normalized, padded action windows).
    Chunk(chunk_cmd::Args),
    /// Check a frame or chunk dataset; exit 1 on any error.
    Validate(validate_cmd::Args),
    /// Evaluate the QuoVLA objective's pieces on given tensors (the trainer's own functions).
    Objective(objective_cmd::Args),
    /// Run a model (preset or config, optional π0.5 weights) over given tensors: prefix,
    /// velocity, sampled actions.
    Forward(forward_cmd::Args),
    /// Train a QuoVLA policy on a chunk dataset (`--resume` continues bit for bit).
    Train(train_cmd::TrainArgs),
    /// Sample an un-normalized action chunk for a dataset frame from a checkpoint.
    Sample(train_cmd::SampleArgs),
    /// Serve a checkpoint over openpi's WebSocket policy protocol (openpi_client connects).
    Serve(serve_cmd::ServeArgs),
    /// One self-contained HTML page (PNGs beside it) about a frame dataset, a chunk dataset
    /// or a training run: histograms, sync report, sample frames, split, loss curves.
    Report(report_cmd::Args),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Inspect { path, json } => inspect::run(&path, json),
        Command::Cat {
            path,
            topics,
            json,
            msg_path,
        } => cat::run(&path, &topics, json, &msg_path),
        Command::Init(args) => init_cmd::run(&args),
        Command::Convert(args) => convert::run_convert(&args),
        Command::Merge(args) => convert::run_merge(&args),
        Command::Export(args) => export_cmd::run(&args),
        Command::Stats(args) => stats_cmd::run(&args),
        Command::Chunk(args) => chunk_cmd::run(&args),
        Command::Validate(args) => validate_cmd::run(&args),
        Command::Objective(args) => objective_cmd::run(&args),
        Command::Forward(args) => forward_cmd::run(&args),
        Command::Train(args) => train_cmd::run_train(&args),
        Command::Sample(args) => train_cmd::run_sample(&args),
        Command::Serve(args) => serve_cmd::run(&args),
        Command::Report(args) => report_cmd::run(&args),
    };
    match result {
        Ok(code) => code,
        Err(error) => {
            if is_broken_pipe(&error) {
                return ExitCode::SUCCESS;
            }
            let _ = std::io::stdout().flush();
            eprintln!("error: {}", render(&error));
            ExitCode::from(1)
        }
    }
}

/// The error and its causes, `: `-separated. quovla's library errors either print their
/// cause or return it from `source()`, never both (DESIGN §16), so each level is printed once.
fn render(error: &anyhow::Error) -> String {
    error
        .chain()
        .map(|cause| cause.to_string())
        .collect::<Vec<_>>()
        .join(": ")
}

/// `quovla cat x | head` closes our stdout early; that is not an error.
fn is_broken_pipe(error: &anyhow::Error) -> bool {
    error.chain().any(|cause| {
        cause
            .downcast_ref::<std::io::Error>()
            .is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe)
    })
}
