//! Hostile input: random and mutated payloads and definitions never panic, huge counts fail
//! before allocating, truncations fail cleanly, and zero-size blow-ups are refused.

use std::time::Instant;

use super::real::{joint_state_cdr, joint_state_ros1, joint_state_ros2};
use super::util::{hex, schema, Writer};
use super::vectors;
use crate::{DecodeError, Dialect, Schema, WireEncoding};

/// xorshift64*: enough randomness for fuzz-style loops without a dependency.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
    fn bytes(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| self.next() as u8).collect()
    }
}

const SEP: &str =
    "================================================================================";

fn schemas() -> Vec<(Schema, Vec<u8>, WireEncoding)> {
    let mut out = Vec::new();
    out.push((
        schema(
            "sensor_msgs/msg/JointState",
            &joint_state_ros2(),
            Dialect::Ros2,
        ),
        joint_state_cdr(false),
        WireEncoding::Cdr,
    ));
    out.push((
        schema(
            "sensor_msgs/msg/JointState",
            &joint_state_ros2(),
            Dialect::Ros2,
        ),
        joint_state_cdr(true),
        WireEncoding::Cdr,
    ));
    let mut w = Writer::ros1();
    w.u32(1).u32(2).u32(3).str("f").u32(2).str("a").str("b");
    w.u32(1).f64(1.0).u32(0).u32(2).f64(2.0).f64(3.0);
    out.push((
        schema("sensor_msgs/JointState", &joint_state_ros1(), Dialect::Ros1),
        w.done(),
        WireEncoding::Ros1,
    ));
    out.push((
        schema("test_msgs/msg/Arrays", vectors::ARRAYS_DEF, Dialect::Ros2),
        hex(&vectors::ARRAYS_PAYLOAD.concat()),
        WireEncoding::Cdr,
    ));
    let nested = format!(
        "Item[] items\nwstring w\nstd_msgs/Empty[] e\ntime[2] t\n{SEP}\nMSG: t/Item\nuint8 id\nfloat64 v\nstring[<=3] tags\nbool[] b\n{SEP}\nMSG: std_msgs/Empty\n"
    );
    let mut w = Writer::cdr_le();
    w.u32(2).u8(1).f64(0.5).u32(1).str("x").u32(1).bool(true);
    w.u8(2)
        .f64(1.5)
        .u32(0)
        .u32(0)
        .u32(1)
        .u32(0x41)
        .u32(3)
        .u8(0)
        .u8(0)
        .u8(0);
    w.u32(1).u32(2).u32(3).u32(4);
    let nested_ros2 = schema(
        "t/Nested",
        &nested.replace("time[2] t", "int32[4] t"),
        Dialect::Ros2,
    );
    out.push((nested_ros2, w.done(), WireEncoding::Cdr));
    out
}

#[test]
fn random_payloads_never_panic() {
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    let start = Instant::now();
    let mut ok = 0usize;
    for (s, valid, enc) in schemas() {
        for i in 0..20_000 {
            let mut p = match i % 3 {
                // Pure noise.
                0 => {
                    let n = rng.below(300);
                    rng.bytes(n)
                }
                // A valid payload with random bytes overwritten.
                1 => {
                    let mut p = valid.clone();
                    for _ in 0..1 + rng.below(6) {
                        let at = rng.below(p.len());
                        p[at] = rng.next() as u8;
                    }
                    p
                }
                // A valid payload with a random u32 (often a huge count) written somewhere.
                _ => {
                    let mut p = valid.clone();
                    let at = rng.below(p.len().saturating_sub(4));
                    let v = if rng.below(2) == 0 {
                        u32::MAX - rng.below(16) as u32
                    } else {
                        rng.next() as u32
                    };
                    p[at..at + 4].copy_from_slice(&v.to_le_bytes());
                    p
                }
            };
            if enc == WireEncoding::Cdr && i % 2 == 0 && p.len() >= 2 {
                // Keep a decodable header half the time so the noise reaches the fields.
                p[0] = 0;
                p[1] = u8::from(i % 4 == 0);
            }
            if let Ok(v) = s.decode(&p, enc) {
                ok += 1;
                // Whatever decodes also serializes.
                assert!(serde_json::to_vec(&v).is_ok());
            }
        }
    }
    eprintln!("random payloads: {ok} decoded, in {:?}", start.elapsed());
}

#[test]
fn every_truncation_fails_cleanly() {
    for (s, valid, enc) in schemas() {
        let (_, used) = s
            .decode_prefix(&valid, enc)
            .unwrap_or_else(|e| panic!("{e}"));
        for cut in 0..valid.len() {
            match s.decode_prefix(&valid[..cut], enc) {
                // Only the CDR end padding may be cut off.
                Ok((_, n)) => assert!(
                    cut >= used && n <= cut,
                    "{}: cut {cut} decoded",
                    s.root_name()
                ),
                Err(DecodeError::Truncated { .. } | DecodeError::LengthTooLarge { .. }) => {
                    assert!(cut < used)
                }
                Err(e) => panic!("{}: cut {cut}: unexpected {e}", s.root_name()),
            }
        }
    }
}

