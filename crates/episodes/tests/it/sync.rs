//! Time sync on small logs made in memory: as-of semantics on the grid, max_age, derived
//! actions, interpolation, header vs log time, reference frames, markers and gaps.

#![allow(clippy::unwrap_used)]

use crate::common::*;
use quovla_episodes::{EpisodeError, EpisodeOutcome, LogExtraction};

const STATE: &str = r#"
fps = 10
[task]
text = "do it"
[[state.parts]]
topic = "/s"
fields = ["data[0:1]"]
"#;

/// `/s` at 50 Hz carrying its message index, `/c` (rgb8 4×2) at 10 Hz from 5 ms.
fn grid_log(skip_s: impl Fn(u64) -> bool) -> LogBuilder {
    let mut b = LogBuilder::new();
    for i in 0..=100u64 {
        let t = i * 20;
        if !skip_s(t) {
            b.vec("/s", BASE + t * MS, BASE + t * MS, &[i as f64]);
        }
    }
    for j in 0..20u64 {
        let t = BASE + (5 + 100 * j) * MS;
        b.image("/c", t, rgb_image(t, 4, 2, [j as u8, 0, 0]));
    }
    b
}

const CAMERA: &str = "[[cameras]]\nname = \"c\"\ntopic = \"/c\"\n";

fn one(x: LogExtraction) -> (quovla_episodes::Episode, quovla_episodes::SyncReport) {
    assert!(x.skipped.is_empty(), "{:?}", x.skipped);
    assert_eq!(x.episodes.len(), 1);
    x.episodes.into_iter().next().unwrap()
}

#[test]
fn as_of_on_the_grid_never_uses_the_future() {
    let c = config(&format!("{STATE}[action]\nderive = \"next\"\n{CAMERA}"));
    let (e, r) = one(grid_log(|_| false).extract("grid.mcap", &c).unwrap());
    // Start = 5 ms (the camera's first message; /s started at 0); the grid runs to the last
    // message (2000 ms): 20 frame times, the last dropped for lack of a next state.
    assert_eq!(r.sync_start_ns, Some(BASE + 5 * MS));
    assert_eq!(r.frames_considered, 20);
    assert_eq!(e.len(), 19);
    assert_eq!(r.dropped.get("last_frame"), Some(&1));
    assert_eq!(r.frames_dropped, 1);
    for k in 0..19u64 {
        let t = BASE + (5 + 100 * k) * MS;
        assert_eq!(e.frame_times_ns[k as usize], t);
        assert_eq!(e.timestamps[k as usize], k as f32 / 10.0);
        // The latest /s at or before t is message 5k (at 100k ms); 5k+1 (at 100k+20 ms) is in
        // the future of the frame.
        assert_eq!(e.state_row(k as usize).unwrap(), [5.0 * k as f32]);
        assert_eq!(e.action_row(k as usize).unwrap(), [5.0 * (k + 1) as f32]);
        // The camera message exactly at the frame time is that frame's image.
        let img = decode(&e.images[0][k as usize]);
        assert_eq!(img.dimensions(), (4, 2));
        assert_eq!(img.get_pixel(0, 0).0, [k as u8, 0, 0]);
    }
    let cam = &r.streams[0];
    assert_eq!((cam.messages, cam.max_age_used_ns), (20, Some(0)));
    let s = &r.streams[1];
    assert_eq!((s.messages, s.max_age_used_ns), (101, Some(5 * MS)));
    assert_eq!(e.image_keys, ["observation.images.c"]);
    let json = serde_json::to_value(&r).unwrap();
    assert_eq!(json["frames_kept"], 19);
    assert_eq!(json["streams"][1]["max_age_used_ns"], 5_000_000);
}

