//! Bad inputs: each gives an error naming the file, topic and time, or a counted drop under
//! `skip`; and camera encodings end to end.

#![allow(clippy::unwrap_used)]

use crate::common::*;
use quovla_episodes::EpisodeError;

const BASE_CFG: &str = r#"
fps = 10
[task]
text = "do it"
[[state.parts]]
topic = "/s"
fields = ["data[0:1]"]
[action]
derive = "next"
"#;

/// `/s` at 50 Hz (value = index), with `f` editing message `i`'s data.
fn state_log(f: impl Fn(u64) -> Vec<f64>) -> LogBuilder {
    let mut b = LogBuilder::new();
    for i in 0..=50u64 {
        b.vec("/s", BASE + i * 20 * MS, BASE + i * 20 * MS, &f(i));
    }
    b
}

fn with(extra: &str) -> quovla_episodes::ConvertConfig {
    config(&format!("{BASE_CFG}{extra}"))
}

#[test]
fn missing_topic_names_file_and_topic() {
    let b = state_log(|i| vec![i as f64]);
    let c = with("[[cameras]]\nname = \"m\"\ntopic = \"/nope\"\n");
    let err = b.extract("dir/run_7.mcap", &c).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, EpisodeError::MissingTopic { .. }), "{msg}");
    assert!(
        msg.contains("dir/run_7.mcap") && msg.contains("/nope") && msg.contains("camera m"),
        "{msg}"
    );
    assert!(msg.contains("topics present: /s"), "{msg}");
    let c = with(
        "[[cameras]]\nname = \"m\"\ntopic = \"/nope\"\n[on_error]\nmissing_topic = \"skip\"\n",
    );
    let x = b.extract("dir/run_7.mcap", &c).unwrap();
    assert!(x.episodes.is_empty());
    assert!(x.skipped_log.unwrap().contains("/nope"));
}

#[test]
fn field_paths_are_checked_against_the_schema() {
    let b = state_log(|i| vec![i as f64]);
    let c = config(&BASE_CFG.replace("data[0:1]", "dta[0:1]"));
    let err = b.extract("f.mcap", &c).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, EpisodeError::FieldPath { .. }), "{msg}");
    assert!(
        msg.contains("`dta[0:1]`") && msg.contains("/s") && msg.contains("no field `dta`"),
        "{msg}"
    );
    let c = config(&BASE_CFG.replace("\"data[0:1]\"", "\"data\""));
    let msg = b.extract("f.mcap", &c).unwrap_err().to_string();
    assert!(
        msg.contains("is an array") && msg.contains("data[0:N]"),
        "{msg}"
    );
    // A camera on a topic of another type.
    let c = with("[[cameras]]\nname = \"m\"\ntopic = \"/s\"\n");
    let err = b.extract("f.mcap", &c).unwrap_err();
    assert!(matches!(err, EpisodeError::WrongType { .. }), "{err}");
    // Joints need a JointState-like message.
    let c = config(&BASE_CFG.replace("fields = [\"data[0:1]\"]", "joints = [\"a\"]"));
    let msg = b.extract("f.mcap", &c).unwrap_err().to_string();
    assert!(msg.contains("`name`"), "{msg}");
}

#[test]
fn non_finite_values() {
    // Message 25 (500 ms) is NaN; the frame at 500 ms uses it.
    let b = state_log(|i| vec![if i == 25 { f64::NAN } else { i as f64 }]);
    let err = b.extract("nan.mcap", &with("")).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, EpisodeError::NonFinite { .. }), "{msg}");
    for want in [
        "nan.mcap",
        "/s",
        "1700000000.500000000 s",
        "`data[0]`",
        "NaN",
    ] {
        assert!(msg.contains(want), "{want}: {msg}");
    }
    let x = b
        .extract("nan.mcap", &with("[on_error]\nnon_finite = \"skip\"\n"))
        .unwrap();
    let (e, r) = &x.episodes[0];
    assert_eq!(r.dropped.get("non_finite"), Some(&1));
    assert_eq!(
        r.dropped.get("no_next_state"),
        Some(&1),
        "the frame before has no next state"
    );
    assert_eq!(r.streams[0].bad_messages.get("non_finite"), Some(&1));
    assert!(e.state.iter().all(|x| x.is_finite()));
    assert!(!e.frame_times_ns.contains(&(BASE + 500 * MS)));
    // Finite in f64 but not in float32 is just as bad.
    let b = state_log(|i| vec![if i == 25 { 1e300 } else { i as f64 }]);
    assert!(matches!(
        b.extract("big.mcap", &with("")).unwrap_err(),
        EpisodeError::NonFinite { .. }
    ));
}

