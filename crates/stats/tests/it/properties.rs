//! Property tests without Python: merge invariance over random batches and shards, exact
//! quantiles against a sort-based reference, the concentrated-data path, pass-2
//! consistency checks, normalization, and the JSON shapes.

use quovla_stats::{
    LeRobotFeatureStats, Normalizer, OpenpiNormStatsFile, Pass1, Pass2, Stats, StatsError,
    QUANTILES,
};

/// splitmix64: a small deterministic generator, so failures reproduce from the seed.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn shuffle<T>(&mut self, v: &mut [T]) {
        for i in (1..v.len()).rev() {
            v.swap(i, self.below(i as u64 + 1) as usize);
        }
    }
}

/// A value from one of several awkward distributions, chosen per dimension.
fn draw(rng: &mut Rng, kind: u64) -> f32 {
    match kind {
        0 => (rng.unit() * 2.0 - 1.0) as f32,
        1 => [-1.5f32, 0.0, 0.25, 3.0, 7.0][rng.below(5) as usize],
        2 => [-0.0f32, 0.0, 1.0][rng.below(3) as usize],
        3 => f32::from_bits(rng.next() as u32 & 0x807f_ffff), // subnormals, both signs
        4 => {
            // Any finite f32 at all.
            loop {
                let v = f32::from_bits(rng.next() as u32);
                if v.is_finite() {
                    return v;
                }
            }
        }
        5 => 42.0,
        _ => (1.0 / (rng.unit() - 0.5)) as f32, // heavy tails
    }
}

fn random_data(rng: &mut Rng, rows: usize, dims: usize) -> Vec<f32> {
    let kinds: Vec<u64> = (0..dims).map(|_| rng.below(7)).collect();
    (0..rows * dims)
        .map(|i| draw(rng, kinds[i % dims]))
        .collect()
}

/// Cuts `0..rows` into random, possibly empty batches.
fn random_cuts(rng: &mut Rng, rows: usize) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut at = 0;
    while at < rows {
        let len = (rng.below(rows as u64 / 3 + 2) as usize).min(rows - at);
        out.push((at, at + len));
        at += len;
    }
    out
}

fn bits(s: &Stats) -> Vec<u64> {
    [
        &s.min, &s.max, &s.mean, &s.std, &s.q01, &s.q10, &s.q50, &s.q90, &s.q99,
    ]
    .iter()
    .flat_map(|v| v.iter().map(|x| x.to_bits()))
    .chain([s.count])
    .collect()
}

/// numpy's linear quantile over a fully sorted copy (total order: −0.0 before +0.0).
fn reference_quantiles(col: &[f32]) -> Vec<f64> {
    let mut v: Vec<f64> = col.iter().map(|&x| f64::from(x)).collect();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    QUANTILES
        .iter()
        .map(|&q| {
            let last = (n - 1) as f64;
            let h = last * q;
            let (a, b, t) = if h >= last {
                (v[n - 1], v[n - 1], h + 1.0)
            } else {
                let fl = h.floor();
                (v[fl as usize], v[fl as usize + 1], h - fl)
            };
            let diff = b - a;
            if t >= 0.5 {
                b - diff * (1.0 - t)
            } else {
                a + diff * t
            }
        })
        .collect()
}

fn column(data: &[f32], dims: usize, d: usize) -> Vec<f32> {
    data.iter().skip(d).step_by(dims).copied().collect()
}

/// Shards, each with random batches, pass 1 merged in random order, pass 2 per shard from
/// the merged pass 1 with the batches shuffled, merged in another random order.
fn sharded(rng: &mut Rng, data: &[f32], dims: usize) -> Stats {
    let rows = data.len() / dims;
    let shards = random_cuts(rng, rows);
    let batches: Vec<Vec<(usize, usize)>> = shards
        .iter()
        .map(|&(a, b)| {
            random_cuts(rng, b - a)
                .into_iter()
                .map(|(x, y)| (a + x, a + y))
                .collect()
        })
        .collect();
    let slice = |(a, b): (usize, usize)| &data[a * dims..b * dims];
    let mut p1s: Vec<Pass1> = batches
        .iter()
        .map(|bs| {
            let mut p = Pass1::new(dims).expect("pass 1");
            for &b in bs {
                p.update(slice(b)).expect("update");
            }
            p
        })
        .collect();
    rng.shuffle(&mut p1s);
    let mut total = Pass1::new(dims).expect("pass 1");
    for p in &p1s {
        total.merge(p).expect("merge");
    }
    let mut p2s: Vec<Pass2> = batches
        .iter()
        .map(|bs| {
            let mut p = Pass2::new(&total).expect("pass 2");
            let mut bs = bs.clone();
            rng.shuffle(&mut bs);
            for b in bs {
                p.update(slice(b)).expect("update");
            }
            p
        })
        .collect();
    rng.shuffle(&mut p2s);
    let mut all = p2s.pop().expect("at least one shard");
    for p in &p2s {
        all.merge(p).expect("merge");
    }
    all.finish().expect("finish")
}