#[test]
fn huge_counts_fail_before_allocating() {
    let s = schema(
        "sensor_msgs/msg/JointState",
        &joint_state_ros2(),
        Dialect::Ros2,
    );
    let mut w = Writer::cdr_le();
    w.i32(1).u32(2).str("f").u32(u32::MAX);
    match s.decode(&w.done(), WireEncoding::Cdr) {
        Err(DecodeError::LengthTooLarge { path, length, .. }) => {
            assert_eq!((path.as_str(), length), ("name", u64::from(u32::MAX)))
        }
        other => panic!("{other:?}"),
    }
    let mut w = Writer::cdr_le();
    w.i32(1).u32(2).str("f").u32(0).u32(0x1fff_ffff);
    match s.decode(&w.done(), WireEncoding::Cdr) {
        Err(DecodeError::LengthTooLarge { path, .. }) => assert_eq!(path, "position"),
        other => panic!("{other:?}"),
    }
    // Fixed sizes come from the (equally untrusted) definition.
    for def in [
        "uint8[4000000000] x\n",
        "string[1000000000] s\n",
        "float64[18446744073709551615] f\n",
    ] {
        let s = schema("t/Huge", def, Dialect::Ros1);
        assert!(
            matches!(
                s.decode(&[0u8; 64], WireEncoding::Ros1),
                Err(DecodeError::LengthTooLarge { .. })
            ),
            "{def}"
        );
    }
    // Empty ROS1 messages take no bytes: the value budget bounds their count.
    let s = schema(
        "t/Huge",
        &format!("E[4000000000] e\n{SEP}\nMSG: t/E\n"),
        Dialect::Ros1,
    );
    assert!(matches!(
        s.decode(&[0u8; 64], WireEncoding::Ros1),
        Err(DecodeError::TooManyValues { .. })
    ));
    let s = schema("t/Es", &format!("E[] es\n{SEP}\nMSG: t/E\n"), Dialect::Ros1);
    let p = [0xff, 0xff, 0xff, 0x7f, 0, 0, 0, 0];
    assert!(matches!(
        s.decode(&p, WireEncoding::Ros1),
        Err(DecodeError::TooManyValues { .. })
    ));
    // A legitimate handful decodes even with no bytes after the count.
    let p = [3, 0, 0, 0];
    assert_eq!(
        s.decode(&p, WireEncoding::Ros1)
            .ok()
            .and_then(|v| v.path("es").and_then(|a| a.len())),
        Some(3)
    );
}

/// Ten fields of the previous level, eight levels deep, over a zero-size leaf: 10^8 values
/// from (almost) nothing.
fn blowup(leaf: &str) -> String {
    let mut text = String::new();
    let fields = |t: &str| (0..10).map(|i| format!("{t} f{i}\n")).collect::<String>();
    text.push_str(&fields("L7"));
    for level in (1..8).rev() {
        text.push_str(&format!("{SEP}\nMSG: t/L{level}\n"));
        text.push_str(&fields(&format!("L{}", level - 1)));
    }
    text.push_str(&format!("{SEP}\nMSG: t/L0\n{leaf}"));
    text
}

#[test]
fn zero_size_blowups_are_refused_quickly() {
    let start = Instant::now();
    // ROS1: empty leaf messages occupy no bytes at all.
    let s = schema("t/Root", &blowup(""), Dialect::Ros1);
    assert!(matches!(
        s.decode(&[], WireEncoding::Ros1),
        Err(DecodeError::TooManyValues { .. })
    ));
    // CDR: zero-length fixed arrays occupy no bytes.
    let s = schema(
        "t/Root",
        &blowup("uint8[0] z\nstring[0] s\n"),
        Dialect::Ros2,
    );
    assert!(matches!(
        s.decode(&[0, 1, 0, 0], WireEncoding::Cdr),
        Err(DecodeError::TooManyValues { .. })
    ));
    assert!(start.elapsed().as_secs() < 10, "took {:?}", start.elapsed());
}

#[test]
fn random_definitions_never_panic() {
    let base = [
        joint_state_ros2(),
        joint_state_ros1(),
        vectors::ARRAYS_DEF.to_owned(),
    ];
    let alphabet = b"abcXYZ019_/[]<=# \n\"'=.-MSG:";
    let mut rng = Rng(42);
    let mut parsed = 0;
    for i in 0..3_000 {
        let mut text = base[i % base.len()].clone().into_bytes();
        for _ in 0..1 + rng.below(4) {
            let at = rng.below(text.len());
            match rng.below(3) {
                0 => text[at] = alphabet[rng.below(alphabet.len())],
                1 => {
                    text.remove(at);
                }
                _ => text.insert(at, alphabet[rng.below(alphabet.len())]),
            }
        }
        let text = String::from_utf8_lossy(&text);
        let dialect = if i % 2 == 0 {
            Dialect::Ros2
        } else {
            Dialect::Ros1
        };
        if let Ok(s) = Schema::parse("pkg/msg/Root", &text, dialect) {
            parsed += 1;
            for _ in 0..5 {
                let n = rng.below(200);
                let mut p = rng.bytes(n);
                if p.len() >= 2 {
                    p[0] = 0;
                    p[1] = 1;
                }
                let _ = s.decode(&p, WireEncoding::Cdr);
                let _ = s.decode(&p, WireEncoding::Ros1);
            }
        }
    }
    assert!(parsed > 0);
}