#[test]
fn length_changes() {
    let b = state_log(|i| if i == 25 { vec![] } else { vec![i as f64] });
    let err = b.extract("len.mcap", &with("")).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, EpisodeError::LengthChange { .. }), "{msg}");
    assert!(
        msg.contains("has 0 elements") && msg.contains("1700000000.500000000 s"),
        "{msg}"
    );
    let x = b
        .extract("len.mcap", &with("[on_error]\nlength_change = \"skip\"\n"))
        .unwrap();
    assert_eq!(x.episodes[0].1.dropped.get("length_change"), Some(&1));

    // A joint that disappears from a JointState.
    let mut b = LogBuilder::new();
    for i in 0..=50u64 {
        let names: &[&str] = if i == 10 {
            &["a", "c"]
        } else {
            &["a", "b", "c"]
        };
        b.joints(BASE + i * 20 * MS, 0, names, &vec![1.0; names.len()]);
    }
    let c = config(
        "[task]\ntext = \"x\"\n[[state.parts]]\ntopic = \"/joint_states\"\njoints = [\"c\", \"b\"]\n[action]\nderive = \"next\"\n",
    );
    let msg = b.extract("j.mcap", &c).unwrap_err().to_string();
    assert!(
        msg.contains("joint `b` is not in the message's names"),
        "{msg}"
    );
}

#[test]
fn empty_episode() {
    // Every message NaN and skipped: no complete frame.
    let b = state_log(|_| vec![f64::NAN]);
    let c = with("[on_error]\nnon_finite = \"skip\"\n");
    let err = b.extract("empty.mcap", &c).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, EpisodeError::EmptyEpisode { .. }), "{msg}");
    assert!(
        msg.contains("empty.mcap") && msg.contains("episode 0") && msg.contains("0 complete frame"),
        "{msg}"
    );
    let c = with("[on_error]\nnon_finite = \"skip\"\nempty_episode = \"skip\"\n");
    let x = b.extract("empty.mcap", &c).unwrap();
    assert!(x.episodes.is_empty());
    assert_eq!(x.skipped.len(), 1);
    assert!(!x.skipped[0].kept);
    assert!(x.skipped[0]
        .skipped
        .as_deref()
        .unwrap()
        .contains("complete frame"));
    // min_frames raises the bar.
    let b = state_log(|i| vec![i as f64]);
    let c = with("[episodes]\nmin_frames = 100\n");
    let msg = b.extract("short.mcap", &c).unwrap_err().to_string();
    assert!(msg.contains("fewer than the 100 required"), "{msg}");
}

/// Config with one camera on `/cam` plus the base state.
fn cam_cfg(camera: &str, extra: &str) -> quovla_episodes::ConvertConfig {
    with(&format!(
        "[[cameras]]\nname = \"cam\"\ntopic = \"/cam\"\n{camera}\n{extra}"
    ))
}

/// The state log plus a camera message at every 100 ms (aligned with the grid).
fn cam_log(msg: impl Fn(u64, u64) -> Vec<u8>, compressed: bool) -> LogBuilder {
    let mut b = state_log(|i| vec![i as f64]);
    for j in 0..10u64 {
        let t = BASE + j * 100 * MS;
        if compressed {
            b.compressed("/cam", t, msg(j, t));
        } else {
            b.image("/cam", t, msg(j, t));
        }
    }
    b
}

#[test]
fn corrupt_jpeg() {
    let good = jpeg(8, 8, [10, 200, 10]);
    let b = cam_log(
        |j, t| {
            let data = match j {
                3 => b"\xff\xd8\xff\xe0garbage".to_vec(),
                // Truncated: the decoder would fill the missing scan with grey.
                6 => good[..good.len() * 2 / 3].to_vec(),
                _ => good.clone(),
            };
            compressed_msg(t, "jpeg", &data)
        },
        true,
    );
    let err = b.extract("jpg.mcap", &cam_cfg("", "")).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, EpisodeError::CorruptImage { .. }), "{msg}");
    for want in ["jpg.mcap", "/cam", "1700000000.300000000 s", "jpeg"] {
        assert!(msg.contains(want), "{want}: {msg}");
    }
    let x = b
        .extract(
            "jpg.mcap",
            &cam_cfg("", "[on_error]\ncorrupt_image = \"skip\"\n"),
        )
        .unwrap();
    let (e, r) = &x.episodes[0];
    assert_eq!(r.dropped.get("corrupt_image"), Some(&2));
    assert!(!e.frame_times_ns.contains(&(BASE + 300 * MS)));
    assert!(!e.frame_times_ns.contains(&(BASE + 600 * MS)));
    assert_eq!(e.images[0].len(), e.len());
    assert!(decode(&e.images[0][0]).get_pixel(4, 4).0[1] > 150);
}

