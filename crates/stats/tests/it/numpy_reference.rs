//! quovla-stats against numpy: `tests/numpy_reference.py` generates data sets and numpy's
//! statistics (with the repository's venv), this test computes them in Rust and compares.
//!
//! Quantiles, min and max must be bit-identical to numpy's float64 results (the sign of a
//! zero excepted where the data holds both −0.0 and +0.0, see the crate doc). Mean and std
//! must be bit-identical to the exactly computed, correctly rounded values, and within
//! numpy's own rounding error of `np.mean`/`np.std`.

use std::path::{Path, PathBuf};
use std::process::Command;

use quovla_stats::{Pass1, Pass2, Stats, StatsError};
use serde_json::Value;

/// Runs the generator into a fresh temp dir; `None` (with a note) when the venv with numpy
/// is missing outside CI. In CI a missing venv is a failure: the comparison must run there
/// (quovla_testkit::prerequisite).
fn generate() -> Option<PathBuf> {
    let python = quovla_testkit::venv_python(&["numpy"])?;
    let dir = std::env::temp_dir().join(format!("quovla-stats-numpy-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/numpy_reference.py");
    let out = Command::new(&python)
        .arg(&script)
        .arg(&dir)
        .output()
        .expect("run the numpy reference script");
    assert!(
        out.status.success(),
        "numpy_reference.py failed: {}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    Some(dir)
}

fn read_f32(path: &Path) -> Vec<f32> {
    let bytes = std::fs::read(path).expect("read case data");
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

fn f(v: &Value) -> f64 {
    f64::from_bits(v.as_u64().expect("float bits"))
}

fn idx(v: &Value, key: &str) -> usize {
    v[key].as_u64().expect("integer") as usize
}

/// Streams the data through both passes in uneven batches (like episodes), pass 2 in a
/// different batch order, half of it through the per-dimension API.
fn streamed(data: &[f32], dims: usize) -> Stats {
    let rows = data.len() / dims;
    let mut cuts = vec![0];
    let mut r = 0;
    let mut step = 1;
    while r < rows {
        r = (r + step).min(rows);
        cuts.push(r);
        step = step * 7 % 1013 + 1;
    }
    let batches: Vec<&[f32]> = cuts
        .windows(2)
        .map(|w| &data[w[0] * dims..w[1] * dims])
        .collect();
    let mut p1 = Pass1::new(dims).expect("pass 1");
    for b in &batches {
        p1.update(b).expect("pass 1 update");
    }
    let mut p2 = Pass2::new(&p1).expect("pass 2");
    for (i, b) in batches.iter().enumerate().rev() {
        if i % 2 == 0 {
            p2.update(b).expect("pass 2 update");
        } else {
            let n = b.len() / dims;
            let cols: Vec<Vec<f32>> = (0..dims)
                .map(|d| (0..n).map(|r| b[r * dims + d]).collect())
                .collect();
            let refs: Vec<&[f32]> = cols.iter().map(|c| c.as_slice()).collect();
            p2.update_columns(&refs).expect("pass 2 columns");
        }
    }
    p2.finish().expect("finish")
}

fn same(got: f64, want: f64, zero_sign_free: bool) -> bool {
    got.to_bits() == want.to_bits() || (zero_sign_free && got == 0.0 && want == 0.0)
}

#[test]
fn matches_numpy() {
    let Some(dir) = generate() else {
        return;
    };
    let cases: Value =
        serde_json::from_slice(&std::fs::read(dir.join("cases.json")).expect("read cases.json"))
            .expect("parse cases.json");
    let mut checked = 0;
    let mut failures = Vec::new();
    for case in cases.as_array().expect("case list") {
        let name = case["name"].as_str().expect("name");
        let dims = idx(case, "dims");
        let data = read_f32(&dir.join(format!("{name}.f32")));
        assert_eq!(data.len(), idx(case, "rows") * dims, "{name}: size");
        if let Some(err) = case.get("error") {
            let got = Stats::exact_from_slice(&data, dims).expect_err("non-finite must be refused");
            let (row, dim) = (idx(err, "row") as u64, idx(err, "dim"));
            assert!(
                matches!(got, StatsError::NonFinite { row: r, dim: d, .. } if r == row && d == dim),
                "{name}: {got}"
            );
            let msg = got.to_string();
            assert!(
                msg.contains(&format!("dimension {dim}")) && msg.contains(&format!("row {row}")),
                "{msg}"
            );
            checked += 1;
            continue;
        }
        let whole = Stats::exact_from_slice(&data, dims).expect("stats");
        let stream = streamed(&data, dims);
        assert!(
            bit_equal(&whole, &stream),
            "{name}: streamed result differs from single pass"
        );
        assert_eq!(whole.count, idx(case, "rows") as u64, "{name}: count");
        for (d, e) in case["expect"].as_array().expect("dims").iter().enumerate() {
            let amb = e["signed_zero_ambiguous"].as_bool().expect("bool");
            let mut check = |what: &str, got: f64, want: f64, free: bool| {
                if !same(got, want, free) {
                    failures.push(format!("{name} dim {d} {what}: got {got:e} want {want:e}"));
                }
            };
            check("min", whole.min[d], f(&e["min"]), amb);
            check("max", whole.max[d], f(&e["max"]), amb);
            for (i, q) in whole.quantiles().iter().enumerate() {
                check(&format!("quantile {i}"), q[d], f(&e["quantiles"][i]), amb);
            }
            check("mean (exact)", whole.mean[d], f(&e["mean_exact"]), false);
            check("std (exact)", whole.std[d], f(&e["std_exact"]), false);
            // Against numpy's own float64 summation: within its rounding error.
            let tol_mean = 1e-12 * f(&e["abs_scale"]);
            let tol_std = 1e-12 * f(&e["rms_scale"]);
            let dm = (whole.mean[d] - f(&e["mean_numpy"])).abs();
            let ds = (whole.std[d] - f(&e["std_numpy"])).abs();
            if dm > tol_mean || ds > tol_std {
                failures.push(format!(
                    "{name} dim {d}: mean/std off numpy by {dm:e}/{ds:e} (tolerance {tol_mean:e}/{tol_std:e})"
                ));
            }
            checked += 1;
        }
        if name == "constant" {
            assert_eq!(whole.degenerate_dims(), vec![1], "{name}: degenerate dims");
        }
        if name == "n1" {
            assert_eq!(whole.degenerate_dims(), (0..dims).collect::<Vec<_>>());
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    assert!(
        failures.is_empty(),
        "{} mismatches:\n{}",
        failures.len(),
        failures.join("\n")
    );
    assert!(checked > 30, "only {checked} checks ran");
}

fn bit_equal(a: &Stats, b: &Stats) -> bool {
    let rows = |s: &Stats| -> Vec<u64> {
        [
            &s.min, &s.max, &s.mean, &s.std, &s.q01, &s.q10, &s.q50, &s.q90, &s.q99,
        ]
        .iter()
        .flat_map(|v| v.iter().map(|x| x.to_bits()))
        .collect()
    };
    a.count == b.count && rows(a) == rows(b)
}
