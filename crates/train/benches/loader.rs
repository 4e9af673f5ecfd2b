//! Loader throughput (samples/s), plain std timing:
//!
//! ```text
//! QUOVLA_BENCH_CHUNKS=DIR cargo bench -p quovla-train --bench loader
//! ```
//!
//! Without `QUOVLA_BENCH_CHUNKS` it reads the fixtures' chunk dataset `out/fixtures-chunks`
//! (built by `make chunk`, i.e. `quovla chunk out/fixtures-dataset --output out/fixtures-chunks`).
//! `QUOVLA_BENCH_BATCH` (default 32), `QUOVLA_BENCH_BATCHES` (default 50) and
//! `QUOVLA_BENCH_SIZE` (image side, default 224) change the run.

use std::path::PathBuf;
use std::time::Instant;

use candle_core::Device;
use quovla_dataset::ChunkDataset;
use quovla_train::config::AugmentConfig;
use quovla_train::{LoaderOptions, LoaderState, TrainLoader, ValidationLoader};

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn main() {
    let root = std::env::var_os("QUOVLA_BENCH_CHUNKS")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../out/fixtures-chunks")
        });
    let ds = match ChunkDataset::open(&root) {
        Ok(ds) => ds,
        Err(e) => {
            eprintln!("no chunk dataset ({e}); run `make chunk` or set QUOVLA_BENCH_CHUNKS");
            return;
        }
    };
    let batch = env_usize("QUOVLA_BENCH_BATCH", 32);
    let batches = env_usize("QUOVLA_BENCH_BATCHES", 50);
    let side = env_usize("QUOVLA_BENCH_SIZE", 224) as u32;
    let mut options = LoaderOptions {
        batch_size: batch,
        seed: 0,
        cameras: ds.info().cameras.clone(),
        image_size: side,
        augment: Some(AugmentConfig::default()),
        shuffle_buffer: 4096,
        prefetch: 2,
    };
    println!(
        "{}: {} cameras, batch {batch}, {side}×{side}, {} rayon threads",
        root.display(),
        options.cameras.len(),
        rayon::current_num_threads()
    );
    for augment in [true, false] {
        options.augment = augment.then(AugmentConfig::default);
        let mut loader =
            match TrainLoader::new(&ds, options.clone(), LoaderState::default(), &Device::Cpu) {
                Ok(l) => l,
                Err(e) => {
                    eprintln!("{e}");
                    return;
                }
            };
        // The first batch pays for opening files and filling the first window.
        let t0 = Instant::now();
        if let Err(e) = loader.next_batch() {
            eprintln!("{e}");
            return;
        }
        let first = t0.elapsed();
        let t = Instant::now();
        for _ in 0..batches {
            if let Err(e) = loader.next_batch() {
                eprintln!("{e}");
                return;
            }
        }
        let s = t.elapsed().as_secs_f64();
        println!(
            "train (augment {augment}): first batch {:.3} s, then {:.1} samples/s ({batches} batches in {s:.2} s)",
            first.as_secs_f64(),
            (batches * batch) as f64 / s
        );
    }
    let t = Instant::now();
    let mut n = 0;
    match ValidationLoader::new(&ds, &options, None, &Device::Cpu) {
        Ok(v) => {
            for b in v {
                match b {
                    Ok(b) => n += b.len(),
                    Err(e) => {
                        eprintln!("{e}");
                        return;
                    }
                }
            }
        }
        Err(e) => eprintln!("{e}"),
    }
    let s = t.elapsed().as_secs_f64();
    println!(
        "validation: {n} samples in {s:.2} s, {:.1} samples/s",
        n as f64 / s.max(1e-9)
    );
}