#[test]
fn merge_invariance_and_exact_quantiles() {
    let mut rng = Rng(7);
    for round in 0..60 {
        let dims = 1 + rng.below(6) as usize;
        let rows = 1 + rng.below(if round % 10 == 0 { 40_000 } else { 600 }) as usize;
        let data = random_data(&mut rng, rows, dims);
        let whole = Stats::exact_from_slice(&data, dims).expect("stats");
        for _ in 0..2 {
            let s = sharded(&mut rng, &data, dims);
            assert_eq!(
                bits(&s),
                bits(&whole),
                "round {round}: sharded result differs"
            );
        }
        for d in 0..dims {
            let col = column(&data, dims, d);
            let want = reference_quantiles(&col);
            for (i, q) in whole.quantiles().iter().enumerate() {
                assert_eq!(
                    q[d].to_bits(),
                    want[i].to_bits(),
                    "round {round} dim {d} quantile {}: {} vs {}",
                    QUANTILES[i],
                    q[d],
                    want[i]
                );
            }
            let lo = col
                .iter()
                .copied()
                .min_by(|a, b| a.total_cmp(b))
                .expect("rows > 0");
            let hi = col
                .iter()
                .copied()
                .max_by(|a, b| a.total_cmp(b))
                .expect("rows > 0");
            assert_eq!(whole.min[d].to_bits(), f64::from(lo).to_bits());
            assert_eq!(whole.max[d].to_bits(), f64::from(hi).to_bits());
        }
    }
}

#[test]
fn mean_std_match_exact_arithmetic_on_integers() {
    // Small integers: Σx and Σx² are exact in f64, so the correctly rounded results are
    // the f64 operations on them.
    let mut rng = Rng(11);
    for _ in 0..50 {
        let rows = 1 + rng.below(3000) as usize;
        let col: Vec<f32> = (0..rows).map(|_| rng.below(2001) as f32 - 1000.0).collect();
        let s = Stats::exact_from_slice(&col, 1).expect("stats");
        let n = rows as f64;
        let sum: f64 = col.iter().map(|&v| f64::from(v)).sum();
        assert_eq!(s.mean[0], sum / n);
        // n·Σx² − (Σx)² is an exact integer below 2^53 here.
        let sq: f64 = col.iter().map(|&v| f64::from(v) * f64::from(v)).sum();
        let num = n * sq - sum * sum;
        assert!(num < 2f64.powi(53));
        let want = num.sqrt() / n; // not always correctly rounded: allow 1 ulp
        let ulp = f64::from_bits(want.to_bits() + 1) - want;
        assert!((s.std[0] - want).abs() <= ulp, "{} vs {}", s.std[0], want);
    }
}

#[test]
fn concentrated_bucket_switches_to_counts_and_stays_exact() {
    // 700,000 values within 2^16 ulps of 1.0 all fall into one first-level bucket, more
    // than the 2^18 values a target keeps as a list; a few outliers around them.
    let mut rng = Rng(3);
    let mut data: Vec<f32> = (0..700_000)
        .map(|_| f32::from_bits(1.0f32.to_bits() + rng.below(60_000) as u32))
        .collect();
    data.extend([-5.0f32, 100.0, 0.5, 2.0]);
    rng.shuffle(&mut data);
    let whole = Stats::exact_from_slice(&data, 1).expect("stats");
    let want = reference_quantiles(&data);
    for (i, q) in whole.quantiles().iter().enumerate() {
        assert_eq!(q[0].to_bits(), want[i].to_bits(), "quantile {i}");
    }
    // Shards whose value lists merge past the limit.
    let s = sharded(&mut rng, &data, 1);
    assert_eq!(bits(&s), bits(&whole));
}

