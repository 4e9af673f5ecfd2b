//! Decoding hand-built payloads in both encodings and both CDR byte orders.

use std::borrow::Cow;

use serde_json::json;

use super::util::{decode, f64_at, hex, json, schema, str_at, Writer};
use crate::{DecodeError, Dialect, Value, WireEncoding};

const BASIC: &str = "bool b\nbyte y\nchar c\nint8 i8\nuint8 u8\nint16 i16\nuint16 u16\n\
                     int32 i32\nuint32 u32\nint64 i64\nuint64 u64\nfloat32 f32\nfloat64 f64\n\
                     string s\n";

fn write_basic(w: &mut Writer) -> Vec<u8> {
    w.bool(true)
        .u8(0xfe)
        .u8(b'A')
        .i8(-7)
        .u8(250)
        .i16(-30000)
        .u16(60000)
        .i32(-2_000_000_000)
        .u32(4_000_000_000)
        .i64(i64::MIN)
        .u64(u64::MAX)
        .f32(1.125)
        .f64(-2.75)
        .str("héllo")
        .done()
}

#[test]
fn primitives_keep_their_exact_type() {
    for (dialect, enc, mut w) in [
        (Dialect::Ros1, WireEncoding::Ros1, Writer::ros1()),
        (Dialect::Ros2, WireEncoding::Cdr, Writer::cdr_le()),
        (Dialect::Ros2, WireEncoding::Cdr, Writer::cdr_be()),
    ] {
        let s = schema("t/Basic", BASIC, dialect);
        let payload = write_basic(&mut w);
        let (v, used) = s
            .decode_prefix(&payload, enc)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(used, payload.len());
        let m = v.as_message().unwrap_or_else(|| panic!("not a message"));
        assert_eq!(m.type_name(), "t/Basic");
        let vals: Vec<&Value<'_>> = m.values().iter().collect();
        // ROS1 byte is int8; ROS2 byte is an octet (u8). char is u8 in both.
        let byte = if dialect == Dialect::Ros1 {
            Value::I8(-2)
        } else {
            Value::U8(0xfe)
        };
        let expected = [
            Value::Bool(true),
            byte,
            Value::U8(b'A'),
            Value::I8(-7),
            Value::U8(250),
            Value::I16(-30000),
            Value::U16(60000),
            Value::I32(-2_000_000_000),
            Value::U32(4_000_000_000),
            Value::I64(i64::MIN),
            Value::U64(u64::MAX),
            Value::F32(1.125),
            Value::F64(-2.75),
            Value::String(Cow::Borrowed("héllo")),
        ];
        for (got, want) in vals.iter().zip(expected.iter()) {
            assert_eq!(*got, want, "{dialect:?} {enc:?}");
        }
        assert_eq!(vals.len(), expected.len());
        // 64-bit integers are exact in JSON.
        let j = serde_json::to_string(&v).unwrap_or_default();
        assert!(j.contains("\"u64\":18446744073709551615"), "{j}");
        assert!(j.contains("\"i64\":-9223372036854775808"), "{j}");
        assert!(j.contains("\"f32\":1.125"), "{j}");
        assert!(j.starts_with("{\"b\":true,"), "{j}");
    }
}

const ALIGN: &str = "uint8 a\nfloat64 b\nstring c\nint16[] d\n";

#[test]
fn cdr_alignment_le_be_and_ros1_packing() {
    let s = schema("t/Align", ALIGN, Dialect::Ros2);
    let b = 2.5f64;
    let le = [
        hex("00010000 07 00000000000000"),
        b.to_le_bytes().to_vec(),
        hex("03000000 6869 00 00 02000000 0100 ffff"),
    ]
    .concat();
    let be = [
        hex("00000000 07 00000000000000"),
        b.to_be_bytes().to_vec(),
        hex("00000003 6869 00 00 00000002 0001 ffff"),
    ]
    .concat();
    // The test writer agrees with the literal bytes.
    let mut w = Writer::cdr_le();
    assert_eq!(w.u8(7).f64(b).str("hi").u32(2).i16(1).i16(-1).done(), le);
    for payload in [&le, &be] {
        let v = decode(&s, payload, WireEncoding::Cdr);
        assert_eq!(json(&v), json!({"a": 7, "b": 2.5, "c": "hi", "d": [1, -1]}));
        assert_eq!(v.field("d"), Some(&Value::I16Array(vec![1, -1])));
    }
    let ros1 = [
        hex("07"),
        b.to_le_bytes().to_vec(),
        hex("02000000 6869 02000000 0100 ffff"),
    ]
    .concat();
    let s1 = schema("t/Align", ALIGN, Dialect::Ros1);
    let (v, used) = s1
        .decode_prefix(&ros1, WireEncoding::Ros1)
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(used, ros1.len());
    assert_eq!(json(&v), json!({"a": 7, "b": 2.5, "c": "hi", "d": [1, -1]}));
}

