//! Checks of single row values that frame and chunk datasets share: the timestamp grid
//! and non-finite floats.

use super::{At, Check, Findings};

/// Timestamps may deviate this much (seconds) from `frame_index / fps` spacing: LeRobot's
/// own `tolerance_s` default (1e-4 s), which float32 timestamps meet for ~10^4 s episodes.
pub const TIMESTAMP_TOLERANCE_S: f64 = 1e-4;

/// Checks one timestamp against the previous one of the same episode.
pub(super) fn check_timestamp(
    f: &mut Findings,
    fps: u32,
    episode: u64,
    frame: u64,
    ts: f32,
    prev: Option<f32>,
) {
    if !ts.is_finite() {
        f.error(
            Check::NonFinite,
            At::frame(episode, frame).on("timestamp"),
            format!("timestamp is {ts}"),
        );
        return;
    }
    let step = 1.0 / f64::from(fps.max(1));
    match prev {
        None if frame == 0 && f64::from(ts).abs() > TIMESTAMP_TOLERANCE_S => {
            f.error(
                Check::Timestamps,
                At::frame(episode, frame).on("timestamp"),
                format!("first timestamp is {ts}, expected 0 (timestamps restart at 0 in every episode)"),
            );
        }
        None => {}
        Some(p) if p.is_finite() => {
            let dt = f64::from(ts) - f64::from(p);
            if dt <= 0.0 {
                f.error(
                    Check::Timestamps,
                    At::frame(episode, frame).on("timestamp"),
                    format!("timestamp {ts} is not after the previous frame's {p}"),
                );
            } else if (dt - step).abs() > TIMESTAMP_TOLERANCE_S {
                f.error(
                    Check::Timestamps,
                    At::frame(episode, frame).on("timestamp"),
                    format!("timestamp {ts} is {dt:.6} s after the previous frame's {p}, expected 1/fps = {step:.6} s (± {TIMESTAMP_TOLERANCE_S} s)"),
                );
            }
        }
        Some(_) => {}
    }
}

/// Index of the first non-finite value of a row, if any.
pub(super) fn first_non_finite(row: &[f32]) -> Option<usize> {
    row.iter().position(|v| !v.is_finite())
}
