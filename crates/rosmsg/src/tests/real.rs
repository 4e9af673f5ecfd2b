//! Real ROS definitions (full text, comments and all, as logs embed them) and recorded
//! payloads, checked field by field.

use serde_json::json;

use super::util::{decode, hex, json, schema, str_at, Writer};
use super::vectors;
use crate::{Dialect, Value, WireEncoding};

const SEP: &str =
    "================================================================================";

const JOINT_STATE_MSG: &str = "\
# This is a message that holds data to describe the state of a set of torque controlled joints.
#
# The state of each joint (revolute or prismatic) is defined by:
#  * the position of the joint (rad or m),
#  * the velocity of the joint (rad/s or m/s) and
#  * the effort that is applied in the joint (Nm or N).
#
# Each joint is uniquely identified by its name
# The header specifies the time at which the joint states were recorded. All the joint states
# in one message have to be recorded at the same time.
#
# This message consists of a multiple arrays, one for each part of the joint state.
# The goal is to make each of the fields optional. When e.g. your joints have no
# effort associated with them, you can leave the effort array empty.
#
# All arrays in this message should have the same size, or be empty.
# This is the only way to uniquely associate the joint name with the correct
# states.
";

const HEADER2: &str = "\
# Standard metadata for higher-level stamped data types.
# This is generally used to communicate timestamped data
# in a particular coordinate frame.

# Two-integer timestamp that is expressed as seconds and nanoseconds.
builtin_interfaces/Time stamp

# Transform frame with which this data is associated.
string frame_id
";

const TIME2: &str = "\
# This message communicates ROS Time defined here:
# https://design.ros2.org/articles/clock_and_time.html

# The seconds component, valid over all int32 values.
int32 sec

# The nanoseconds component, valid in the range [0, 1e9), to be added to the seconds component.
# e.g.
# The time -1.7 seconds is represented as {sec: -2, nanosec: 3e8}
# The time 1.7 seconds is represented as {sec: 1, nanosec: 7e8}
uint32 nanosec
";

const HEADER1: &str = "\
# Standard metadata for higher-level stamped data types.
# This is generally used to communicate timestamped data 
# in a particular coordinate frame.
# 
# sequence ID: consecutively increasing ID 
uint32 seq
#Two-integer timestamp that is expressed as:
# * stamp.sec: seconds (stamp_secs) since epoch (in Python the variable is called 'secs')
# * stamp.nsec: nanoseconds since stamp_secs (in Python the variable is called 'nsecs')
# time-handling sugar is provided by the client library
time stamp
#Frame this data is associated with
# 0: no frame
# 1: global frame
string frame_id
";

/// sensor_msgs/msg/JointState as the MCAP ros2 profile embeds it.
pub fn joint_state_ros2() -> String {
    format!(
        "{JOINT_STATE_MSG}\nstd_msgs/Header header\n\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n\
         \n{SEP}\nMSG: std_msgs/Header\n{HEADER2}\n{SEP}\nMSG: builtin_interfaces/Time\n{TIME2}"
    )
}

/// sensor_msgs/JointState as a ROS1 bag connection header carries it.
pub fn joint_state_ros1() -> String {
    format!(
        "{JOINT_STATE_MSG}\nHeader header\n\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n\
         \n{SEP}\nMSG: std_msgs/Header\n{HEADER1}"
    )
}

fn image_ros2() -> String {
    format!(
        "# This message contains an uncompressed image
# (0, 0) is at top-left corner of image

std_msgs/Header header # Header timestamp should be acquisition time of image
                             # Header frame_id should be optical frame of camera
                             # origin of frame should be optical center of cameara
                             # +x should point to the right in the image
                             # +y should point down in the image
                             # +z should point into to plane of the image
                             # If the frame_id here and the frame_id of the CameraInfo
                             # message associated with the image conflict
                             # the behavior is undefined

uint32 height                # image height, that is, number of rows
uint32 width                 # image width, that is, number of columns

# The legal values for encoding are in file include/sensor_msgs/image_encodings.hpp
# If you want to standardize a new string format, join
# ros-users@lists.ros.org and send an email proposing a new encoding.

string encoding       # Encoding of pixels -- channel meaning, ordering, size
                      # taken from the list of strings in include/sensor_msgs/image_encodings.hpp

uint8 is_bigendian    # is this data bigendian?
uint32 step           # Full row length in bytes
uint8[] data          # actual matrix data, size is (step * rows)

{SEP}\nMSG: std_msgs/Header\n{HEADER2}\n{SEP}\nMSG: builtin_interfaces/Time\n{TIME2}"
    )
}