#[test]
fn empty_sequences_do_not_align() {
    // As rosidl writers and rosbags do: no padding for a sequence without elements.
    let s = schema("t/E", "float64[] a\nuint8 b\n", Dialect::Ros2);
    let payload = hex("00010000 00000000 09");
    let (v, used) = s
        .decode_prefix(&payload, WireEncoding::Cdr)
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(json(&v), json!({"a": [], "b": 9}));
    assert_eq!(used, 9);
    // With one element, the elements align to 8.
    let payload = [
        hex("00010000 01000000 00000000"),
        1.0f64.to_le_bytes().to_vec(),
        hex("09"),
    ]
    .concat();
    assert_eq!(
        json(&decode(&s, &payload, WireEncoding::Cdr)),
        json!({"a": [1.0], "b": 9})
    );
}

const NESTED: &str = "Item[] items\nuint8 tail\n\
                      ================================================================================\n\
                      MSG: t/Item\nuint8 id\nfloat64 v\nstring[] tags\n";

#[test]
fn nested_arrays_of_structs() {
    for be in [false, true] {
        let s = schema("t/Nested", NESTED, Dialect::Ros2);
        let mut w = Writer::cdr(be);
        w.u32(2);
        w.u8(1).f64(0.5).u32(2).str("a").str("bc");
        w.u8(2).f64(-0.5).u32(0);
        w.u8(42);
        let payload = w.done();
        let v = decode(&s, &payload, WireEncoding::Cdr);
        assert_eq!(
            json(&v),
            json!({"items": [{"id": 1, "v": 0.5, "tags": ["a", "bc"]},
                             {"id": 2, "v": -0.5, "tags": []}], "tail": 42})
        );
        assert_eq!(str_at(&v, "items[0].tags[1]"), "bc");
        assert_eq!(f64_at(&v, "items[1].v"), -0.5);
        assert_eq!(v.path("items").and_then(|a| a.len()), Some(2));
    }
    let s = schema("t/Nested", NESTED, Dialect::Ros1);
    let mut w = Writer::ros1();
    w.u32(1).u8(3).f64(1.5).u32(1).str("x").u8(7);
    let payload = w.done();
    assert_eq!(
        json(&decode(&s, &payload, WireEncoding::Ros1)),
        json!({"items": [{"id": 3, "v": 1.5, "tags": ["x"]}], "tail": 7})
    );
}

#[test]
fn empty_messages() {
    let s = schema("std_msgs/msg/Empty", "", Dialect::Ros2);
    for payload in [
        hex("00010000 00"),
        hex("00010000"),
        hex("00000000 00 000000"),
    ] {
        let v = decode(&s, &payload, WireEncoding::Cdr);
        assert_eq!(json(&v), json!({}));
        assert_eq!(v.as_message().map(|m| m.is_empty()), Some(true));
    }
    assert_eq!(json(&decode(&s, &[], WireEncoding::Ros1)), json!({}));
    // Nested: one dummy byte in CDR, nothing in ROS1.
    let text = "std_msgs/Empty e\nint32 x\nstd_msgs/Empty[] es\n\
                ================================================================================\n\
                MSG: std_msgs/Empty\n";
    let s = schema("t/HasEmpty", text, Dialect::Ros2);
    let payload = hex("00010000 00 000000 05000000 02000000 00 00");
    assert_eq!(
        json(&decode(&s, &payload, WireEncoding::Cdr)),
        json!({"e": {}, "x": 5, "es": [{}, {}]})
    );
    let s = schema("t/HasEmpty", text, Dialect::Ros1);
    let payload = hex("05000000 03000000");
    assert_eq!(
        json(&decode(&s, &payload, WireEncoding::Ros1)),
        json!({"e": {}, "x": 5, "es": [{}, {}, {}]})
    );
}

