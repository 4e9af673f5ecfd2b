//! The report of a training run: its `metrics.jsonl` (one step record per `log_every`
//! steps, one `{"validation": …}` line per validation pass, as crates/train writes them) and
//! its checkpoints. Lines are read by field name, not through the trainer's types, so the
//! report needs no model crate, and a field it does not know is ignored.

use std::path::Path;

use serde_json::Value;

use crate::error::{ReportError, Result};
use crate::model::{num, Block, Cell, Missing, Report, Section, Subject, Table};
use crate::plot::{self, Series};

/// The metrics file inside a run folder.
pub const METRICS_FILE: &str = "metrics.jsonl";

/// One step line's numbers (NaN where a field is missing).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Step {
    pub step: f64,
    pub loss: f64,
    pub l_q: f64,
    pub l_r: f64,
    pub l_tc: f64,
    pub gate: f64,
    pub hinge_active: f64,
    pub quant_error: f64,
    pub lr: f64,
    pub grad_norm: f64,
    pub samples_per_s: f64,
    pub truncated_prompts: f64,
}

/// One validation pass.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Validation {
    pub step: f64,
    pub flow_loss: f64,
    pub action_mse: f64,
    pub baseline_mse: f64,
    pub samples: f64,
}

/// What `metrics.jsonl` holds, with the lines that could not be read.
#[derive(Debug, Clone, Default)]
pub(crate) struct Metrics {
    pub steps: Vec<Step>,
    pub validations: Vec<Validation>,
    /// `line N: why`.
    pub bad_lines: Vec<String>,
}

fn f(v: &Value, key: &str) -> f64 {
    v.get(key).and_then(Value::as_f64).unwrap_or(f64::NAN)
}

/// Parses the metrics file's text. A line that is not a JSON object, or neither a step nor a
/// validation record, is listed in `bad_lines` (a run killed mid-write leaves a cut last line);
/// a file without a single record is an error.
pub(crate) fn parse(path: &Path, bytes: &[u8]) -> Result<Metrics> {
    let mut m = Metrics::default();
    let text = String::from_utf8_lossy(bytes);
    let ends_cut = !bytes.is_empty() && !bytes.ends_with(b"\n");
    let lines: Vec<&str> = text.lines().collect();
    for (i, line) in lines.iter().enumerate() {
        let n = i + 1;
        if line.trim().is_empty() {
            continue;
        }
        let v: Value = match serde_json::from_str(line) {
            Ok(v) => v,
            Err(e) => {
                let cut = ends_cut && n == lines.len();
                m.bad_lines.push(if cut {
                    format!("line {n}: cut short (the run was stopped while writing it?): {e}")
                } else {
                    format!("line {n}: not JSON: {e}")
                });
                continue;
            }
        };
        if let Some(val) = v.get("validation") {
            m.validations.push(Validation {
                step: f(val, "step"),
                flow_loss: f(val, "flow_loss"),
                action_mse: f(val, "action_mse"),
                baseline_mse: f(val, "baseline_mse"),
                samples: f(val, "samples"),
            });
        } else if v.get("step").and_then(Value::as_f64).is_some() {
            m.steps.push(Step {
                step: f(&v, "step"),
                loss: f(&v, "loss"),
                l_q: f(&v, "l_q"),
                l_r: f(&v, "l_r"),
                l_tc: f(&v, "l_tc"),
                gate: f(&v, "gate"),
                hinge_active: f(&v, "hinge_active"),
                quant_error: f(&v, "quant_error"),
                lr: f(&v, "lr"),
                grad_norm: f(&v, "grad_norm"),
                samples_per_s: f(&v, "samples_per_s"),
                truncated_prompts: f(&v, "truncated_prompts"),
            });
        } else {
            m.bad_lines.push(format!(
                "line {n}: neither a step record (\"step\") nor a validation pass (\"validation\")"
            ));
        }
    }
    if m.steps.is_empty() && m.validations.is_empty() {
        let why = m
            .bad_lines
            .first()
            .map_or("the file is empty".to_string(), |b| {
                format!("first problem: {b}")
            });
        return Err(ReportError::Run {
            path: path.to_path_buf(),
            message: format!("holds no step or validation record ({why})"),
        });
    }
    Ok(m)
}