#[test]
fn image_with_wrong_data_length() {
    let b = cam_log(
        |j, t| {
            let n = if j == 2 { 4 * 2 * 3 - 1 } else { 4 * 2 * 3 };
            image_msg(t, 4, 2, "rgb8", 12, &vec![7u8; n])
        },
        false,
    );
    let msg = b
        .extract("raw.mcap", &cam_cfg("", ""))
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("data has 23 bytes, step × height is 24"),
        "{msg}"
    );
    assert!(msg.contains("1700000000.200000000 s"), "{msg}");
    // Depth is refused clearly.
    let b = cam_log(|_, t| image_msg(t, 2, 2, "16UC1", 4, &[0; 8]), false);
    let msg = b
        .extract("depth.mcap", &cam_cfg("", ""))
        .unwrap_err()
        .to_string();
    assert!(msg.contains("16UC1") && msg.contains("depth"), "{msg}");
}

#[test]
fn camera_size_change_without_resize() {
    let b = cam_log(
        |j, t| {
            if j == 5 {
                rgb_image(t, 2, 2, [0, 0, 0])
            } else {
                rgb_image(t, 4, 2, [0, 0, 0])
            }
        },
        false,
    );
    let msg = b
        .extract("size.mcap", &cam_cfg("", ""))
        .unwrap_err()
        .to_string();
    assert!(msg.contains("image size changed from 4×2 to 2×2"), "{msg}");
    // With resize every frame has one size.
    let x = b
        .extract(
            "size.mcap",
            &cam_cfg("resize = { width = 4, height = 4 }", ""),
        )
        .unwrap();
    assert!(x.episodes[0].0.images[0]
        .iter()
        .all(|i| decode(i).dimensions() == (4, 4)));
}

#[test]
fn camera_encodings_and_resize_with_pad() {
    // bgr8 8×4, blue-ish (B=10, G=20, R=200 in memory order B, G, R) on an 8×8 canvas: no
    // scaling (ratio 1), two black rows above and below.
    let bgr: Vec<u8> = (0..32).flat_map(|_| [10u8, 20, 200]).collect();
    let b = cam_log(|_, t| image_msg(t, 8, 4, "bgr8", 24, &bgr), false);
    let x = b
        .extract(
            "bgr.mcap",
            &cam_cfg("resize = { width = 8, height = 8 }", ""),
        )
        .unwrap();
    let img = decode(&x.episodes[0].0.images[0][0]);
    assert_eq!(img.dimensions(), (8, 8));
    for y in 0..8 {
        let want = if (2..6).contains(&y) {
            [200, 20, 10]
        } else {
            [0, 0, 0]
        };
        assert_eq!(img.get_pixel(3, y).0, want, "row {y}");
    }
    // mono16 little-endian 0x8000 → grey 128, kept at its size, written as JPEG.
    let mono: Vec<u8> = (0..16).flat_map(|_| [0x00u8, 0x80]).collect();
    let b = cam_log(|_, t| image_msg(t, 4, 4, "mono16", 8, &mono), false);
    let x = b
        .extract("m16.mcap", &cam_cfg("format = \"jpeg\"\nquality = 95", ""))
        .unwrap();
    let bytes = &x.episodes[0].0.images[0][0];
    assert_eq!(&bytes[..2], &[0xff, 0xd8], "a JPEG");
    let img = decode(bytes);
    assert_eq!(img.dimensions(), (4, 4));
    assert!(
        img.pixels()
            .all(|p| p.0.iter().all(|&v| (126..=130).contains(&v))),
        "{:?}",
        img.get_pixel(0, 0)
    );
    // A PNG in a CompressedImage, wide, onto a tall canvas: padding left/right... here top
    // and bottom: 16×4 → 8×8 scales to 8×2, three black rows above and below.
    let wide = image::RgbImage::from_pixel(16, 4, image::Rgb([255, 255, 255]));
    let png = quovla_episodes::image::encode(
        &wide,
        quovla_episodes::image::OutputFormat::Png(quovla_episodes::PngCompression::Fast),
    )
    .unwrap();
    let b = cam_log(|_, t| compressed_msg(t, "png", &png), true);
    let x = b
        .extract(
            "png.mcap",
            &cam_cfg("resize = { width = 8, height = 8 }", ""),
        )
        .unwrap();
    let img = decode(&x.episodes[0].0.images[0][0]);
    let row = |y: u32| img.get_pixel(4, y).0;
    assert_eq!(
        (row(2), row(3), row(4), row(5)),
        ([0; 3], [255; 3], [255; 3], [0; 3])
    );
}