#[test]
fn fixed_arrays_of_strings_and_bools() {
    let text = "uint8 pad\nstring[3] names\nbool[3] flags\nbool[] more\nint32 after\n";
    for be in [false, true] {
        let s = schema("t/F", text, Dialect::Ros2);
        let mut w = Writer::cdr(be);
        w.u8(1).str("ab").str("").str("cde");
        w.bool(true).bool(false).bool(true);
        w.u32(2).bool(false).bool(true);
        w.i32(-9);
        let payload = w.done();
        let v = decode(&s, &payload, WireEncoding::Cdr);
        assert_eq!(
            json(&v),
            json!({"pad": 1, "names": ["ab", "", "cde"], "flags": [true, false, true],
                   "more": [false, true], "after": -9})
        );
        assert_eq!(
            v.field("flags"),
            Some(&Value::BoolArray(vec![true, false, true]))
        );
    }
    let s = schema("t/F", text, Dialect::Ros1);
    let mut w = Writer::ros1();
    w.u8(1)
        .str("ab")
        .str("")
        .str("cde")
        .bool(true)
        .bool(false)
        .bool(true);
    w.u32(0).i32(3);
    let payload = w.done();
    assert_eq!(
        json(&decode(&s, &payload, WireEncoding::Ros1)),
        json!({"pad": 1, "names": ["ab", "", "cde"], "flags": [true, false, true],
               "more": [], "after": 3})
    );
}

#[test]
fn byte_arrays_are_borrowed_and_base64() {
    let text = "uint8[] data\nuint8[4] fixed\nchar[] c\nbyte[] b\nint8[] i\nbyte one\n";
    let mut w = Writer::ros1();
    w.u32(5)
        .bytes(b"hello")
        .bytes(&[0, 1, 2, 255])
        .u32(2)
        .bytes(b"hi")
        .u32(1)
        .u8(0x80);
    w.u32(2).i8(-1).i8(5).u8(0xff);
    let payload = w.done();
    let s = schema("t/B", text, Dialect::Ros1);
    let v = decode(&s, &payload, WireEncoding::Ros1);
    let data = v
        .field("data")
        .and_then(|d| d.as_bytes())
        .unwrap_or_default();
    assert_eq!(data, b"hello");
    // Zero-copy: the slice points into the payload.
    let range = payload.as_ptr_range();
    assert!(range.contains(&data.as_ptr()));
    assert_eq!(
        json(&v),
        json!({"data": {"base64": "aGVsbG8="}, "fixed": {"base64": "AAEC/w=="},
               "c": {"base64": "aGk="}, "b": {"base64": "gA=="}, "i": [-1, 5], "one": -1})
    );
    assert_eq!(v.path("fixed[3]").and_then(|x| x.as_f64()), Some(255.0));
    assert_eq!(
        v.path("data").and_then(|x| x.as_f64_vec()),
        Some(vec![104.0, 101.0, 108.0, 108.0, 111.0])
    );
    assert_eq!(v.path("i").and_then(|x| x.len()), Some(2));
}

#[test]
fn ros1_time_and_duration() {
    let s = schema("t/T", "time t\nduration d\ntime[] ts\n", Dialect::Ros1);
    let mut w = Writer::ros1();
    w.u32(1_700_000_000)
        .u32(123_456_789)
        .i32(-2)
        .i32(500_000_000)
        .u32(1)
        .u32(5)
        .u32(6);
    let payload = w.done();
    let v = decode(&s, &payload, WireEncoding::Ros1);
    assert_eq!(
        v.field("t"),
        Some(&Value::Time {
            sec: 1_700_000_000,
            nsec: 123_456_789
        })
    );
    assert_eq!(
        v.field("d"),
        Some(&Value::Duration {
            sec: -2,
            nsec: 500_000_000
        })
    );
    assert_eq!(
        json(&v),
        json!({"t": {"sec": 1_700_000_000u32, "nsec": 123_456_789},
               "d": {"sec": -2, "nsec": 500_000_000}, "ts": [{"sec": 5, "nsec": 6}]})
    );
    assert_eq!(v.path("t.nsec").and_then(|x| x.as_u64()), Some(123_456_789));
    assert_eq!(v.path("ts[0].sec").and_then(|x| x.as_u64()), Some(5));
    assert_eq!(v.path("ts[0].sec.x"), None);
    assert_eq!(f64_at(&v, "d"), -1.5);
}