/// tf2_msgs/TFMessage, ros1msg, as the mcap crate's sample file carries it.
fn tf_message_ros1() -> String {
    format!(
        "geometry_msgs/TransformStamped[] transforms\n\n{SEP}\nMSG: geometry_msgs/TransformStamped\n\
# This expresses a transform from coordinate frame header.frame_id
# to the coordinate frame child_frame_id
#
# This message is mostly used by the 
# <a href=\"http://www.ros.org/wiki/tf\">tf</a> package. 
# See its documentation for more information.

Header header
string child_frame_id # the frame id of the child frame
Transform transform

{SEP}\nMSG: std_msgs/Header\n{HEADER1}\n{SEP}\nMSG: geometry_msgs/Transform
# This represents the transform between two coordinate frames in free space.

Vector3 translation
Quaternion rotation

{SEP}\nMSG: geometry_msgs/Vector3
# This represents a vector in free space. 
# It is only meant to represent a direction. Therefore, it does not
# make sense to apply a translation to it (e.g., when applying a 
# generic rigid transformation to a Vector3, tf2 will only apply the
# rotation). If you want your data to be translatable too, use the
# geometry_msgs/Point message instead.

float64 x
float64 y
float64 z
{SEP}\nMSG: geometry_msgs/Quaternion
# This represents an orientation in free space in quaternion form.

float64 x
float64 y
float64 z
float64 w
"
    )
}

fn tf_message_ros2() -> String {
    format!(
        "geometry_msgs/TransformStamped[] transforms\n{SEP}\nMSG: geometry_msgs/TransformStamped\n\
         std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform\n\
         {SEP}\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n\
         {SEP}\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n\
         {SEP}\nMSG: geometry_msgs/Transform\ngeometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n\
         {SEP}\nMSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n\
         {SEP}\nMSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"
    )
}

pub const JOINTS: [&str; 7] = [
    "shoulder_pan",
    "shoulder_lift",
    "elbow",
    "wrist_1",
    "wrist_2",
    "wrist_3",
    "gripper",
];

/// A 7-joint JointState in CDR (either byte order).
pub fn joint_state_cdr(be: bool) -> Vec<u8> {
    let mut w = Writer::cdr(be);
    w.i32(1_700_000_123).u32(456_789_000).str("base_link");
    w.u32(7);
    for n in JOINTS {
        w.str(n);
    }
    for arr in 0..3 {
        w.u32(7);
        for j in 0..7 {
            w.f64(f64::from(arr * 10 + j) + 0.25);
        }
    }
    w.done()
}

fn check_joint_state(v: &Value<'_>, ros1: bool) {
    if ros1 {
        assert_eq!(v.path("header.seq").and_then(|x| x.as_u64()), Some(99));
        assert_eq!(
            v.path("header.stamp").map(|x| x.into_owned()),
            Some(Value::Time {
                sec: 1_700_000_123,
                nsec: 456_789_000
            })
        );
    } else {
        assert_eq!(
            v.path("header.stamp.sec").map(|x| x.into_owned()),
            Some(Value::I32(1_700_000_123))
        );
        assert_eq!(
            v.path("header.stamp.nanosec").map(|x| x.into_owned()),
            Some(Value::U32(456_789_000))
        );
    }
    assert_eq!(str_at(v, "header.frame_id"), "base_link");
    let names: Vec<&str> = v
        .field("name")
        .and_then(|n| n.as_array())
        .map(|a| a.iter().filter_map(|x| x.as_str()).collect())
        .unwrap_or_default();
    assert_eq!(names, JOINTS);
    for (k, field) in ["position", "velocity", "effort"].into_iter().enumerate() {
        let want: Vec<f64> = (0..7).map(|j| (k * 10 + j) as f64 + 0.25).collect();
        assert_eq!(
            v.field(field),
            Some(&Value::F64Array(want.clone())),
            "{field}"
        );
        assert_eq!(
            v.path(&format!("{field}[6]")).and_then(|x| x.as_f64()),
            Some(want[6])
        );
    }
}

#[test]
fn joint_state_ros2_full_text() {
    let s = schema(
        "sensor_msgs/msg/JointState",
        &joint_state_ros2(),
        Dialect::Ros2,
    );
    let names: Vec<&str> = s.types().iter().map(|t| t.name()).collect();
    assert_eq!(
        names,
        [
            "sensor_msgs/JointState",
            "std_msgs/Header",
            "builtin_interfaces/Time"
        ]
    );
    for be in [false, true] {
        let payload = joint_state_cdr(be);
        let (v, used) = s
            .decode_prefix(&payload, WireEncoding::Cdr)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(used, payload.len());
        check_joint_state(&v, false);
    }
    // Recorded by rosbags (rosbags-rs sample bag), values as rosbags reads them.
    let recorded = hex(
        "00010000fc6e4468002b872b0b000000746573745f6672616d65000003000000070000006a6f696e74310000\
         070000006a6f696e74320000070000006a6f696e7433000003000000000000009a9999999999b93f9a9999999999\
         c93f333333333333d33f03000000000000007b14ae47e17a843f7b14ae47e17a943fb81e85eb51b89e3f03000000\
         00000000000000000000f03f00000000000000400000000000000840",
    );
    assert_eq!(
        json(&decode(&s, &recorded, WireEncoding::Cdr)),
        json!({"header": {"stamp": {"sec": 1749315324, "nanosec": 730278656}, "frame_id": "test_frame"},
               "name": ["joint1", "joint2", "joint3"], "position": [0.1, 0.2, 0.3],
               "velocity": [0.01, 0.02, 0.03], "effort": [1.0, 2.0, 3.0]})
    );
}