#[test]
fn pass2_detects_other_data() {
    let a: Vec<f32> = (0..1000).map(|i| i as f32).collect();
    let mut p1 = Pass1::new(1).expect("pass 1");
    p1.update(&a).expect("update");
    let mut p2 = Pass2::new(&p1).expect("pass 2");
    p2.update(&a[..999]).expect("update");
    assert!(matches!(
        p2.clone().finish(),
        Err(StatsError::Pass2CountMismatch {
            pass1: 1000,
            pass2: 999
        })
    ));
    // Same count, but one value moved into a target bucket.
    let mut b = a.clone();
    b[0] = 500.0;
    let mut p2 = Pass2::new(&p1).expect("pass 2");
    p2.update(&b).expect("update");
    assert!(matches!(
        p2.finish(),
        Err(StatsError::Pass2Mismatch { dim: 0, .. })
    ));
    // Pass-2 states from different pass 1 results do not merge.
    let mut other = Pass1::new(1).expect("pass 1");
    other.update(&b).expect("update");
    let mut x = Pass2::new(&p1).expect("pass 2");
    let y = Pass2::new(&other).expect("pass 2");
    assert_eq!(x.merge(&y), Err(StatsError::IncompatiblePass2));
    let wide = Pass1::new(2).expect("pass 1");
    assert!(matches!(
        p1.merge(&wide),
        Err(StatsError::DimMismatch {
            expected: 1,
            got: 2
        })
    ));
}

#[test]
fn refused_batch_leaves_state_unchanged() {
    let mut p = Pass1::new(2).expect("pass 1");
    p.update(&[1.0, 2.0]).expect("update");
    let err = p.update(&[3.0, 4.0, 5.0, f32::INFINITY]).expect_err("inf");
    assert!(matches!(err, StatsError::NonFinite { dim: 1, row: 1, .. }));
    let cols: [&[f32]; 2] = [&[1.0, f32::NAN], &[f32::NAN, 0.0]];
    let err = p.update_columns(&cols).expect_err("nan");
    assert!(
        matches!(err, StatsError::NonFinite { dim: 1, row: 0, .. }),
        "{err}"
    );
    assert_eq!(p.count(), 1);
    let mut p2 = Pass2::new(&p).expect("pass 2");
    p2.update(&[1.0, 2.0]).expect("update");
    let s = p2.finish().expect("finish");
    assert_eq!(s.mean, vec![1.0, 2.0]);
}

/// openpi's formula in f32, written out independently.
/// openpi's arithmetic: float32 data against float64 norm stats, so numpy computes in f64;
/// the result is rounded to f32 once.
fn openpi(x: f32, q01: f64, q99: f64) -> f32 {
    let num = f64::from(x) - q01;
    let den = q99 - q01 + 1e-6;
    let r = num / den;
    let r2 = r * 2.0;
    (r2 - 1.0) as f32
}

#[test]
fn a_large_offset_with_a_small_spread_keeps_its_precision() {
    // A state dim near 10⁴ spread over 0.044: in f32, x − q01 keeps only ≈ 1e-3 of x's
    // spread, and the normalized value was off by up to 1e-2.
    let (q01, q99) = (10_000.012_3f64, 10_000.056_3f64);
    let norm = Normalizer {
        q01: vec![q01],
        q99: vec![q99],
        clip: false,
    };
    let mut worst_f32 = 0f32;
    for i in 0..=200 {
        let x = (q01 + (q99 - q01) * (i as f64 / 200.0)) as f32;
        let mut out = [0f32; 1];
        norm.normalize_into(&[x], &mut out).expect("normalize");
        assert_eq!(out[0].to_bits(), openpi(x, q01, q99).to_bits(), "x = {x}");
        let in_f32 = (x - q01 as f32) / (q99 as f32 - q01 as f32 + 1e-6f32) * 2.0 - 1.0;
        worst_f32 = worst_f32.max((in_f32 - out[0]).abs());
        let back = norm.denormalize(&out).expect("denormalize");
        assert_eq!(back[0], x, "one f32 rounding each way keeps x");
    }
    assert!(worst_f32 > 1e-3, "f32 arithmetic would lose {worst_f32}");
}

