//! `cargo bench -p quovla-model`: forward, backward and a full step of the `tiny` preset at
//! batch 8 on the CPU, and what the quotient block and the raw branch cost on top of the
//! plain π0.5 forward (quotient off, no raw branch).
//!
//! Plain std timing (median of N runs after a warm-up), so it needs no bench framework.
//! Set `QUOVLA_BENCH_ITERS` to change N (default 10), `QUOVLA_BENCH_JSON` to a path to
//! also write the numbers as JSON, and `QUOVLA_BENCH_ONLY` to run only the settings whose name
//! contains it (for profiling one of them).

use std::time::Instant;

#[path = "common/batch.rs"]
mod bench_batch;
// The binary's process-wide settings, so the bench runs as `quovla train` does.
#[path = "../../cli/src/process.rs"]
mod process;
use bench_batch::batch;

use candle_core::Device;
use quovla_model::{ModelConfig, ObjectiveConfig, QuoVla};

fn median_ms(
    iters: usize,
    mut f: impl FnMut() -> Result<(), Box<dyn std::error::Error>>,
) -> Result<f64, Box<dyn std::error::Error>> {
    f()?;
    let mut t = Vec::with_capacity(iters);
    for _ in 0..iters {
        let start = Instant::now();
        f()?;
        t.push(start.elapsed().as_secs_f64() * 1e3);
    }
    t.sort_by(f64::total_cmp);
    Ok(t[t.len() / 2])
}

fn main() -> Result<(), String> {
    // As `quovla train` does: freed memory kept, one pool of threads, the whole run on one
    // of its workers.
    process::keep_freed_memory();
    let threads = process::share_one_pool();
    quovla_model::threads::on_worker(|| run(threads).map_err(|e| e.to_string()))
}

fn run(threads: usize) -> Result<(), Box<dyn std::error::Error>> {
    let iters: usize = std::env::var("QUOVLA_BENCH_ITERS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10);
    let only = std::env::var("QUOVLA_BENCH_ONLY").unwrap_or_default();
    let b = 8;
    let mut results = serde_json::Map::new();
    let variants = [
        ("quovla (quotient + raw branch)", true, true),
        ("quotient, no raw branch", true, false),
        (
            "plain pi05 forward (no quotient, no raw branch)",
            false,
            false,
        ),
    ];
    println!(
        "tiny preset, batch {b}, CPU ({} threads), median of {iters}",
        threads
    );
    for (name, quotient, dual) in variants {
        if !name.contains(only.as_str()) {
            continue;
        }
        let mut c = ModelConfig::tiny();
        c.quotient.enabled = quotient;
        let model = QuoVla::new(c, 0, &Device::Cpu)?;
        let (input, flow) = batch(&model, b)?;
        let objective = ObjectiveConfig {
            dual_branch: dual,
            ..Default::default()
        };
        let forward = median_ms(iters, || {
            model.loss(&input, &flow, &objective)?;
            Ok(())
        })?;
        let step = median_ms(iters, || {
            let out = model.loss(&input, &flow, &objective)?;
            let grads = out.loss.backward()?;
            for (_, var) in model.params().vars() {
                if let Some(g) = grads.get(var.as_tensor()) {
                    // A plain SGD update stands in for the optimizer (the trainer's AdamW is
                    // benchmarked with the trainer).
                    var.set(&(var.as_tensor() - (g * 1e-6)?)?)?;
                }
            }
            Ok(())
        })?;
        let backward = step - forward;
        println!("{name:<50} forward {forward:8.1} ms  backward+update {backward:8.1} ms  step {step:8.1} ms  ({:.1} samples/s)", b as f64 * 1e3 / step);
        results.insert(
            name.into(),
            serde_json::json!({"forward_ms": forward, "backward_ms": backward, "step_ms": step}),
        );
    }
    if let Ok(path) = std::env::var("QUOVLA_BENCH_JSON") {
        std::fs::write(path, serde_json::to_string_pretty(&results)?)?;
    }
    Ok(())
}