#[test]
fn joint_state_ros1_full_text() {
    let s = schema("sensor_msgs/JointState", &joint_state_ros1(), Dialect::Ros1);
    assert_eq!(s.get("std_msgs/Header").map(|t| t.fields().len()), Some(3));
    let mut w = Writer::ros1();
    w.u32(99)
        .u32(1_700_000_123)
        .u32(456_789_000)
        .str("base_link")
        .u32(7);
    for n in JOINTS {
        w.str(n);
    }
    for arr in 0..3 {
        w.u32(7);
        for j in 0..7 {
            w.f64(f64::from(arr * 10 + j) + 0.25);
        }
    }
    let payload = w.done();
    let (v, used) = s
        .decode_prefix(&payload, WireEncoding::Ros1)
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(used, payload.len());
    check_joint_state(&v, true);
    let j = json(&v);
    assert_eq!(
        j["header"]["stamp"],
        json!({"sec": 1_700_000_123, "nsec": 456_789_000})
    );
}

#[test]
fn image_ros2_full_text_zero_copy() {
    let s = schema("sensor_msgs/msg/Image", &image_ros2(), Dialect::Ros2);
    let (h, wd) = (480u32, 640u32);
    let pixels: Vec<u8> = (0..(h * wd * 3)).map(|i| (i % 251) as u8).collect();
    for be in [false, true] {
        let mut w = Writer::cdr(be);
        w.i32(10)
            .u32(20)
            .str("camera")
            .u32(h)
            .u32(wd)
            .str("rgb8")
            .u8(0)
            .u32(wd * 3);
        w.u32(pixels.len() as u32).bytes(&pixels);
        let payload = w.done();
        let v = decode(&s, &payload, WireEncoding::Cdr);
        assert_eq!(v.path("height").and_then(|x| x.as_u64()), Some(480));
        assert_eq!(v.path("width").and_then(|x| x.as_u64()), Some(640));
        assert_eq!(str_at(&v, "encoding"), "rgb8");
        assert_eq!(
            v.path("is_bigendian").map(|x| x.into_owned()),
            Some(Value::U8(0))
        );
        assert_eq!(v.path("step").and_then(|x| x.as_u64()), Some(1920));
        assert_eq!(str_at(&v, "header.frame_id"), "camera");
        let data = v
            .field("data")
            .and_then(|d| d.as_bytes())
            .unwrap_or_default();
        assert_eq!(data, &pixels[..]);
        // Borrowed from the payload, not copied.
        assert_eq!(
            data.as_ptr(),
            payload[payload.len() - pixels.len()..].as_ptr()
        );
        let j = serde_json::to_string(&v).unwrap_or_default();
        assert!(
            j.contains(r#""data":{"base64":"AAECAwQF"#),
            "{}",
            &j[..200.min(j.len())]
        );
    }
    let recorded = hex(
        "00010000fc6e44680058512b0b000000746573745f6672616d650000e001000080020000050000007267623800\
         000000800700001e000000ff0000ff0000ff0000ff0000ff0000ff0000ff0000ff0000ff0000ff0000",
    );
    assert_eq!(
        json(&decode(&s, &recorded, WireEncoding::Cdr)),
        json!({"header": {"stamp": {"sec": 1749315324, "nanosec": 726751232}, "frame_id": "test_frame"},
               "height": 480, "width": 640, "encoding": "rgb8", "is_bigendian": 0, "step": 1920,
               "data": {"base64": "/wAA/wAA/wAA/wAA/wAA/wAA/wAA/wAA/wAA/wAA"}})
    );
}

#[test]
fn tf_message_ros1_and_ros2() {
    let s = schema("tf2_msgs/TFMessage", &tf_message_ros1(), Dialect::Ros1);
    assert_eq!(s.types().len(), 6);
    // Recorded (mcap crate sample, ros1 profile), values as rosbags reads them.
    let recorded = hex(
        "0100000000000000cce0d158f08cf90609000000626173655f6c696e6b050000007261646172ae47e17a14ae0e40\
         00000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000\
         f03f",
    );
    let (v, used) = s
        .decode_prefix(&recorded, WireEncoding::Ros1)
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(used, recorded.len());
    assert_eq!(
        json(&v),
        json!({"transforms": [{"header": {"seq": 0, "stamp": {"sec": 1490149580, "nsec": 117017840},
               "frame_id": "base_link"}, "child_frame_id": "radar",
               "transform": {"translation": {"x": 3.835, "y": 0.0, "z": 0.0},
                             "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}]})
    );
    // Hand-built, two transforms.
    let mut w = Writer::ros1();
    w.u32(2);
    for (i, child) in ["a", "bb"].iter().enumerate() {
        let i = i as u32;
        w.u32(i).u32(100 + i).u32(200 + i).str("world").str(child);
        w.f64(1.0)
            .f64(2.0)
            .f64(f64::from(i))
            .f64(0.0)
            .f64(0.0)
            .f64(0.5)
            .f64(0.5);
    }
    let payload = w.done();
    let v = decode(&s, &payload, WireEncoding::Ros1);
    assert_eq!(str_at(&v, "transforms[1].child_frame_id"), "bb");
    assert_eq!(
        v.path("transforms[1].header.stamp.sec")
            .and_then(|x| x.as_u64()),
        Some(101)
    );
    assert_eq!(
        v.path("transforms[1].transform.translation.z")
            .and_then(|x| x.as_f64()),
        Some(1.0)
    );
    assert_eq!(
        v.path("transforms[0].transform.rotation.w")
            .and_then(|x| x.as_f64()),
        Some(0.5)
    );

    let s = schema("tf2_msgs/msg/TFMessage", &tf_message_ros2(), Dialect::Ros2);
    let recorded = hex(
        "0001000001000000fc6e446800d0ee2e0b000000746573745f6672616d6500000c0000006368696c645f6672616d\
         650000000000000000000000f03f00000000000000400000000000000840000000000000000000000000000000000\
         000000000000000000000000000f03f",
    );
    assert_eq!(
        json(&decode(&s, &recorded, WireEncoding::Cdr)),
        json!({"transforms": [{"header": {"stamp": {"sec": 1749315324, "nanosec": 787402752},
               "frame_id": "test_frame"}, "child_frame_id": "child_frame",
               "transform": {"translation": {"x": 1.0, "y": 2.0, "z": 3.0},
                             "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}]})
    );
}

fn parse_json(s: &str) -> serde_json::Value {
    serde_json::from_str(s).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn test_msgs_cdr_edge_cases() {
    let s = schema(
        "test_msgs/msg/BasicTypes",
        vectors::BASIC_DEF,
        Dialect::Ros2,
    );
    let p = hex(vectors::BASIC_PAYLOAD);
    let v = decode(&s, &p, WireEncoding::Cdr);
    assert_eq!(json(&v), parse_json(vectors::BASIC_EXPECTED));
    assert_eq!(v.field("int32_value"), Some(&Value::I32(123)));

    let s = schema("test_msgs/msg/Arrays", vectors::ARRAYS_DEF, Dialect::Ros2);
    // Constants-only type: an empty struct (one dummy byte each on the wire).
    let constants = s
        .get("test_msgs/Constants")
        .unwrap_or_else(|| panic!("no Constants"));
    assert!(constants.fields().is_empty());
    assert_eq!(constants.constants().len(), 13);
    assert_eq!(
        s.get("test_msgs/Defaults")
            .and_then(|t| t.field("int8_value"))
            .and_then(|f| f.default.clone()),
        Some("-50".to_owned())
    );
    let payload = hex(&vectors::ARRAYS_PAYLOAD.concat());
    assert_eq!(payload.len(), 696);
    let (v, used) = s
        .decode_prefix(&payload, WireEncoding::Cdr)
        .unwrap_or_else(|e| panic!("{e}"));
    // Only CDR end padding may remain.
    assert!(payload.len() - used < 4, "{used} of {}", payload.len());
    let got = json(&v);
    let want = parse_json(vectors::ARRAYS_EXPECTED);
    if got != want {
        let (g, w) = (got.as_object(), want.as_object());
        for (k, wv) in w.into_iter().flatten() {
            assert_eq!(g.and_then(|g| g.get(k)), Some(wv), "field {k}");
        }
    }
    assert_eq!(got, want);
    assert_eq!(
        v.path("string_values_default[2]")
            .and_then(|x| x.as_str().map(str::to_owned)),
        Some("min value".into())
    );
    assert_eq!(
        v.path("uint64_values_default[2]").and_then(|x| x.as_u64()),
        Some(u64::MAX)
    );
    assert_eq!(
        v.path("int64_values_default[2]").and_then(|x| x.as_i64()),
        Some(i64::MIN)
    );
    assert_eq!(
        v.path("alignment_check").map(|x| x.into_owned()),
        Some(Value::I32(0))
    );
}
