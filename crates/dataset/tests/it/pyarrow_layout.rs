//! Reads our datasets with pyarrow exactly as LeRobot's loader does
//! (`tests/check_lerobot_layout.py`). Needs `<repo>/.venv` with pyarrow
//! (`tests/requirements.txt`); without it the test fails under `CI`, else it skips with a note.

use std::path::PathBuf;
use std::process::Command;

use crate::common::*;
use quovla_dataset::*;

/// The venv's python with pyarrow; `None` with a note where it is missing, a failure under
/// CI (quovla_testkit::prerequisite).
fn python() -> Option<PathBuf> {
    quovla_testkit::venv_python(&["pyarrow"])
}

#[test]
fn pyarrow_reads_the_layout_as_lerobot_does() {
    let Some(py) = python() else { return };
    let tmp = TempDir::new("pyarrow");
    let small = tmp.path().join("small");
    write_small(&small, WriteOptions::default());
    let rolled = tmp.path().join("rolled");
    write_small(
        &rolled,
        WriteOptions {
            data_files_size_in_mb: 0.0001,
            chunks_size: 2,
            ..Default::default()
        },
    );
    // A JPEG-free, camera-free dataset with an extra vector and a 1-d state (a scalar column).
    let plain = tmp.path().join("plain");
    let spec = DatasetSpec {
        fps: 5,
        robot_type: None,
        state: Some(VectorFeature::state(["gripper"])),
        action: Some(VectorFeature::action(["a", "b"])),
        extra: vec![VectorFeature::new(
            "observation.environment_state",
            ["x", "y", "z"],
        )],
        cameras: vec![],
    };
    let mut w = DatasetWriter::create(&plain, spec, WriteOptions::default()).expect("create");
    for e in 0..2 {
        w.write_episode(&Episode {
            task: format!("task {e}"),
            timestamps: vec![0.0, 0.2, 0.4],
            state: vec![1.0, 2.0, 3.0],
            action: vec![0.0; 6],
            extra: vec![vec![0.5; 9]],
            ..Default::default()
        })
        .expect("write");
    }
    w.finish().expect("finish");
    // Optionally keep copies for a manual check with real LeRobot.
    if let Some(keep) = std::env::var_os("QUOVLA_KEEP_DATASET") {
        let keep = PathBuf::from(keep);
        let _ = std::fs::remove_dir_all(&keep);
        std::fs::create_dir_all(&keep).expect("mkdir keep");
        for (name, from) in [("small", &small), ("rolled", &rolled), ("plain", &plain)] {
            for f in list_files(from) {
                let dst = keep.join(name).join(&f);
                std::fs::create_dir_all(dst.parent().expect("parent")).expect("mkdir");
                std::fs::copy(from.join(&f), dst).expect("copy");
            }
        }
    }
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/check_lerobot_layout.py");
    let out = Command::new(py)
        .arg(script)
        .args([&small, &rolled, &plain])
        .output()
        .expect("run python");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "layout check failed:\n{stdout}\n{stderr}"
    );
    assert!(stdout.contains("ok: 3 dataset(s)"), "{stdout}");
}
