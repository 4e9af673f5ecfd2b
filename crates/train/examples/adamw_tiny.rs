//! Times one `AdamW::step` (global-norm clipping + the update of every parameter, as the
//! trainer runs it) over the `tiny` preset's parameters, for bench/run_train_bench.sh: the
//! optimizer column next to `cargo bench -p quovla-model --bench model` (whose "step" uses a
//! plain SGD update instead).
//!
//! ```sh
//! cargo run --release -p quovla-train --example adamw_tiny -- [ITERS] [JSON_PATH]
//! ```
//!
//! The gradients come from `Σ p²` (one per parameter; AdamW's cost does not depend on their
//! values). Median of ITERS (default 10) after one warm-up, once with the quotient block and
//! once without (the "plain" variant's parameter list).

use std::time::Instant;

use candle_core::{Device, Tensor};
use quovla_model::{ModelConfig, QuoVla};
use quovla_train::{AdamW, AdamWOptions};

type BoxResult<T> = Result<T, Box<dyn std::error::Error>>;

fn time_adamw(quotient: bool, iters: usize) -> BoxResult<(f64, usize)> {
    let mut c = ModelConfig::tiny();
    c.quotient.enabled = quotient;
    let model = QuoVla::new(c, 0, &Device::Cpu)?;
    // QUOVLA_ADAMW_FILTER=substring: only the parameters whose name contains it (to see
    // which parameters the time goes to).
    let filter = std::env::var("QUOVLA_ADAMW_FILTER").unwrap_or_default();
    let vars: Vec<_> = model
        .params()
        .vars()
        .into_iter()
        .filter(|(n, _)| n.contains(&filter))
        .collect();
    let mut loss = Tensor::zeros((), candle_core::DType::F32, &Device::Cpu)?;
    for (_, v) in &vars {
        loss = (loss + v.as_tensor().sqr()?.sum_all()?)?;
    }
    let grads = loss.backward()?;
    let mut opt = AdamW::new(&vars, AdamWOptions::default())?;
    opt.step(&vars, &grads, 2.5e-5)?;
    let mut t = Vec::with_capacity(iters);
    for _ in 0..iters {
        let start = Instant::now();
        opt.step(&vars, &grads, 2.5e-5)?;
        t.push(start.elapsed().as_secs_f64() * 1e3);
    }
    t.sort_by(f64::total_cmp);
    let n = vars.iter().map(|(_, v)| v.elem_count()).sum();
    Ok((t[t.len() / 2], n))
}

fn main() -> BoxResult<()> {
    let mut args = std::env::args().skip(1);
    let iters: usize = match args.next() {
        Some(s) => s.parse()?,
        None => 10,
    };
    let json_path = args.next();
    let mut results = serde_json::Map::new();
    for (name, quotient) in [("with quotient", true), ("without quotient", false)] {
        let (ms, n) = time_adamw(quotient, iters.max(1))?;
        println!("adamw step (clip + update), tiny {name:<17} {n:>9} params  {ms:8.2} ms");
        results.insert(
            name.into(),
            serde_json::json!({"optimizer_ms": ms, "params": n}),
        );
    }
    if let Some(p) = json_path {
        std::fs::write(p, serde_json::to_string_pretty(&results)?)?;
    }
    Ok(())
}