#[test]
fn stale_frames_are_dropped_and_counted() {
    // No /s between 300 and 700 ms; max_age 0.15 s: the frames at 505 and 605 ms are stale,
    // 405 (age 105 ms) and 705 are not.
    let text = format!("{STATE}max_age = 0.15\n[action]\nderive = \"next\"\n{CAMERA}");
    let c = config(&text);
    let log = grid_log(|t| t > 300 && t < 700);
    let (e, r) = one(log.extract("stale.mcap", &c).unwrap());
    assert_eq!(r.frames_considered, 20);
    assert_eq!(r.dropped.get("stale"), Some(&2));
    // 405 ms has no next state (505 is stale), the last frame none at all.
    assert_eq!(r.dropped.get("no_next_state"), Some(&1));
    assert_eq!(r.dropped.get("last_frame"), Some(&1));
    assert_eq!(e.len(), 16);
    assert_eq!(r.holes, 1);
    assert_eq!(r.streams[1].stale_frames, 2);
    // 405 ms (age 105 ms) was dropped for lack of a next state: kept frames saw 5 ms.
    assert_eq!(r.streams[1].max_age_used_ns, Some(5 * MS));
    let times: Vec<u64> = e.frame_times_ns.iter().map(|t| (t - BASE) / MS).collect();
    assert_eq!(&times[..5], &[5, 105, 205, 305, 705]);
    // Timestamps keep the true time: a hole shows.
    assert_eq!(e.timestamps[4], 0.7);
    assert_eq!(r.drops[0].reason, "no_next_state");
    assert_eq!(r.drops[1].reason, "stale");
    assert_eq!(r.drops[1].stream.as_deref(), Some("state.parts[0]"));

    // on_error.stale = "error": the error names the file, the stream, the frame and the age.
    let c = config(&format!("{text}[on_error]\nstale = \"error\"\n"));
    let err = log.extract("stale.mcap", &c).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, EpisodeError::Stale { .. }), "{msg}");
    for want in [
        "stale.mcap",
        "/s",
        "1700000000.505000000 s",
        "0.205 s",
        "max_age 0.150 s",
    ] {
        assert!(msg.contains(want), "{want}: {msg}");
    }
}

#[test]
fn derived_delta_and_action_topic() {
    let c = config(&format!("{STATE}[action]\nderive = \"delta\"\n{CAMERA}"));
    let (e, r) = one(grid_log(|_| false).extract("d.mcap", &c).unwrap());
    assert_eq!(e.len(), 19);
    assert_eq!(e.action_names, ["data[0].delta"]);
    assert!(e.action.iter().all(|&a| a == 5.0), "{:?}", e.action);
    assert_eq!(r.dropped.get("last_frame"), Some(&1));

    // An action topic sampled as-of keeps every frame.
    let mut b = grid_log(|_| false);
    for i in 0..=40u64 {
        b.vec(
            "/cmd",
            BASE + i * 50 * MS,
            BASE + i * 50 * MS,
            &[i as f64, -(i as f64)],
        );
    }
    let c = config(&format!(
        "{STATE}[[action.parts]]\ntopic = \"/cmd\"\nfields = [\"data[1]\", \"data[0]\"]\nnames = [\"neg\", \"pos\"]\n{CAMERA}"
    ));
    let (e, r) = one(b.extract("cmd.mcap", &c).unwrap());
    assert_eq!(e.len(), 20);
    assert_eq!(r.frames_dropped, 0);
    assert_eq!(e.action_names, ["neg", "pos"]);
    for k in 0..20usize {
        // Latest /cmd at or before 5 + 100k ms: index 2k.
        let i = 2.0 * k as f32;
        assert_eq!(e.action_row(k).unwrap(), [-i, i]);
    }
}

#[test]
fn interpolation_is_linear_between_neighbours() {
    // /s every 40 ms carrying its time in ms.
    let mut b = LogBuilder::new();
    for i in 0..=50u64 {
        let t = i * 40;
        b.vec("/s", BASE + t * MS, BASE + t * MS, &[t as f64]);
    }
    for j in 0..20u64 {
        let t = BASE + (5 + 100 * j) * MS;
        b.image("/c", t, rgb_image(t, 2, 2, [1, 2, 3]));
    }
    let text = |interp: bool| {
        format!(
            "{}interpolate = {interp}\nmax_age = 0.05\n[action]\nderive = \"next\"\n{CAMERA}",
            STATE
        )
    };
    let (e, _) = one(b.extract("i.mcap", &config(&text(true))).unwrap());
    assert_eq!(e.len(), 19);
    for k in 0..19usize {
        let t = 5.0 + 100.0 * k as f32;
        assert!(
            (e.state_row(k).unwrap()[0] - t).abs() < 1e-3,
            "{k}: {:?}",
            e.state_row(k)
        );
    }
    let (e, _) = one(b.extract("i.mcap", &config(&text(false))).unwrap());
    // As-of: the message at or before, 5 + 100k rounded down to a multiple of 40.
    for k in 0..19usize {
        let t = 5 + 100 * k as u64;
        assert_eq!(e.state_row(k).unwrap()[0], (t / 40 * 40) as f32);
    }
}

