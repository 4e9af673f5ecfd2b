//! fixtures/convert.toml on every bundled fixture log, in all three formats.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use quovla_episodes::{extract_episodes, ConvertConfig, Episode, ExtractOptions, SyncReport};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures")
}

fn config() -> ConvertConfig {
    ConvertConfig::load(&fixtures().join("convert.toml")).unwrap()
}

/// fixtures/README.md, "The scene and the tasks".
fn task_of(global_episode: usize) -> &'static str {
    const RED: &str = "move to the red block";
    const BLUE: &str = "move to the blue block";
    const GREEN: &str = "move to the green block";
    const OPEN: &str = "open the gripper";
    const CLOSE: &str = "close the gripper";
    [
        RED, BLUE, GREEN, OPEN, CLOSE, RED, BLUE, GREEN, OPEN, CLOSE, RED, BLUE, // mcap
        GREEN, OPEN, CLOSE, // ros2
        RED, BLUE, GREEN, OPEN, CLOSE, // ros1
    ][global_episode]
}

fn all_logs() -> Vec<(usize, PathBuf)> {
    let f = fixtures();
    let mut logs = Vec::new();
    for i in 0..12 {
        logs.push((i, f.join(format!("mcap/episode_{i:03}.mcap"))));
    }
    for i in 0..3 {
        logs.push((12 + i, f.join(format!("ros2/episode_{i:03}"))));
    }
    for i in 0..5 {
        logs.push((15 + i, f.join(format!("ros1/episode_{i:03}.bag"))));
    }
    logs
}

fn extract(path: &Path, config: &ConvertConfig) -> (Episode, SyncReport) {
    let mut v = extract_episodes(path, config, &ExtractOptions::default())
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(v.len(), 1, "{}: one episode per log", path.display());
    v.remove(0)
}

#[test]
fn every_fixture_converts() {
    let config = config();
    for (g, path) in all_logs() {
        let (e, r) = extract(&path, &config);
        let name = path.display().to_string();
        assert_eq!(e.task, task_of(g), "{name}");
        assert_eq!(r.task_source, Some("topic"));
        // 4 s logs at 10 fps: 39 or 40 frames, none dropped.
        assert!((39..=40).contains(&e.len()), "{name}: {} frames", e.len());
        assert_eq!(r.frames_dropped, 0, "{name}: {:?}", r.dropped);
        assert_eq!(e.state.len(), e.len() * 7);
        assert_eq!(e.action.len(), e.len() * 7);
        // Grid: consecutive frames exactly 100 ms apart, timestamps k / 10.
        for k in 1..e.len() {
            assert_eq!(e.frame_times_ns[k] - e.frame_times_ns[k - 1], 100_000_000);
            assert_eq!(e.timestamps[k], k as f32 / 10.0);
        }
        assert_eq!(e.timestamps[0], 0.0);
        // The episode starts when every stream has a message: within the first 150 ms.
        assert!(e.frame_times_ns[0] - r.start_ns < 150_000_000, "{name}");
        assert_eq!(e.images.len(), 2);
        for (cam, magic) in [(0, &b"\x89PNG"[..]), (1, &b"\xff\xd8"[..])] {
            assert_eq!(e.images[cam].len(), e.len());
            for img in &e.images[cam] {
                assert!(img.starts_with(magic), "{name} camera {cam}");
            }
            let first = image::load_from_memory(&e.images[cam][0]).unwrap();
            assert_eq!((first.width(), first.height()), (64, 64));
        }
        for (k, s) in e.state.chunks(7).enumerate() {
            // Positions in rad; the gripper opening in m (0 … 0.04).
            assert!(
                (-0.001..=0.041).contains(&s[6]),
                "{name} frame {k}: gripper {}",
                s[6]
            );
            assert!(s.iter().all(|x| x.is_finite()));
        }
        for a in e.action.chunks(7) {
            assert!(
                (0.0..=1.0).contains(&a[6]),
                "{name}: commanded gripper {}",
                a[6]
            );
        }
        // Every stream's age stays within max_age; the 10 Hz camera up to one period.
        for s in &r.streams {
            let age = s.max_age_used_ns.unwrap();
            assert!(age <= 250_000_000, "{name} {}: {age}", s.name);
        }
        let json = serde_json::to_value(&r).unwrap();
        assert_eq!(json["kept"], true);
    }
}