#[test]
fn task_sources() {
    let b = state_log(|i| vec![i as f64]);
    let cfg = |task: &str| {
        config(&format!(
            "[task]\n{task}\n[[state.parts]]\ntopic = \"/s\"\nfields = [\"data[0:1]\"]\n[action]\nderive = \"next\"\n"
        ))
    };
    let task = |b: &LogBuilder, name: &str, t: &str| {
        let x = b.extract(name, &cfg(t)).unwrap();
        let (e, r) = &x.episodes[0];
        (e.task.clone(), r.task_source.unwrap())
    };
    // The task topic is missing but other sources exist: they are used.
    assert_eq!(
        task(
            &b,
            "a/ep_red.mcap",
            "topic = \"/task\"\ntext = \"fallback\""
        ),
        ("fallback".into(), "text")
    );
    let files = "topic = \"/task\"\ntext = \"fallback\"\n[[task.files]]\nglob = \"*_red.mcap\"\ntext = \"red\"\n[[task.files]]\nglob = \"a/*\"\ntext = \"whole path\"";
    assert_eq!(task(&b, "a/ep_red.mcap", files), ("red".into(), "files"));
    assert_eq!(
        task(&b, "a/ep_blue.mcap", files),
        ("whole path".into(), "files")
    );
    let mut m = state_log(|i| vec![i as f64]);
    m.metadata(
        "episode_info",
        &[("task", "from metadata"), ("operator", "x")],
    );
    assert_eq!(
        task(&m, "x.mcap", "metadata_key = \"task\"\ntext = \"fallback\""),
        ("from metadata".into(), "metadata")
    );
    assert_eq!(
        task(
            &m,
            "x.mcap",
            "metadata_key = \"task\"\nmetadata_record = \"other\"\ntext = \"fallback\""
        ),
        ("fallback".into(), "text")
    );
    // Only a topic, and it is missing: the topic is required.
    let err = b.extract("x.mcap", &cfg("topic = \"/task\"")).unwrap_err();
    assert!(matches!(err, EpisodeError::MissingTopic { .. }), "{err}");
}

#[test]
fn stream_silent_in_an_episode() {
    // Markers cut at 400 and 800 ms; the camera only publishes before 400 ms, so the episode
    // from 400 ms never has a frame.
    let mut b = LogBuilder::new();
    b.string("/marker", BASE, "go");
    b.string("/marker", BASE + 400 * MS, "go");
    for j in 0..4u64 {
        let t = BASE + j * 100 * MS;
        b.image("/cam", t, rgb_image(t, 2, 2, [0, 0, 0]));
    }
    for i in 0..=50u64 {
        b.vec("/s", BASE + i * 20 * MS, BASE + i * 20 * MS, &[i as f64]);
    }
    let extra = "[episodes]\nmarker = \"/marker\"\n";
    let err = b.extract("silent.mcap", &cam_cfg("", extra)).unwrap_err();
    let msg = err.to_string();
    assert!(
        matches!(err, EpisodeError::EmptyEpisode { episode: 1, .. }),
        "{msg}"
    );
    assert!(msg.contains("no message from camera cam"), "{msg}");
    let x = b
        .extract(
            "silent.mcap",
            &cam_cfg(
                "",
                &format!("{extra}[on_error]\nempty_episode = \"skip\"\n"),
            ),
        )
        .unwrap();
    assert_eq!(x.episodes.len(), 1);
    assert_eq!(x.episodes[0].0.index_in_source, 0);
    assert_eq!(x.skipped.len(), 1);
    assert_eq!(x.skipped[0].episode, 1);
    // A camera without resize has no shape before a log is read.
    let f = cam_cfg("", "").features();
    assert!(f.features[2].shape.is_empty());
    assert_eq!(f.features[2].key, "observation.images.cam");
}