#[test]
fn header_time_and_reordering() {
    // /s stamped 20i ms but received 30 ms later (plus jitter that reorders neighbours),
    // carrying i; the camera (log = stamp) from 55 ms.
    let jitter = [0u64, 25, 3, 18, 7];
    let build = |late: Option<(u64, u64)>| {
        let mut b = LogBuilder::new();
        for i in 0..=100u64 {
            let stamp = i * 20;
            let mut log_t = stamp + 30 + jitter[(i % 5) as usize];
            if let Some((which, extra)) = late {
                if i == which {
                    log_t += extra;
                }
            }
            b.vec("/s", BASE + log_t * MS, BASE + stamp * MS, &[i as f64]);
        }
        for j in 0..19u64 {
            let t = BASE + (55 + 100 * j) * MS;
            b.image("/c", t, rgb_image(t, 2, 2, [0, 0, 0]));
        }
        b
    };
    let cfg = |time: &str, extra: &str| {
        config(&format!(
            "{STATE}time = \"{time}\"\n[action]\nderive = \"next\"\n{CAMERA}{extra}"
        ))
    };
    let b = build(None);
    // Header time: frame t = 55 + 100k ms takes the message stamped at or before it, 5k + 2,
    // although jitter delivered some of them out of stamp order.
    let (e, r) = one(b.extract("h.mcap", &cfg("header", "")).unwrap());
    assert_eq!(r.streams[1].time, "header");
    assert_eq!(r.streams[1].late_messages, 0);
    for k in 0..e.len() {
        assert_eq!(e.state_row(k).unwrap()[0], (5 * k + 2) as f32, "frame {k}");
    }
    // Log time: received at or before t is stamp + 30..55 ms earlier: a different message.
    let (e2, _) = one(b.extract("h.mcap", &cfg("log", "")).unwrap());
    assert_ne!(e.state, e2.state);
    for k in 0..e2.len() {
        let t = 55 + 100 * k as u64;
        let want = (0..=100u64)
            .filter(|&i| i * 20 + 30 + jitter[(i % 5) as usize] <= t)
            .max_by_key(|&i| i * 20 + 30 + jitter[(i % 5) as usize])
            .unwrap();
        assert_eq!(e2.state_row(k).unwrap()[0], want as f32, "frame {k}");
    }

    // A message delivered 1 s after its stamp, beyond the 0.5 s reorder window, arrives after
    // its frame was made: time_backwards.
    let b = build(Some((40, 1000)));
    let err = b.extract("late.mcap", &cfg("header", "")).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, EpisodeError::TimeBackwards { .. }), "{msg}");
    assert!(
        msg.contains("/s") && msg.contains("reorder_window"),
        "{msg}"
    );
    assert!(msg.contains("late.mcap"), "{msg}");
    let (_, r) = one(b
        .extract(
            "late.mcap",
            &cfg("header", "[on_error]\ntime_backwards = \"skip\"\n"),
        )
        .unwrap());
    assert_eq!(r.streams[1].late_messages, 1);
    // A wider window absorbs it.
    let c = config(&format!(
        "{STATE}time = \"header\"\n[sync]\nreorder_window = 1.5\n[action]\nderive = \"next\"\n{CAMERA}"
    ));
    let (_, r) = one(b.extract("late.mcap", &c).unwrap());
    assert_eq!(r.streams[1].late_messages, 0);
}

#[test]
fn zero_header_stamp_is_refused() {
    let mut b = LogBuilder::new();
    for i in 0..10u64 {
        b.vec("/s", BASE + i * 20 * MS, 0, &[1.0]);
    }
    let c = config(&format!(
        "{STATE}time = \"header\"\n[action]\nderive = \"next\"\n"
    ));
    let err = b.extract("z.mcap", &c).unwrap_err();
    assert!(matches!(err, EpisodeError::BadStamp { .. }), "{err}");
    assert!(err.to_string().contains("time = \"log\""), "{err}");
}

#[test]
fn reference_topic_frames() {
    // Frames at the camera's (jittery) message times; /s at 50 Hz.
    let mut b = LogBuilder::new();
    for i in 0..=100u64 {
        b.vec("/s", BASE + i * 20 * MS, BASE + i * 20 * MS, &[i as f64]);
    }
    let cam_times: Vec<u64> = (0..20u64).map(|j| 10 + 100 * j + (j * 7) % 13).collect();
    for &t in &cam_times {
        b.image(
            "/c",
            BASE + t * MS,
            rgb_image(BASE + t * MS, 2, 2, [0, 0, 0]),
        );
    }
    let c = config(&format!(
        "{STATE}[action]\nderive = \"next\"\n{CAMERA}[sync]\nreference = \"/c\"\n"
    ));
    let (e, r) = one(b.extract("ref.mcap", &c).unwrap());
    assert_eq!(r.frame_times, "reference");
    assert_eq!(e.len(), 19);
    for (k, &t) in cam_times[..19].iter().enumerate() {
        assert_eq!(e.frame_times_ns[k], BASE + t * MS);
        assert!((e.timestamps[k] - (t - cam_times[0]) as f32 / 1000.0).abs() < 1e-6);
        assert_eq!(e.state_row(k).unwrap()[0], (t / 20) as f32);
    }
    assert_eq!(r.streams[0].max_age_used_ns, Some(0));
}

