//! `quovla stats`: recomputed stats equal the writer's exactly; openpi norm stats;
//! foreign datasets get exact stats; files are replaced atomically.

#![allow(clippy::unwrap_used)]

use std::path::PathBuf;

use crate::common::*;
use quovla_dataset::*;

#[test]
fn recomputed_stats_json_is_byte_identical_to_the_writers() {
    let tmp = TempDir::new("restats-ours");
    for (name, options) in [
        ("one", WriteOptions::default()),
        (
            "rolled",
            WriteOptions {
                data_files_size_in_mb: 0.0001,
                chunks_size: 2,
                ..Default::default()
            },
        ),
    ] {
        let root = tmp.path().join(name);
        write_small(&root, options);
        let written = std::fs::read(root.join("meta/stats.json")).unwrap();
        let s = restats(&root).unwrap();
        assert!(!s.stats_changed, "{name}");
        assert_eq!(
            std::fs::read(root.join("meta/stats.json")).unwrap(),
            written,
            "{name}"
        );
        assert_eq!(s.frames, 12);
        assert!(s.features.contains(&CAM.to_string()));
        // No temporary file is left in meta/.
        let meta = entries(&root.join("meta"));
        assert_eq!(
            meta,
            vec![
                "episodes",
                "info.json",
                "norm_stats.json",
                "stats.json",
                "tasks.parquet"
            ]
        );
    }
}

#[test]
fn norm_stats_hold_state_and_actions_mean_std_q01_q99() {
    let tmp = TempDir::new("restats-norm");
    let root = tmp.path().join("ds");
    write_small(&root, WriteOptions::default());
    restats(&root).unwrap();
    let stats: serde_json::Value =
        serde_json::from_slice(&std::fs::read(root.join("meta/stats.json")).unwrap()).unwrap();
    let norm: serde_json::Value =
        serde_json::from_slice(&std::fs::read(root.join(NORM_STATS_PATH)).unwrap()).unwrap();
    let ns = norm["norm_stats"].as_object().unwrap();
    assert_eq!(
        ns.keys().collect::<Vec<_>>(),
        vec!["actions", "state"],
        "openpi's keys"
    );
    for (ours, theirs) in [("state", STATE_KEY), ("actions", ACTION_KEY)] {
        let entry = ns[ours].as_object().unwrap();
        // (serde_json's map sorts keys; the file has openpi's mean, std, q01, q99 order.)
        assert_eq!(
            entry.keys().collect::<Vec<_>>(),
            vec!["mean", "q01", "q99", "std"]
        );
        for k in ["mean", "std", "q01", "q99"] {
            assert_eq!(entry[k], stats[theirs][k], "{ours}.{k}");
            assert_eq!(entry[k].as_array().unwrap().len(), 7);
        }
    }
}

#[test]
fn a_lerobot_dataset_gets_exact_stats() {
    let tmp = TempDir::new("restats-lerobot");
    let root = tmp.path().join("ds");
    let fixture =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot_v30_images");
    copy_dir(&fixture, &root);
    let s = restats(&root).unwrap();
    assert!(s.stats_changed);
    let stats: serde_json::Value =
        serde_json::from_slice(&std::fs::read(root.join("meta/stats.json")).unwrap()).unwrap();
    // Episode 0's state dim 0 is 0, 1, 2 and episode 1's 10..13: numpy's q01 of all seven
    // values is 0.06 (LeRobot's per-episode average said 5.71).
    let q01 = stats[STATE_KEY]["q01"][0].as_f64().unwrap();
    assert!((q01 - 0.06).abs() < 1e-12, "{q01}");
    assert_eq!(stats[STATE_KEY]["count"], serde_json::json!([7]));
    assert_eq!(stats["index"]["max"], serde_json::json!([6.0]));
    // Validating it now finds no stats differences at all.
    let report = validate(&root, &ValidateOptions::default());
    assert_eq!(
        report.of_check(Check::Stats).count(),
        0,
        "{:#?}",
        report.findings
    );
    assert!(report.is_ok(), "{:#?}", report.findings);
}

#[test]
fn a_dataset_with_nan_gets_no_stats() {
    let tmp = TempDir::new("restats-nan");
    let root = tmp.path().join("ds");
    write_small(&root, WriteOptions::default());
    let file = crate::support::data_files(&root)[0].clone();
    crate::support::rewrite_parquet(&file, |name, c, _| {
        if name == STATE_KEY {
            crate::support::map_floats(c, |i, x| if i == 9 { f32::NAN } else { x })
        } else {
            c.clone()
        }
    });
    let before = std::fs::read(root.join("meta/stats.json")).unwrap();
    let err = restats(&root).unwrap_err();
    // Flat value 9 of the first file: episode 0, frame 1, dimension 2.
    assert!(
        err.to_string()
            .contains("episode 0: observation.state frame 1 dimension 2 is NaN"),
        "{err}"
    );
    assert_eq!(std::fs::read(root.join("meta/stats.json")).unwrap(), before);
}