/// Builds the report of the run folder `root`.
pub(crate) fn report(root: &Path) -> Result<Report> {
    let path = root.join(METRICS_FILE);
    let bytes = std::fs::read(&path).map_err(|e| ReportError::Run {
        path: path.clone(),
        message: e.to_string(),
    })?;
    let m = parse(&path, &bytes)?;
    let mut flags = Vec::new();
    let mut sections = vec![overview(root, &m, &mut flags)];

    let mut loss = Section::new("loss", "Loss");
    if m.steps.is_empty() {
        loss.blocks.push(Block::Missing(Missing {
            what: "step records".into(),
            reason: format!("{METRICS_FILE} has validation passes only"),
        }));
    } else {
        let series = |name: &str, get: fn(&Step) -> f64| Series {
            name: name.into(),
            points: m.steps.iter().map(|s| (s.step, get(s))).collect(),
            dots: false,
        };
        let mut curves = vec![series("loss L", |s| s.loss), series("L_q", |s| s.l_q)];
        if m.steps.iter().any(|s| s.l_r.is_finite()) {
            curves.push(series("L_r", |s| s.l_r));
        }
        curves.push(series("L_tc (hinge)", |s| s.l_tc));
        loss.blocks.push(Block::Figure(plot::lines(
            "loss",
            "Training loss and its pieces per logged step.",
            ("step", "loss"),
            &curves,
        )?));
        if m.steps.iter().any(|s| !s.loss.is_finite()) {
            flags.push("the loss is NaN or infinite at some step".into());
            loss.blocks.push(Block::Warning(
                "The loss is not finite at some steps.".into(),
            ));
        }
        sections.push(loss);

        let mut gate = Section::new("gate", "Gate and hinge");
        gate.blocks.push(Block::Figure(plot::lines(
            "gate",
            "The STE gate g per logged step.",
            ("step", "gate g"),
            &[series("gate", |s| s.gate)],
        )?));
        gate.blocks.push(Block::Figure(plot::lines(
            "hinge",
            "Fraction of the batch whose time-consistency hinge is active.",
            ("step", "hinge active fraction"),
            &[series("hinge active", |s| s.hinge_active)],
        )?));
        if m.steps.iter().any(|s| s.quant_error.is_finite()) {
            gate.blocks.push(Block::Figure(plot::lines(
                "quant_error",
                "Relative quantization error ‖Q(H) − H‖ / ‖H‖.",
                ("step", "quantization error"),
                &[series("quant error", |s| s.quant_error)],
            )?));
        }
        sections.push(gate);

        let mut opt = Section::new("optimizer", "Optimizer");
        opt.blocks.push(Block::Figure(plot::lines(
            "lr",
            "Learning rate.",
            ("step", "lr"),
            &[series("lr", |s| s.lr)],
        )?));
        opt.blocks.push(Block::Figure(plot::lines(
            "grad_norm",
            "Gradient norm before clipping.",
            ("step", "grad norm"),
            &[series("grad norm", |s| s.grad_norm)],
        )?));
        sections.push(opt);
    }
    sections.push(validation(&m, &mut flags)?);
    Ok(Report {
        subject: Subject::TrainingRun,
        source: root.to_path_buf(),
        flags,
        sections,
    })
}

fn overview(root: &Path, m: &Metrics, flags: &mut Vec<String>) -> Section {
    let mut s = Section::new("overview", "Overview");
    let mut t = Table::new(["what", "value"]);
    let mut row = |k: &str, v: String| t.rows.push(vec![Cell::plain(k), Cell::plain(v)]);
    row("step records", m.steps.len().to_string());
    row("validation passes", m.validations.len().to_string());
    if let (Some(first), Some(last)) = (m.steps.first(), m.steps.last()) {
        row("last step", num(last.step));
        row(
            "loss, first → last record",
            format!("{} → {}", num(first.loss), num(last.loss)),
        );
        let mean_rate = m
            .steps
            .iter()
            .map(|s| s.samples_per_s)
            .filter(|v| v.is_finite())
            .sum::<f64>()
            / m.steps.len() as f64;
        row("mean samples per second", num(mean_rate));
    }
    if let Some(v) = m.validations.last() {
        row(
            "last validation",
            format!(
                "step {}: action MSE {} vs mean-action baseline {}",
                num(v.step),
                num(v.action_mse),
                num(v.baseline_mse)
            ),
        );
    }
    let truncated: f64 = m
        .steps
        .iter()
        .map(|s| s.truncated_prompts)
        .filter(|v| v.is_finite())
        .sum();
    if truncated > 0.0 {
        flags.push(format!(
            "{} prompts were cut to the preset's max_token_len",
            num(truncated)
        ));
    }
    row("prompts cut to max_token_len", num(truncated));
    row("checkpoints", checkpoints(root));
    s.blocks.push(Block::Table(t));
    for b in &m.bad_lines {
        flags.push(format!("{METRICS_FILE} {b}"));
        s.blocks
            .push(Block::Warning(format!("{METRICS_FILE} {b} — skipped.")));
    }
    s
}