#[test]
fn marker_cuts_episodes() {
    // Markers first: at equal log times the marker then comes first and its time's message
    // belongs to the episode it starts.
    let mut b = LogBuilder::new();
    b.string("/marker", BASE + 1000 * MS, "go");
    b.string("/marker", BASE + 2000 * MS, "go");
    for i in 0..=150u64 {
        b.vec("/s", BASE + i * 20 * MS, BASE + i * 20 * MS, &[i as f64]);
    }
    let c = config(&format!(
        "{STATE}[action]\nderive = \"next\"\n[episodes]\nmarker = \"/marker\"\n"
    ));
    let x = b.extract("m.mcap", &c).unwrap();
    assert_eq!(x.episodes.len(), 2, "before the first marker is no episode");
    let (e0, r0) = &x.episodes[0];
    let (e1, r1) = &x.episodes[1];
    assert_eq!((e0.index_in_source, e1.index_in_source), (0, 1));
    assert_eq!(
        (r0.start_ns, r1.start_ns),
        (BASE + 1000 * MS, BASE + 2000 * MS)
    );
    // Streams restart at the cut: episode 0 uses messages 50..=99 only.
    assert_eq!(e0.frame_times_ns[0], BASE + 1000 * MS);
    assert_eq!(e0.state_row(0).unwrap(), [50.0]);
    assert_eq!((e0.len(), r0.frames_considered), (9, 10));
    assert_eq!(e0.state_row(8).unwrap(), [90.0]);
    assert_eq!((e1.len(), r1.frames_considered), (10, 11));
    assert_eq!(e1.state_row(0).unwrap(), [100.0]);

    // marker_when = "change" on the task topic: a republished prompt does not cut.
    let mut b = LogBuilder::new();
    for (t, s) in [(0, "a"), (1000, "a"), (1500, "b"), (2500, "b")] {
        b.string("/task", BASE + t * MS, s);
    }
    for i in 0..=150u64 {
        b.vec("/s", BASE + i * 20 * MS, BASE + i * 20 * MS, &[i as f64]);
    }
    let c = config(
        "fps = 10\n[task]\ntopic = \"/task\"\n[[state.parts]]\ntopic = \"/s\"\nfields = [\"data[0:1]\"]\n[action]\nderive = \"next\"\n[episodes]\nmarker = \"/task\"\nmarker_when = \"change\"\n"
    );
    let x = b.extract("t.mcap", &c).unwrap();
    let tasks: Vec<&str> = x.episodes.iter().map(|(e, _)| e.task.as_str()).collect();
    assert_eq!(tasks, ["a", "b"]);
    assert_eq!(x.episodes[1].0.frame_times_ns[0], BASE + 1500 * MS);
}

#[test]
fn gaps_cut_episodes() {
    let mut b = LogBuilder::new();
    for i in (0..=50u64).chain(150..=200) {
        b.vec("/s", BASE + i * 20 * MS, BASE + i * 20 * MS, &[i as f64]);
    }
    let c = config(&format!(
        "{STATE}[action]\nderive = \"next\"\n[episodes]\nmax_gap = 0.5\n"
    ));
    let x = b.extract("g.mcap", &c).unwrap();
    assert_eq!(x.episodes.len(), 2);
    assert_eq!(x.episodes[0].1.end_ns, BASE + 1000 * MS);
    assert_eq!(x.episodes[1].1.start_ns, BASE + 3000 * MS);
    assert_eq!(x.episodes[1].0.state_row(0).unwrap(), [150.0]);
    // Without max_gap the silence is one long run of stale frames inside one episode.
    let c = config(&format!("{STATE}[action]\nderive = \"next\"\n"));
    let (_, r) = one(b.extract("g.mcap", &c).unwrap());
    assert!(r.dropped["stale"] > 10, "{:?}", r.dropped);
}

#[test]
fn streaming_hands_over_one_episode_at_a_time() {
    // Markers first: at equal log times the marker then comes first and its time's message
    // belongs to the episode it starts.
    let mut b = LogBuilder::new();
    b.string("/marker", BASE + 1000 * MS, "go");
    b.string("/marker", BASE + 2000 * MS, "go");
    for i in 0..=150u64 {
        b.vec("/s", BASE + i * 20 * MS, BASE + i * 20 * MS, &[i as f64]);
    }
    let c = config(&format!(
        "{STATE}[action]\nderive = \"next\"\n[episodes]\nmarker = \"/marker\"\n"
    ));
    let log = b.log("s.mcap");
    let mut seen = Vec::new();
    let skipped = quovla_episodes::stream_episodes(
        &log,
        &c,
        &Default::default(),
        &mut |o: EpisodeOutcome| {
            if let EpisodeOutcome::Kept(e, _) = o {
                seen.push(e.index_in_source);
            }
            Ok(())
        },
    )
    .unwrap();
    assert_eq!(skipped, None);
    assert_eq!(seen, [0, 1]);
}