#[test]
fn normalization_matches_formula_and_round_trips() {
    let mut rng = Rng(5);
    for _ in 0..200 {
        let dims = 1 + rng.below(32) as usize;
        let mut q01 = Vec::new();
        let mut q99 = Vec::new();
        for _ in 0..dims {
            let scale = 10f64.powi(rng.below(9) as i32 - 4);
            let a = (rng.unit() - 0.5) * scale;
            let w = rng.unit() * scale + 1e-5;
            q01.push(a);
            q99.push(a + w);
        }
        let norm = Normalizer {
            q01: q01.clone(),
            q99: q99.clone(),
            clip: false,
        };
        let x: Vec<f32> = (0..dims)
            .map(|d| {
                let w = q99[d] - q01[d];
                (q01[d] + (rng.unit() * 1.4 - 0.2) * w) as f32
            })
            .collect();
        let mut out = vec![f32::NAN; 32];
        norm.normalize_into(&x, &mut out).expect("normalize");
        for d in 0..dims {
            assert_eq!(out[d].to_bits(), openpi(x[d], q01[d], q99[d]).to_bits());
        }
        assert!(out[dims..].iter().all(|&v| v.to_bits() == 0));
        let back = norm.denormalize(&out).expect("denormalize");
        for d in 0..dims {
            // One f32 rounding each way, relative to the range.
            let w = (q99[d] - q01[d] + 1e-6) as f32;
            let scale = w.max(x[d].abs()).max(q01[d].abs() as f32);
            assert!(
                (back[d] - x[d]).abs() <= 8.0 * f32::EPSILON * scale,
                "dim {d}: {} -> {} -> {}",
                x[d],
                out[d],
                back[d]
            );
        }
    }
}

#[test]
fn degenerate_dims_normalize_to_zero() {
    let data: Vec<f32> = (0..500)
        .flat_map(|i| [i as f32, 0.25, 0.25 + (i % 2) as f32 * 1e-7])
        .collect();
    let s = Stats::exact_from_slice(&data, 3).expect("stats");
    assert_eq!(s.degenerate_dims(), vec![1, 2]);
    let norm = s.normalizer(false);
    let mut out = [1.0f32; 5];
    norm.normalize_into(&[10.0, 0.25, 0.3], &mut out)
        .expect("normalize");
    assert_eq!(out[1..], [0.0, 0.0, 0.0, 0.0]);
    let back = norm.denormalize(&out).expect("denormalize");
    assert_eq!(back[1], 0.25);
    assert_eq!(back[2], s.q01[2] as f32);
    assert!(matches!(
        norm.normalize_into(&[1.0, 2.0, 3.0], &mut [0.0; 2]),
        Err(StatsError::DimExceedsMax {
            dims: 3,
            max_dim: 2
        })
    ));
}

