//! Stats over 10 M frames × 32 dims (robot-state-like data), both passes, fed in
//! episode-sized batches; then, on the same data in the same run, numpy's exact
//! `np.quantile` (+ mean/std/min/max) when the repository's venv is there.
//!
//! `cargo bench -p quovla-stats` — `QUOVLA_STATS_BENCH_FRAMES` changes the frame count,
//! `QUOVLA_STATS_BENCH_NUMPY=0` skips numpy. The sequential numbers (pass 1 + pass 2 in
//! episode batches) are one core; `Stats::exact_from_slice` uses all cores.

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use quovla_stats::{Pass1, Pass2, Stats};

const DIMS: usize = 32;
const EPISODE: usize = 500;

/// Deterministic data: per dimension a different kind (smooth joint-like signals with
/// noise, uniform, a few discrete levels, heavy tails, a constant).
fn data(frames: usize) -> Vec<f32> {
    let mut s = 0x1234_5678_9abc_def0u64;
    let mut next = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut out = Vec::with_capacity(frames * DIMS);
    for f in 0..frames {
        let t = f as f64 * 0.05;
        for d in 0..DIMS {
            let v = match d % 8 {
                0..=2 => {
                    (t * (0.3 + 0.05 * d as f64)).sin() * (1.0 + d as f64 * 0.1)
                        + 0.01 * (next() - 0.5)
                }
                3 => next() * 2.0 - 1.0,
                4 => (next() * 5.0).floor() * 0.25,
                5 => 1.0 / (next() - 0.5),
                6 => -(next() + 1e-12).ln(),
                _ => {
                    if d == 31 {
                        0.5
                    } else {
                        next() * 1e-3
                    }
                }
            };
            out.push(v as f32);
        }
    }
    out
}

fn main() {
    // `cargo test --all-targets` runs this binary without `--bench` (and unoptimized):
    // then only a smoke run, so the test suite stays fast.
    let benching = std::env::args().any(|a| a == "--bench");
    let frames: usize = std::env::var("QUOVLA_STATS_BENCH_FRAMES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(if benching { 10_000_000 } else { 20_000 });
    let t = Instant::now();
    let values = data(frames);
    println!(
        "data: {frames} frames x {DIMS} dims ({:.2} s to generate)",
        t.elapsed().as_secs_f64()
    );

    let t = Instant::now();
    let mut p1 = Pass1::new(DIMS).expect("dims");
    for ep in values.chunks(EPISODE * DIMS) {
        p1.update(ep).expect("finite data");
    }
    let t1 = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let mut p2 = Pass2::new(&p1).expect("frames");
    for ep in values.chunks(EPISODE * DIMS) {
        p2.update(ep).expect("finite data");
    }
    let stats = p2.finish().expect("same data");
    let t2 = t.elapsed().as_secs_f64();
    let ours = t1 + t2;
    println!("quovla-stats: pass 1 {t1:.3} s, pass 2 + finish {t2:.3} s, total {ours:.3} s");
    println!(
        "  ({:.2} ns per value per pass; dim 0: q01 {} q50 {} q99 {})",
        ours / 2.0 / (frames * DIMS) as f64 * 1e9,
        stats.q01[0],
        stats.q50[0],
        stats.q99[0]
    );
    let t = Instant::now();
    let again = Stats::exact_from_slice(&values, DIMS).expect("stats");
    println!(
        "Stats::exact_from_slice (one slice): {:.3} s",
        t.elapsed().as_secs_f64()
    );
    assert_eq!(again, stats);
    // Per-episode stats (what meta/episodes needs): many small slices.
    let episodes = (frames / EPISODE).min(2000);
    let t = Instant::now();
    for ep in values.chunks(EPISODE * DIMS).take(episodes) {
        std::hint::black_box(Stats::exact_from_slice(ep, DIMS).expect("stats"));
    }
    println!(
        "per-episode Stats::exact_from_slice ({EPISODE} frames x {DIMS} dims): {:.1} us each",
        t.elapsed().as_secs_f64() / episodes.max(1) as f64 * 1e6
    );

    if !benching || std::env::var("QUOVLA_STATS_BENCH_NUMPY").as_deref() == Ok("0") {
        return;
    }
    let python = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.venv/bin/python");
    if !python.exists() {
        println!("numpy: {} not found, skipped", python.display());
        return;
    }
    let file = std::env::temp_dir().join(format!("quovla-stats-bench-{}.f32", std::process::id()));
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    drop(values);
    std::fs::write(&file, bytes).expect("write bench data");
    // numpy on the same data: exact quantiles of the float64 values (what this crate
    // matches bit for bit) plus mean/std/min/max, and the float32 variant for reference.
    let script = format!(
        r#"
import time, numpy as np
x = np.fromfile({file:?}, dtype="<f4").reshape(-1, {DIMS})
q = [0.01, 0.10, 0.50, 0.90, 0.99]
t = time.perf_counter()
x64 = x.astype(np.float64)
r = np.quantile(x64, q, axis=0); m = x64.mean(0); s = x64.std(0); lo = x64.min(0); hi = x64.max(0)
t64 = time.perf_counter() - t
del x64
t = time.perf_counter()
r32 = np.quantile(x, q, axis=0); m = x.mean(0); s = x.std(0); lo = x.min(0); hi = x.max(0)
t32 = time.perf_counter() - t
print(f"{{t64}} {{t32}} {{r[0][0]!r}} {{r[2][0]!r}} {{r[4][0]!r}}")
"#,
        file = file.display().to_string()
    );
    let out = Command::new(&python)
        .arg("-c")
        .arg(&script)
        .output()
        .expect("run numpy");
    let _ = std::fs::remove_file(&file);
    if !out.status.success() {
        println!("numpy failed: {}", String::from_utf8_lossy(&out.stderr));
        return;
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let fields: Vec<&str> = text.split_whitespace().collect();
    let (Some(t64), Some(t32)) = (
        fields.first().and_then(|v| v.parse::<f64>().ok()),
        fields.get(1).and_then(|v| v.parse::<f64>().ok()),
    ) else {
        println!("numpy output not understood: {text}");
        return;
    };
    println!(
        "numpy float64 (quantile+mean+std+min+max): {t64:.3} s  -> quovla-stats is {:.2}x faster",
        t64 / ours
    );
    println!(
        "numpy float32 (quantile+mean+std+min+max): {t32:.3} s  -> quovla-stats is {:.2}x faster",
        t32 / ours
    );
    println!(
        "numpy dim 0: q01 {} q50 {} q99 {}",
        fields[2], fields[3], fields[4]
    );
}