fn checkpoints(root: &Path) -> String {
    let Ok(dir) = std::fs::read_dir(root.join("checkpoints")) else {
        return "none (no checkpoints/ folder)".into();
    };
    let mut names: Vec<String> = dir
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_dir())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| !n.starts_with('.'))
        .collect();
    names.sort();
    if names.is_empty() {
        "none".into()
    } else {
        names.join(", ")
    }
}

/// The pass's action MSE is below the baseline's (false when either is NaN).
fn beats(v: &Validation) -> bool {
    v.action_mse.partial_cmp(&v.baseline_mse) == Some(std::cmp::Ordering::Less)
}

fn validation(m: &Metrics, flags: &mut Vec<String>) -> Result<Section> {
    let mut s = Section::new("validation", "Validation");
    if m.validations.is_empty() {
        s.blocks.push(Block::Missing(Missing {
            what: "validation passes".into(),
            reason: format!(
                "{METRICS_FILE} has none (validation off, or the run stopped before the first)"
            ),
        }));
        return Ok(s);
    }
    s.blocks.push(Block::Text(
        "Action MSE of sampled, un-normalized actions on the validation split, against the \
         mean-action baseline (the training set's mean action at every step)."
            .into(),
    ));
    let mut t = Table::new([
        "step",
        "flow loss",
        "action MSE",
        "baseline MSE",
        "MSE / baseline",
        "samples",
    ]);
    for v in &m.validations {
        let ratio = v.action_mse / v.baseline_mse;
        let worse = !beats(v);
        t.rows.push(vec![
            Cell::plain(num(v.step)),
            Cell::plain(num(v.flow_loss)),
            if worse {
                Cell::flagged(num(v.action_mse))
            } else {
                Cell::plain(num(v.action_mse))
            },
            Cell::plain(num(v.baseline_mse)),
            Cell::plain(num(ratio)),
            Cell::plain(num(v.samples)),
        ]);
    }
    if let Some(last) = m.validations.last() {
        if !beats(last) {
            flags.push(format!(
                "the last validation's action MSE {} is not below the mean-action baseline {}",
                num(last.action_mse),
                num(last.baseline_mse)
            ));
        }
    }
    s.blocks.push(Block::Table(t));
    let points = |get: fn(&Validation) -> f64| -> Vec<(f64, f64)> {
        m.validations.iter().map(|v| (v.step, get(v))).collect()
    };
    s.blocks.push(Block::Figure(plot::lines(
        "validation_mse",
        "Validation action MSE against the mean-action baseline.",
        ("step", "MSE"),
        &[
            Series {
                name: "action MSE".into(),
                points: points(|v| v.action_mse),
                dots: true,
            },
            Series {
                name: "baseline MSE".into(),
                points: points(|v| v.baseline_mse),
                dots: false,
            },
        ],
    )?));
    s.blocks.push(Block::Figure(plot::lines(
        "validation_flow_loss",
        "Validation flow-matching loss L_q (fixed noise and times).",
        ("step", "flow loss"),
        &[Series {
            name: "flow loss".into(),
            points: points(|v| v.flow_loss),
            dots: true,
        }],
    )?));
    Ok(s)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn a_cut_last_line_is_reported_and_the_rest_kept() {
        let text = b"{\"step\":1,\"loss\":2.0}\n{\"validation\":{\"step\":1,\"action_mse\":0.5,\"baseline_mse\":1.0}}\n{\"step\":2,\"lo";
        let m = parse(Path::new("m.jsonl"), text).unwrap();
        assert_eq!(m.steps.len(), 1);
        assert_eq!(m.validations.len(), 1);
        assert_eq!(m.bad_lines.len(), 1);
        assert!(
            m.bad_lines[0].contains("line 3: cut short"),
            "{:?}",
            m.bad_lines
        );
    }

    #[test]
    fn a_file_without_records_is_an_error() {
        for text in [
            &b""[..],
            b"\n\n",
            b"garbage\n",
            b"{\"foo\":1}\n",
            b"\xff\xfe\x00",
        ] {
            let e = parse(Path::new("m.jsonl"), text).unwrap_err();
            assert!(e.to_string().contains("holds no step"), "{e}");
        }
    }
}
