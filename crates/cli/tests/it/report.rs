//! `quovla report` on the fixtures: the page model of their frame and chunk datasets (what the
//! fixtures hold, nothing flagged that is not so), the written page and PNGs, and damaged or
//! unknown inputs failing with the file named.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use quovla_testkit::TempDir;

use crate::common::{fixtures_chunked, quovla};

fn s(p: &Path) -> String {
    p.display().to_string()
}

fn ok(args: &[&str]) -> String {
    let out = quovla(args);
    assert!(
        out.status.success(),
        "quovla {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// The fixtures converted (as `make convert` does) and chunked (as `make chunk` does).
fn fixtures(root: &Path) -> (PathBuf, PathBuf) {
    fixtures_chunked(root, "fixtures-dataset", "fixtures-chunks")
}

#[test]
fn the_fixtures_reports_hold_what_the_fixtures_hold() {
    let tmp = TempDir::new("report-fixtures");
    let (frames, chunks) = fixtures(tmp.path());

    let r = quovla_report::build(&frames).unwrap();
    assert_eq!(r.subject, quovla_report::Subject::FrameDataset);
    // The fixtures convert cleanly: nothing flagged.
    assert!(r.flags.is_empty(), "{:?}", r.flags);
    let ids: Vec<_> = r.sections.iter().map(|s| s.id.as_str()).collect();
    assert_eq!(
        ids,
        [
            "overview",
            "episodes",
            "observation-state",
            "action",
            "sync",
            "frames"
        ]
    );
    let state = r
        .section("observation-state")
        .unwrap()
        .tables()
        .next()
        .unwrap();
    assert_eq!(
        state.column("name").unwrap(),
        ["joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6", "gripper"]
    );
    // 20 episodes in the sync report and the lengths chart; the streams of convert.toml.
    let sync = r.section("sync").unwrap();
    let tables: Vec<_> = sync.tables().collect();
    assert_eq!(tables[0].rows.len(), 20);
    assert_eq!(
        tables[1].column("stream").unwrap(),
        [
            "camera main",
            "camera wrist",
            "state.parts[0]",
            "action.parts[0]"
        ]
    );
    // One 3 × 3 grid per camera (64 × 64 frames, unscaled).
    let grids: Vec<_> = r.section("frames").unwrap().figures().collect();
    assert_eq!(grids.len(), 2);
    assert_eq!((grids[0].width, grids[0].height), (3 * 136 + 6, 3 * 90 + 6));

    let c = quovla_report::build(&chunks).unwrap();
    assert_eq!(c.subject, quovla_report::Subject::ChunkDataset);
    // Episodes of ~40 frames under a 50-step horizon: most action steps are padding, said.
    assert!(
        c.flags
            .iter()
            .any(|f| f.starts_with("train: ") && f.contains("are padding")),
        "{:?}",
        c.flags
    );
    let ids: Vec<_> = c.sections.iter().map(|s| s.id.as_str()).collect();
    assert_eq!(
        ids,
        [
            "overview",
            "split",
            "padding",
            "norm-stats",
            "state",
            "actions",
            "frames"
        ]
    );
    assert_eq!(c.section("frames").unwrap().figures().count(), 2);
    let split = c.section("split").unwrap().tables().next().unwrap();
    assert_eq!(split.column("episodes").unwrap(), ["18", "2"]);

    // The command writes the page and its PNGs where asked, and says so.
    let html = tmp.join("page.html");
    let out = ok(&["report", &s(&frames), "--output", &s(&html)]);
    assert!(out.contains("report on the frame dataset"), "{out}");
    let page = std::fs::read_to_string(&html).unwrap();
    let pngs = std::fs::read_dir(tmp.join("page_files")).unwrap().count();
    assert_eq!(page.matches("data:image/png;base64,").count(), pngs);
}

#[test]
fn damaged_and_unknown_inputs_fail_naming_the_file() {
    let tmp = TempDir::new("report-damaged-cli");
    let (frames, _) = fixtures(tmp.path());
    let stats = frames.join("meta/stats.json");
    let bytes = std::fs::read(&stats).unwrap();
    std::fs::write(&stats, &bytes[..bytes.len() / 2]).unwrap();
    let out = quovla(&["report", &s(&frames), "--output", &s(&tmp.join("x.html"))]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("meta/stats.json"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(!tmp.join("x.html").exists());

    let run = tmp.join("run");
    std::fs::create_dir_all(&run).unwrap();
    std::fs::write(run.join("metrics.jsonl"), "{\"step\":1,\"lo").unwrap();
    let out = quovla(&["report", &s(&run), "--output", &s(&tmp.join("y.html"))]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("metrics.jsonl: holds no step"), "{err}");

    let out = quovla(&["report", &s(&tmp.join("nothing"))]);
    assert_eq!(out.status.code(), Some(1));
}
