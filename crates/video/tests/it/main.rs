//! quovla-video against itself: encode, write, read back, decode (both codecs), and damaged
//! files. Against files other tools wrote: tests/peer (LeRobot's own video datasets).

use quovla_testkit::TempDir;
use quovla_video::*;

/// A moving gradient with a square: smooth enough for a codec, different every frame.
fn frame(i: usize, w: usize, h: usize) -> Vec<u8> {
    let mut out = vec![0u8; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            let p = (y * w + x) * 3;
            out[p] = ((x * 255) / w) as u8;
            out[p + 1] = ((y * 255) / h) as u8;
            out[p + 2] = (i * 9 % 256) as u8;
            let (sx, sy) = ((i * 3) % w, (i * 2) % h);
            if x >= sx && x < sx + 12 && y >= sy && y < sy + 12 {
                out[p..p + 3].copy_from_slice(&[250, 250, 250]);
            }
        }
    }
    out
}

fn psnr(a: &[u8], b: &[u8]) -> f64 {
    let mse: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| (f64::from(*x) - f64::from(*y)).powi(2))
        .sum::<f64>()
        / a.len() as f64;
    if mse == 0.0 {
        return f64::INFINITY;
    }
    10.0 * (255.0f64 * 255.0 / mse).log10()
}

fn settings(codec: VideoCodec) -> EncodeSettings {
    EncodeSettings {
        codec,
        crf: if codec == VideoCodec::Av1 { 30 } else { 24 },
        ..Default::default()
    }
}

/// Two segments (episodes) of 7 and 5 frames in one file.
fn write_two_segments(dir: &TempDir, codec: VideoCodec) -> (std::path::PathBuf, Vec<Vec<u8>>) {
    let (w, h) = (64usize, 48usize);
    let frames: Vec<Vec<u8>> = (0..12).map(|i| frame(i, w, h)).collect();
    let refs: Vec<&[u8]> = frames.iter().map(Vec::as_slice).collect();
    let a = encode_segment(&settings(codec), w as u32, h as u32, &refs[..7]).expect("encode a");
    let b = encode_segment(&settings(codec), w as u32, h as u32, &refs[7..]).expect("encode b");
    assert_eq!(a.len(), 7);
    assert!(a.samples[0].keyframe && a.samples[2].keyframe && !a.samples[1].keyframe);
    let path = dir.path().join(format!("v-{codec}.mp4"));
    let mut wr = Mp4Writer::create(&path, codec, w as u32, h as u32, 10).expect("create");
    assert_eq!(wr.append(&a).expect("append a"), 0);
    assert_eq!(wr.append(&b).expect("append b"), 7);
    wr.finish().expect("finish");
    (path, frames)
}

#[test]
fn both_codecs_round_trip_every_frame_at_its_timestamp() {
    let dir = TempDir::new("video-rt");
    for codec in [VideoCodec::Av1, VideoCodec::H264] {
        let (path, frames) = write_two_segments(&dir, codec);
        let mut f = VideoFile::open(&path).expect("open");
        assert_eq!(f.track().codec, codec);
        assert_eq!((f.track().width, f.track().height), (64, 48));
        assert_eq!(f.frames(), 12);
        assert!((f.duration_s() - 1.2).abs() < 1e-9, "{}", f.duration_s());
        let times: Vec<f64> = f.frame_times().collect();
        for (i, t) in times.iter().enumerate() {
            assert!(
                (t - i as f64 / 10.0).abs() < 1e-12,
                "{codec} frame {i} at {t}"
            );
        }
        let asked: Vec<f64> = (0..12).map(|i| i as f64 / 10.0).collect();
        let got = f
            .frames_at(&asked, DEFAULT_TOLERANCE_S)
            .expect("decode all");
        for (i, (g, want)) in got.iter().zip(&frames).enumerate() {
            let p = psnr(g, want);
            assert!(p > 30.0, "{codec} frame {i}: PSNR {p:.1} dB");
        }
        // Random access, out of order and repeated, gives the same frames.
        let some = f
            .frames_at(&[0.9, 0.1, 0.9, 0.5], DEFAULT_TOLERANCE_S)
            .expect("some");
        assert_eq!(some[0], got[9]);
        assert_eq!(some[1], got[1]);
        assert_eq!(some[2], got[9]);
        assert_eq!(some[3], got[5]);
        // Off the grid: a clear error with the nearest frame.
        let e = f
            .frames_at(&[0.25], DEFAULT_TOLERANCE_S)
            .expect_err("off grid");
        assert!(matches!(e, VideoError::Timestamp { .. }), "{e}");
        assert!(e.to_string().contains("0.250000"), "{e}");
        // The second episode copies out without decoding, byte for byte.
        let seg = f.segment(0.7, 1.2).expect("segment");
        assert_eq!(seg.len(), 5);
        let b = encode_segment(
            &settings(codec),
            64,
            48,
            &frames[7..].iter().map(Vec::as_slice).collect::<Vec<_>>(),
        )
        .expect("re-encode");
        assert_eq!(seg, b, "{codec}: copied segment differs from the encoder's");
        // A segment in memory decodes to the same frames as the file.
        assert_eq!(
            seg.frames(&[3, 0]).expect("segment frames"),
            vec![got[10].clone(), got[7].clone()]
        );
        assert!(seg.frames(&[5]).is_err());
    }
}