#[test]
fn non_finite_floats_are_null() {
    let s = schema("t/N", "float64 a\nfloat32[] b\n", Dialect::Ros1);
    let mut w = Writer::ros1();
    w.f64(f64::NAN).u32(2).f32(f32::INFINITY).f32(0.1);
    let payload = w.done();
    let j = serde_json::to_string(&decode(&s, &payload, WireEncoding::Ros1)).unwrap_or_default();
    assert_eq!(j, r#"{"a":null,"b":[null,0.1]}"#);
}

#[test]
fn strings_lossy_terminator_and_zero_length() {
    let s = schema(
        "t/S",
        "string a\nstring b\nstring c\nstring d\n",
        Dialect::Ros2,
    );
    // a: zero length; b: no NUL terminator; c: invalid UTF-8; d: valid.
    let payload = hex("00010000 00000000 02000000 6869 0000 03000000 ff6100 00 03000000 6f6b00");
    let v = decode(&s, &payload, WireEncoding::Cdr);
    assert_eq!(
        json(&v),
        json!({"a": "", "b": "hi", "c": "\u{fffd}a", "d": "ok"})
    );
    assert!(matches!(v.field("c"), Some(Value::String(Cow::Owned(_)))));
    assert!(matches!(
        v.field("d"),
        Some(Value::String(Cow::Borrowed(_)))
    ));
}

#[test]
fn wstring_both_unit_widths() {
    let s = schema("t/W", "wstring w\nuint16 after\n", Dialect::Ros2);
    // 4-byte units (Fast-CDR 1.x, CycloneDDS): "hé" then u16 at rel 12.
    let le4 = hex("00010000 02000000 68000000 e9000000 3412");
    let be4 = hex("00000000 00000002 00000068 000000e9 1234");
    // 2-byte units (Fast-CDR 2.x): "hé" then u16 at rel 8.
    let le2 = hex("00010000 02000000 6800 e900 3412");
    let be2 = hex("00000000 00000002 0068 00e9 1234");
    for p in [le4, be4, le2, be2] {
        let v = decode(&s, &p, WireEncoding::Cdr);
        assert_eq!(json(&v), json!({"w": "hé", "after": 0x1234}), "{p:02x?}");
    }
    // A surrogate pair survives.
    let pair = hex("00010000 02000000 3dd8 00de 0100");
    assert_eq!(
        str_at(&decode(&s, &pair, WireEncoding::Cdr), "w"),
        "\u{1f600}"
    );
    // wstring has no ROS1 encoding.
    assert!(matches!(
        s.decode(&hex("00000000"), WireEncoding::Ros1),
        Err(DecodeError::Unsupported(_))
    ));
}

#[test]
fn encapsulations() {
    let s = schema("t/X", "int32 x\n", Dialect::Ros2);
    for (hdr, name) in [
        ("0002", "PL_CDR_BE"),
        ("0003", "PL_CDR_LE"),
        ("0006", "CDR2_BE (XCDR2)"),
        ("0007", "CDR2_LE (XCDR2)"),
        ("0009", "PL_CDR2_LE (XCDR2)"),
        ("000b", "D_CDR2_LE (XCDR2)"),
        ("1234", "unknown"),
    ] {
        let p = hex(&format!("{hdr}0000 01000000"));
        match s.decode(&p, WireEncoding::Cdr) {
            Err(DecodeError::UnsupportedEncapsulation { name: n, kind }) => {
                assert_eq!(n, name);
                assert_eq!(kind, u16::from_str_radix(hdr, 16).unwrap_or(0));
            }
            other => panic!("{hdr}: {other:?}"),
        }
    }
    assert!(matches!(
        s.decode(&hex("0001"), WireEncoding::Cdr),
        Err(DecodeError::Truncated {
            offset: 0,
            needed: 4,
            available: 2,
            ..
        })
    ));
    // Options bytes are ignored; trailing padding is fine.
    let p = hex("00010003 2a000000 000000");
    let v = decode(&s, &p, WireEncoding::Cdr);
    assert_eq!(json(&v), json!({"x": 42}));
}

#[test]
fn errors_name_path_and_offset() {
    let text = "geometry_msgs/Pose pose\nstring[] names\n\
                ================================================================================\n\
                MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\n\
                ================================================================================\n\
                MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\n";
    let s = schema("t/P", text, Dialect::Ros2);
    // Payload ends inside pose.position.y.
    let payload = [hex("00010000"), 1.0f64.to_le_bytes().to_vec(), hex("0000")].concat();
    match s.decode(&payload, WireEncoding::Cdr) {
        Err(e @ DecodeError::Truncated { .. }) => {
            assert_eq!(
                e,
                DecodeError::Truncated {
                    path: "pose.position.y".into(),
                    offset: 12,
                    needed: 8,
                    available: 2
                }
            );
            assert!(e.to_string().contains("pose.position.y"), "{e}");
        }
        other => panic!("{other:?}"),
    }
    // names[3] has a length running past the end.
    let mut w = Writer::cdr_le();
    w.f64(1.0)
        .f64(2.0)
        .u32(4)
        .str("a")
        .str("b")
        .str("c")
        .u32(1000)
        .bytes(b"xy");
    let payload = w.done();
    match s.decode(&payload, WireEncoding::Cdr) {
        Err(DecodeError::LengthTooLarge {
            path,
            length,
            offset,
            available,
            ..
        }) => {
            assert_eq!(path, "names[3]");
            assert_eq!(length, 1000);
            assert_eq!(offset, payload.len() - 2);
            assert_eq!(available, 2);
        }
        other => panic!("{other:?}"),
    }
    // A count that cannot fit is refused before allocating.
    let mut w = Writer::cdr_le();
    w.f64(1.0).f64(2.0).u32(u32::MAX);
    let payload = w.done();
    match s.decode(&payload, WireEncoding::Cdr) {
        Err(DecodeError::LengthTooLarge {
            path,
            length,
            needed,
            ..
        }) => {
            assert_eq!(path, "names");
            assert_eq!(length, u64::from(u32::MAX));
            assert_eq!(needed, u64::from(u32::MAX) * 4);
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn trailing_bytes_are_allowed() {
    let s = schema("t/X", "int32 x\n", Dialect::Ros1);
    let p = hex("2a000000 deadbeef");
    let (v, used) = s
        .decode_prefix(&p, WireEncoding::Ros1)
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!((json(&v), used), (json!({"x": 42}), 4));
}

#[test]
fn accessors() {
    let text = "float64[] position\nfloat32[2] f\nint32[] ints\nuint64 big\nbool ok\nstring name\nsub/Sub[] subs\n\
                ================================================================================\n\
                MSG: sub/Sub\nint16 k\n";
    let s = schema("t/Acc", text, Dialect::Ros1);
    let mut w = Writer::ros1();
    w.u32(3)
        .f64(0.5)
        .f64(1.5)
        .f64(2.5)
        .f32(1.0)
        .f32(2.0)
        .u32(2)
        .i32(-1)
        .i32(7);
    w.u64(1 << 60).bool(true).str("joint").u32(2).i16(4).i16(-4);
    let payload = w.done();
    let v = decode(&s, &payload, WireEncoding::Ros1);
    assert_eq!(v.path("position[1]").and_then(|x| x.as_f64()), Some(1.5));
    assert_eq!(v.path("position[3]"), None);
    assert_eq!(
        v.path("position").and_then(|x| x.as_f64_vec()),
        Some(vec![0.5, 1.5, 2.5])
    );
    assert_eq!(
        v.path("f").and_then(|x| x.as_f64_vec()),
        Some(vec![1.0, 2.0])
    );
    assert_eq!(
        v.path("ints[0]").map(|x| x.into_owned()),
        Some(Value::I32(-1))
    );
    assert_eq!(v.path("big").and_then(|x| x.as_u64()), Some(1 << 60));
    assert_eq!(v.path("big").and_then(|x| x.as_i64()), Some(1 << 60));
    assert_eq!(v.path("ok").and_then(|x| x.as_bool()), Some(true));
    assert_eq!(v.path("ok").and_then(|x| x.as_f64()), Some(1.0));
    assert_eq!(
        v.path("name").and_then(|x| x.as_str().map(str::len)),
        Some(5)
    );
    assert_eq!(v.path("subs[1].k").and_then(|x| x.as_i64()), Some(-4));
    assert_eq!(v.path("subs").and_then(|x| x.as_f64_vec()), None);
    assert_eq!(
        v.path("subs").and_then(|x| x.as_array().map(<[_]>::len)),
        Some(2)
    );
    assert_eq!(v.path("position[0].x"), None);
    assert_eq!(v.path("nope"), None);
    assert_eq!(v.path("name[0]"), None);
    assert_eq!(v.path("").map(|x| x.is_array()), Some(false));
    assert_eq!(v.field("ints").and_then(|x| x.is_empty()), Some(false));
    let names: Vec<&str> = v
        .as_message()
        .map(|m| m.fields().map(|(n, _)| n).collect())
        .unwrap_or_default();
    assert_eq!(
        names,
        ["position", "f", "ints", "big", "ok", "name", "subs"]
    );
}

#[test]
fn shared_across_threads() {
    fn send_sync<T: Send + Sync>() {}
    send_sync::<crate::Schema>();
    send_sync::<Value<'static>>();
    send_sync::<crate::MsgPath>();
}
