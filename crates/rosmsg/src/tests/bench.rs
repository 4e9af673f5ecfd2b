//! Throughput measurement, not a benchmark harness: run with
//! `cargo test -p quovla-rosmsg --release -- --ignored --nocapture decode_rate`.

use std::hint::black_box;
use std::time::Instant;

use super::real::{joint_state_cdr, joint_state_ros2, JOINTS};
use super::util::{schema, Writer};
use crate::{Dialect, Value, WireEncoding};

fn rate(label: &str, n: usize, mut f: impl FnMut()) -> f64 {
    for _ in 0..n / 10 {
        f();
    }
    let t = Instant::now();
    for _ in 0..n {
        f();
    }
    let per_sec = n as f64 / t.elapsed().as_secs_f64();
    eprintln!("{label}: {per_sec:.0}/s ({:.0} ns each)", 1e9 / per_sec);
    per_sec
}

#[test]
#[ignore = "measurement; run in release with --nocapture"]
fn decode_rate() {
    let s = schema(
        "sensor_msgs/msg/JointState",
        &joint_state_ros2(),
        Dialect::Ros2,
    );
    let payload = joint_state_cdr(false);
    let mut fields = 0usize;
    rate("JointState (7 joints) CDR decode", 1_000_000, || {
        let v = s.decode(black_box(&payload), WireEncoding::Cdr);
        fields += v
            .map(|v| v.as_message().map_or(0, |m| m.len()))
            .unwrap_or(0);
    });
    assert_eq!(fields, 5 * 1_100_000);
    rate(
        "JointState (7 joints) CDR decode + position[3]",
        1_000_000,
        || {
            let v = s.decode(black_box(&payload), WireEncoding::Cdr);
            black_box(
                v.ok()
                    .and_then(|v| v.path("position[3]").and_then(|x| x.as_f64())),
            );
        },
    );
    let v = s.decode(&payload, WireEncoding::Cdr).ok();
    rate("JointState JSON serialize", 200_000, || {
        black_box(serde_json::to_vec(&v).ok());
    });

    let s1 = schema(
        "sensor_msgs/JointState",
        &super::real::joint_state_ros1(),
        Dialect::Ros1,
    );
    let mut w = Writer::ros1();
    w.u32(1).u32(2).u32(3).str("base_link").u32(7);
    for n in JOINTS {
        w.str(n);
    }
    for _ in 0..3 {
        w.u32(7);
        for j in 0..7 {
            w.f64(f64::from(j));
        }
    }
    let p1 = w.done();
    rate("JointState (7 joints) ROS1 decode", 1_000_000, || {
        black_box(s1.decode(black_box(&p1), WireEncoding::Ros1).ok());
    });

    // Typed f64 arrays against a Vec<Value> of F64, over JointState's three 7-element arrays.
    let raw: Vec<u8> = (0..21).flat_map(|i| f64::from(i).to_le_bytes()).collect();
    rate("3x7 f64 as Vec<f64>", 2_000_000, || {
        for c in black_box(&raw).chunks_exact(56) {
            let v: Vec<f64> = c
                .as_chunks::<8>()
                .0
                .iter()
                .map(|b| f64::from_le_bytes(*b))
                .collect();
            black_box(Value::F64Array(v));
        }
    });
    rate("3x7 f64 as Vec<Value::F64>", 2_000_000, || {
        for c in black_box(&raw).chunks_exact(56) {
            let v: Vec<Value<'_>> = c
                .as_chunks::<8>()
                .0
                .iter()
                .map(|b| Value::F64(f64::from_le_bytes(*b)))
                .collect();
            black_box(Value::Array(v));
        }
    });

    let text =
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n\
         ================================================================================\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n\
         ================================================================================\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";
    let si = schema("sensor_msgs/msg/Image", text, Dialect::Ros2);
    let pixels = vec![7u8; 640 * 480 * 3];
    let mut w = Writer::cdr_le();
    w.i32(1)
        .u32(2)
        .str("cam")
        .u32(480)
        .u32(640)
        .str("rgb8")
        .u8(0)
        .u32(1920);
    w.u32(pixels.len() as u32).bytes(&pixels);
    let pi = w.done();
    rate("Image 640x480 rgb8 CDR decode", 1_000_000, || {
        black_box(si.decode(black_box(&pi), WireEncoding::Cdr).ok());
    });
}