#[test]
fn main_camera_is_letterboxed() {
    // 80×60 into 64×64: scaled to 64×48, eight black rows above and below.
    let (e, _) = extract(&fixtures().join("mcap/episode_000.mcap"), &config());
    let img = image::load_from_memory(&e.images[0][0])
        .unwrap()
        .into_rgb8();
    let row_black = |y: u32| (0..64).all(|x| img.get_pixel(x, y).0 == [0, 0, 0]);
    assert!((0..8).all(row_black) && (56..64).all(row_black));
    assert!(!row_black(8) && !row_black(55));
}

#[test]
fn joints_by_name_across_the_reordered_segment() {
    // mcap/episode_001.mcap publishes the joints in another order between 1.0 and 2.5 s after
    // the start. Picked by name, every dimension stays continuous.
    let (e, r) = extract(&fixtures().join("mcap/episode_001.mcap"), &config());
    let start = r.start_ns;
    let in_segment = e
        .frame_times_ns
        .iter()
        .filter(|&&t| (1_050_000_000..2_450_000_000).contains(&(t - start)))
        .count();
    assert!(
        in_segment >= 13,
        "{in_segment} frames in the reordered segment"
    );
    let rows: Vec<&[f32]> = e.state.chunks(7).collect();
    for d in 0..7 {
        let max_step = rows
            .windows(2)
            .map(|w| (w[1][d] - w[0][d]).abs())
            .fold(0.0f32, f32::max);
        // The arm moves at most ~2 rad in ~2 s: < 0.35 rad per 100 ms frame. A swap with
        // another joint (or the 0.04 m gripper) would jump by far more.
        assert!(max_step < 0.35, "dimension {d} jumps by {max_step}");
    }
    // The state follows the command (80 ms lag): a swap would break this too.
    for (s, a) in e.state.chunks(7).zip(e.action.chunks(7)) {
        for d in 0..6 {
            assert!((s[d] - a[d]).abs() < 0.4, "{s:?} vs {a:?}");
        }
    }
    // Index-based reading really would be wrong there: the raw message in the segment has the
    // gripper first.
    let log = quovla_logs::open(&fixtures().join("mcap/episode_001.mcap")).unwrap();
    let topics = std::collections::HashSet::from(["/joint_states".to_string()]);
    let mut decoder = quovla_logs::Decoder::new();
    let mut reordered = 0;
    for m in log.messages_on(Some(&topics)).unwrap() {
        let m = m.unwrap();
        let v = decoder.decode(&m).unwrap();
        if v.path("name[0]")
            .and_then(|n| n.as_str().map(str::to_owned))
            .as_deref()
            == Some("gripper")
        {
            reordered += 1;
        }
    }
    assert_eq!(reordered, 75);
}

#[test]
fn header_time_on_fixtures() {
    // The same config with header stamps: still one episode per log, no drops, and frames start
    // a few ms earlier (stamps precede receive times by the latency).
    let text = std::fs::read_to_string(fixtures().join("convert.toml"))
        .unwrap()
        .replace("time = \"log\"", "time = \"header\"");
    let header = ConvertConfig::from_toml_str(&text, "convert.toml").unwrap();
    for (_, path) in all_logs().into_iter().step_by(4) {
        let (e, r) = extract(&path, &header);
        let (e_log, _) = extract(&path, &config());
        assert!(r.streams.iter().all(|s| s.time == "header"));
        assert_eq!(r.frames_dropped, 0, "{}: {:?}", path.display(), r.dropped);
        assert!(
            e.frame_times_ns[0] < e_log.frame_times_ns[0],
            "{}",
            path.display()
        );
        assert!(r.streams.iter().all(|s| s.late_messages == 0));
    }
}

#[test]
fn delta_actions_on_fixtures() {
    let text = std::fs::read_to_string(fixtures().join("convert.toml")).unwrap();
    let cut = text.find("[[action.parts]]").unwrap();
    let derived = format!("{}[action]\nderive = \"delta\"\n", &text[..cut]);
    let c = ConvertConfig::from_toml_str(&derived, "convert.toml").unwrap();
    let (e, r) = extract(&fixtures().join("ros1/episode_001.bag"), &c);
    let (full, _) = extract(&fixtures().join("ros1/episode_001.bag"), &config());
    assert_eq!(r.dropped.get("last_frame"), Some(&1));
    assert_eq!(e.len(), full.len() - 1);
    assert_eq!(e.action_names[0], "joint_1.delta");
    for k in 0..e.len() {
        let s0 = full.state_row(k).unwrap();
        let s1 = full.state_row(k + 1).unwrap();
        let a = e.action_row(k).unwrap();
        for d in 0..7 {
            assert_eq!(a[d], s1[d] - s0[d]);
        }
    }
}