#[test]
fn json_shapes() {
    let data: Vec<f32> = (0..100)
        .flat_map(|i| [i as f32 * 0.1, -(i as f32)])
        .collect();
    let s = Stats::exact_from_slice(&data, 2).expect("stats");
    let lerobot = serde_json::to_value(s.to_lerobot()).expect("json");
    let keys: Vec<&String> = lerobot.as_object().expect("object").keys().collect();
    for k in [
        "min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99",
    ] {
        assert!(keys.iter().any(|x| *x == k), "missing {k}");
    }
    assert_eq!(lerobot["count"], serde_json::json!([100]));
    assert_eq!(lerobot["q50"].as_array().expect("list").len(), 2);
    // Written and read back, every f64 keeps its bits.
    let text = serde_json::to_string(&s.to_lerobot()).expect("json");
    let back: LeRobotFeatureStats = serde_json::from_str(&text).expect("parse");
    assert_eq!(back, s.to_lerobot());
    for (a, b) in back.mean.iter().zip(&s.mean) {
        assert_eq!(a.to_bits(), b.to_bits());
    }
    assert_eq!(
        back.normalizer(false).expect("normalizer"),
        s.normalizer(false)
    );

    let mut file = OpenpiNormStatsFile {
        norm_stats: Default::default(),
    };
    file.norm_stats.insert("state".into(), s.to_openpi());
    file.norm_stats.insert("actions".into(), s.to_openpi());
    let v = serde_json::to_value(&file).expect("json");
    let state = &v["norm_stats"]["state"];
    assert_eq!(
        state
            .as_object()
            .expect("object")
            .keys()
            .collect::<Vec<_>>(),
        ["mean", "q01", "q99", "std"]
    );
    let text = serde_json::to_string(&file).expect("json");
    assert!(text.starts_with(r#"{"norm_stats":{"actions":"#), "{text}");
    // openpi files without quantiles still parse, and say why they cannot normalize.
    let bare: OpenpiNormStatsFile =
        serde_json::from_str(r#"{"norm_stats":{"state":{"mean":[0.0],"std":[1.0]}}}"#)
            .expect("parse");
    assert_eq!(
        bare.norm_stats["state"].normalizer(false),
        Err(StatsError::MissingQuantiles)
    );
}

#[test]
fn threaded_slice_equals_sequential_and_reports_global_rows() {
    let mut rng = Rng(13);
    let rows = 150_000;
    let data = random_data(&mut rng, rows, 3);
    let whole = Stats::exact_from_slice(&data, 3).expect("stats");
    let mut p1 = Pass1::new(3).expect("pass 1");
    p1.update(&data).expect("update");
    let mut p2 = Pass2::new(&p1).expect("pass 2");
    p2.update(&data).expect("update");
    assert_eq!(bits(&p2.finish().expect("finish")), bits(&whole));
    let mut bad = data;
    bad[(rows - 10) * 3 + 2] = f32::NAN;
    let err = Stats::exact_from_slice(&bad, 3).expect_err("NaN");
    assert!(
        matches!(err, StatsError::NonFinite { dim: 2, row, .. } if row == (rows - 10) as u64),
        "{err}"
    );
}

#[test]
fn encoded_states_merge_across_processes() {
    let mut rng = Rng(17);
    for _ in 0..10 {
        let dims = 1 + rng.below(4) as usize;
        let rows = 1 + rng.below(3000) as usize;
        let data = random_data(&mut rng, rows, dims);
        let whole = Stats::exact_from_slice(&data, dims).expect("stats");
        let cut = rng.below(rows as u64 + 1) as usize * dims;
        let shards = [&data[..cut], &data[cut..]];
        // Each "process" encodes its pass 1; the merger decodes, merges, re-encodes.
        let mut total = Pass1::new(dims).expect("pass 1");
        for s in shards {
            let mut p = Pass1::new(dims).expect("pass 1");
            p.update(s).expect("update");
            let bytes = p.encode();
            let back = Pass1::decode(&bytes).expect("decode");
            assert_eq!(back.encode(), bytes, "pass 1 encoding is canonical");
            total.merge(&back).expect("merge");
        }
        let plan = Pass1::decode(&total.encode()).expect("decode");
        let mut merged: Option<Pass2> = None;
        for s in shards.iter().rev() {
            let mut p = Pass2::new(&plan).expect("pass 2");
            p.update(s).expect("update");
            let back = Pass2::decode(&p.encode()).expect("decode");
            assert_eq!(back.encode(), p.encode(), "pass 2 encoding is canonical");
            match &mut merged {
                None => merged = Some(back),
                Some(m) => m.merge(&back).expect("merge"),
            }
        }
        let stats = merged.expect("two shards").finish().expect("finish");
        assert_eq!(bits(&stats), bits(&whole));
    }
}

#[test]
fn corrupt_encodings_are_refused_without_panics() {
    let mut rng = Rng(19);
    let data = random_data(&mut rng, 700, 2);
    let mut p1 = Pass1::new(2).expect("pass 1");
    p1.update(&data).expect("update");
    let mut p2 = Pass2::new(&p1).expect("pass 2");
    p2.update(&data).expect("update");
    for bytes in [p1.encode(), p2.encode()] {
        for len in (0..bytes.len()).step_by(7) {
            assert!(Pass1::decode(&bytes[..len]).is_err() && Pass2::decode(&bytes[..len]).is_err());
        }
        for _ in 0..2000 {
            let mut b = bytes.clone();
            let i = rng.below(b.len() as u64) as usize;
            b[i] ^= 1 << rng.below(8);
            // Either refused or a state that behaves: finishing must not panic either.
            if let Ok(p) = Pass1::decode(&b) {
                if let Ok(p2) = Pass2::new(&p) {
                    let _ = p2.finish();
                }
            }
            if let Ok(p) = Pass2::decode(&b) {
                let _ = p.finish();
            }
        }
    }
    assert!(matches!(
        Pass2::decode(&p1.encode()),
        Err(StatsError::Decode { .. })
    ));
}