#[test]
fn the_same_frames_give_the_same_bytes() {
    let dir = TempDir::new("video-det");
    for codec in [VideoCodec::Av1, VideoCodec::H264] {
        let (p1, _) = write_two_segments(&dir, codec);
        let a = std::fs::read(&p1).expect("read");
        let (p2, _) = write_two_segments(&dir, codec);
        assert_eq!(a, std::fs::read(&p2).expect("read"), "{codec}");
    }
}

#[test]
fn bad_input_to_the_encoder_is_refused() {
    let s = settings(VideoCodec::Av1);
    assert!(encode_segment(&s, 64, 48, &[]).is_err());
    assert!(encode_segment(&s, 63, 48, &[&[0; 63 * 48 * 3]]).is_err());
    assert!(encode_segment(&s, 64, 48, &[&[0; 10]]).is_err());
}

#[test]
fn truncated_and_corrupted_files_give_errors_not_panics() {
    let dir = TempDir::new("video-bad");
    for codec in [VideoCodec::Av1, VideoCodec::H264] {
        let (path, _) = write_two_segments(&dir, codec);
        let good = std::fs::read(&path).expect("read");
        let bad = dir.path().join("bad.mp4");
        let asked: Vec<f64> = (0..12).map(|i| i as f64 / 10.0).collect();
        // Every truncation: open fails (the index is at the end) or decoding reports.
        for cut in (0..good.len()).step_by(97).chain([good.len() - 1]) {
            std::fs::write(&bad, &good[..cut]).expect("write");
            if let Ok(mut f) = VideoFile::open(&bad) {
                let _ = f.frames_at(&asked, DEFAULT_TOLERANCE_S);
            }
        }
        // Flipped bytes everywhere (index and samples): an error or frames, never a panic.
        let mut rng = 0x9e37_79b9_7f4a_7c15u64;
        for _ in 0..1000 {
            let mut b = good.clone();
            for _ in 0..4 {
                rng ^= rng << 13;
                rng ^= rng >> 7;
                rng ^= rng << 17;
                let at = (rng % b.len() as u64) as usize;
                b[at] ^= (rng >> 32) as u8 | 1;
            }
            std::fs::write(&bad, &b).expect("write");
            if let Ok(mut f) = VideoFile::open(&bad) {
                let _ = f.frames_at(&asked, DEFAULT_TOLERANCE_S);
            }
        }
        // Not an MP4 at all.
        std::fs::write(&bad, b"this is not a video").expect("write");
        let e = VideoFile::open(&bad).expect_err("text");
        assert!(e.to_string().contains("bad.mp4"), "{e}");
        let e = VideoFile::open(&dir.path().join("missing.mp4")).expect_err("missing");
        assert!(matches!(e, VideoError::Io { .. }), "{e}");
    }
}

#[test]
fn frame_units_decode_alone_to_the_files_frames() {
    let dir = TempDir::new("video-units");
    for codec in [VideoCodec::Av1, VideoCodec::H264] {
        let (path, _) = write_two_segments(&dir, codec);
        let mut f = VideoFile::open(&path).expect("open");
        let asked: Vec<f64> = (0..12).map(|i| i as f64 / 10.0).collect();
        let frames = f.frames_at(&asked, DEFAULT_TOLERANCE_S).expect("frames");
        let units = f
            .frame_units_at(&asked, DEFAULT_TOLERANCE_S)
            .expect("units");
        for (i, (unit, want)) in units.iter().zip(&frames).enumerate() {
            assert!(is_frame_unit(unit));
            assert_eq!(check_frame_unit(unit).expect("structure"), (64, 48));
            let (rgb, w, h) = decode_frame_unit(unit).expect("decode");
            assert_eq!((w, h), (64, 48));
            assert_eq!(&rgb, want, "{codec} frame {i}");
        }
        // Damage: every truncation and flipped bytes give errors (or a frame), never a panic.
        let unit = &units[3];
        for cut in 0..unit.len() {
            assert!(decode_frame_unit(&unit[..cut]).is_err() || cut == unit.len());
        }
        let mut rng = 0x2545_f491_4f6c_dd1du64;
        for _ in 0..500 {
            let mut b = unit.clone();
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            let at = (rng % b.len() as u64) as usize;
            b[at] ^= (rng >> 40) as u8 | 1;
            let _ = decode_frame_unit(&b);
        }
    }
}
