//! `quovla serve`: a checkpoint behind openpi's WebSocket policy protocol until SIGINT or
//! SIGTERM (docs/serve.md).

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use anyhow::Context;
use quovla_serve::{LogSink, ObsMap, ServeOptions, Server};
use quovla_train::policy::Policy;

/// `quovla serve` arguments.
#[derive(clap::Args)]
pub struct ServeArgs {
    /// A checkpoint folder, or a run folder (its latest checkpoint).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    /// Port to listen on (0: any free port; the one taken is printed).
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// `cpu`, or `cuda:N` when built with the `cuda` feature.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Actions per returned chunk: the first N of the model's horizon (default: all).
    #[arg(long)]
    pub action_horizon: Option<usize>,
    /// A TOML file naming the observation keys (docs/serve.md); default: openpi's names.
    #[arg(long)]
    pub obs_map: Option<PathBuf>,
    /// Requests sampled together at most (from concurrent clients).
    #[arg(long, default_value_t = 8)]
    pub max_batch: usize,
    /// Connections served at once.
    #[arg(long, default_value_t = 128)]
    pub max_connections: usize,
    /// Largest observation message accepted, in MiB.
    #[arg(long, default_value_t = 64)]
    pub max_message_mib: usize,
    /// Noise seed of the requests that name none (request k gets seed + k).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Seconds between latency lines in the log (0: none; `GET /stats` answers any time).
    #[arg(long, default_value_t = 60)]
    pub stats_every: u64,
}

/// Serves until interrupted; exit 0 after a clean shutdown.
pub fn run(args: &ServeArgs) -> anyhow::Result<ExitCode> {
    crate::process::share_one_pool();
    // A steady resident set: freed tensor memory stays in the process (as in `quovla train`).
    crate::process::keep_freed_memory();
    let device = crate::train_cmd::device(&args.device)?;
    let policy = Policy::load(&args.checkpoint, &device)
        .with_context(|| format!("loading {}", args.checkpoint.display()))?;
    let map = match &args.obs_map {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            ObsMap::from_toml(&text, policy.cameras())
                .with_context(|| format!("{}", path.display()))?
        }
        None => ObsMap::defaults(policy.cameras()),
    };
    let shape = policy.shape().clone();
    let options = ServeOptions {
        action_horizon: args.action_horizon,
        max_message_bytes: args.max_message_mib.saturating_mul(1 << 20),
        max_connections: args.max_connections,
        max_batch: args.max_batch,
        seed: args.seed,
        stats_every: (args.stats_every > 0).then(|| Duration::from_secs(args.stats_every)),
    };
    let log: LogSink = Arc::new(|line: &str| eprintln!("{} quovla serve: {line}", now()));
    let keys: Vec<String> = map
        .cameras
        .iter()
        .map(|c| c.key.clone())
        .chain(map.state.iter().cloned())
        .chain([map.prompt.clone()])
        .collect();
    let banner = format!(
        "step {} of {}: {} actions x {} dims per chunk, {} Euler steps; observation keys {}",
        policy.step(),
        args.checkpoint.display(),
        args.action_horizon.unwrap_or(shape.horizon),
        shape.action_dim,
        policy.sample_steps(),
        keys.join(", ")
    );
    let server = Server::bind(
        (args.host.as_str(), args.port),
        Arc::new(policy),
        map,
        options,
        log.clone(),
        &args.checkpoint.display().to_string(),
    )?;
    let shutdown = server.shutdown_flag();
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        // A second signal while shutting down exits at once.
        signal_hook::flag::register_conditional_shutdown(signal, 1, shutdown.clone())
            .context("installing the signal handler")?;
        signal_hook::flag::register(signal, shutdown.clone())
            .context("installing the signal handler")?;
    }
    let addr = server.local_addr()?;
    log(&banner);
    // The one line on stdout: scripts wait for it (and read the port when --port 0).
    println!("listening on ws://{addr}");
    std::io::stdout().flush()?;
    let summary = server.run()?;
    log(&format!(
        "shut down; {}",
        quovla_serve::server::summary_line(&summary)
    ));
    Ok(ExitCode::SUCCESS)
}

fn now() -> String {
    let ns = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    crate::timefmt::utc(ns)
}
