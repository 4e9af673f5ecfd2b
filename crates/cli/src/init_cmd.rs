//! `quovla init LOG...`: a commented convert config drafted from the logs
//! ([`quovla_init`]), printed or written to `--output`.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use quovla_init::DraftOptions;

/// Arguments of `quovla init`.
#[derive(clap::Args)]
pub struct Args {
    /// Logs: .mcap, .bag, ROS2 bag folders, or folders searched recursively for them.
    #[arg(required = true, value_name = "LOG")]
    pub logs: Vec<PathBuf>,
    /// Write the config here (default: print it).
    #[arg(long, value_name = "CONFIG.toml")]
    pub output: Option<PathBuf>,
    /// Replace an existing file at `--output`.
    #[arg(long)]
    pub overwrite: bool,
    /// Every camera's size (`WxH`, openpi's resize_with_pad), or `keep` for the log's size.
    #[arg(long, value_name = "WxH|keep", default_value = "224x224")]
    pub resize: String,
    /// Folders of .msg files for bags that embed no definitions.
    #[arg(long = "msg-path", value_name = "DIR")]
    pub msg_path: Vec<PathBuf>,
}

fn parse_resize(text: &str) -> anyhow::Result<Option<(u32, u32)>> {
    if text == "keep" {
        return Ok(None);
    }
    let parsed = text
        .split_once(['x', '×'])
        .and_then(|(w, h)| Some((w.trim().parse::<u32>().ok()?, h.trim().parse::<u32>().ok()?)))
        .filter(|&(w, h)| (1..=8192).contains(&w) && (1..=8192).contains(&h));
    match parsed {
        Some(size) => Ok(Some(size)),
        None => anyhow::bail!("--resize {text:?}: expected WxH (e.g. 224x224) or keep"),
    }
}

/// Runs `quovla init`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let resize = parse_resize(&args.resize)?;
    if let Some(path) = &args.output {
        if !args.overwrite && path.symlink_metadata().is_ok() {
            anyhow::bail!(
                "{}: already exists (--overwrite replaces it)",
                path.display()
            );
        }
    }
    let logs = quovla_convert::expand_inputs(&args.logs)?;
    let survey = quovla_init::survey(&logs, &args.msg_path)?;
    let draft = quovla_init::draft(&survey, &DraftOptions { resize })?;
    match &args.output {
        Some(path) => {
            quovla_atomic::replace_file_bytes(path, draft.toml.as_bytes())?;
            eprintln!(
                "wrote {}: fps {}, {} cameras, state {} dims, action {} dims, task from {} ({} logs surveyed); check it, then: quovla convert --config {} --output DATASET {}",
                path.display(),
                draft.fps,
                draft.cameras.len(),
                draft.state_dims,
                draft.action_dims,
                draft.task,
                logs.len(),
                path.display(),
                args.logs
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(" ")
            );
        }
        None => {
            let mut out = std::io::stdout().lock();
            out.write_all(draft.toml.as_bytes())?;
            out.flush()?;
        }
    }
    Ok(ExitCode::SUCCESS)
}
