//! Definition parsing and resolution.

use std::collections::HashMap;

use quovla_testkit::TempDir;

use super::util::schema;
use crate::{
    ArrayKind, DefinitionError, Dialect, FieldType, MsgPath, PathError, PathType, Primitive, Schema,
};

const SEP: &str =
    "================================================================================";

/// ROS1 geometry_msgs/PoseStamped as a ROS1 bag connection header carries it.
fn ros1_pose_stamped() -> String {
    format!(
        "# A Pose with reference coordinate frame and timestamp\n\
         Header header\n\
         Pose pose\n\
         \n\
         {SEP}\n\
         MSG: std_msgs/Header\n\
         # Standard metadata for higher-level stamped data types.\n\
         uint32 seq\n\
         #Two-integer timestamp that is expressed as:\n\
         time stamp\n\
         string frame_id\n\
         \n\
         {SEP}\n\
         MSG: geometry_msgs/Pose\n\
         # A representation of pose in free space\n\
         Point position\n\
         Quaternion orientation\n\
         \n\
         {SEP}\n\
         MSG: geometry_msgs/Point\n\
         float64 x\n\
         float64 y\n\
         float64 z\n\
         \n\
         {SEP}\n\
         MSG: geometry_msgs/Quaternion\n\
         float64 x\n\
         float64 y\n\
         float64 z\n\
         float64 w\n"
    )
}

fn field_type_name(s: &Schema, ty: &str, field: &str) -> String {
    let t = s.get(ty).unwrap_or_else(|| panic!("no type {ty}"));
    let f = t
        .field(field)
        .unwrap_or_else(|| panic!("no field {ty}.{field}"));
    f.type_text()
}

#[test]
fn ros1_sections_and_unqualified_names() {
    let s = schema(
        "geometry_msgs/PoseStamped",
        &ros1_pose_stamped(),
        Dialect::Ros1,
    );
    assert_eq!(s.root_name(), "geometry_msgs/PoseStamped");
    assert_eq!(s.dialect(), Dialect::Ros1);
    let names: Vec<&str> = s.types().iter().map(|t| t.name()).collect();
    assert_eq!(
        names,
        [
            "geometry_msgs/PoseStamped",
            "std_msgs/Header",
            "geometry_msgs/Pose",
            "geometry_msgs/Point",
            "geometry_msgs/Quaternion"
        ]
    );
    // Bare `Header` is std_msgs/Header; bare `Pose`/`Point` are in the enclosing package.
    assert_eq!(
        field_type_name(&s, "geometry_msgs/PoseStamped", "header"),
        "std_msgs/Header"
    );
    assert_eq!(
        field_type_name(&s, "geometry_msgs/PoseStamped", "pose"),
        "geometry_msgs/Pose"
    );
    assert_eq!(
        field_type_name(&s, "geometry_msgs/Pose", "position"),
        "geometry_msgs/Point"
    );
    let header = s
        .get("std_msgs/Header")
        .map(|t| t.fields().to_vec())
        .unwrap_or_default();
    let kinds: Vec<(String, FieldType)> = header.iter().map(|f| (f.name.clone(), f.ty)).collect();
    assert_eq!(
        kinds,
        [
            ("seq".to_owned(), FieldType::Primitive(Primitive::UInt32)),
            ("stamp".to_owned(), FieldType::Primitive(Primitive::Time)),
            (
                "frame_id".to_owned(),
                FieldType::Primitive(Primitive::String)
            ),
        ]
    );
    // FieldType::Message indexes Schema::types.
    let pose = s.root().field("pose").map(|f| f.ty);
    match pose {
        Some(FieldType::Message(i)) => {
            assert_eq!(
                s.message_type(i).map(|t| t.name()),
                Some("geometry_msgs/Pose")
            )
        }
        other => panic!("pose is {other:?}"),
    }
}

#[test]
fn ros2_msg_and_plain_names_are_the_same_type() {
    let text = format!(
        "std_msgs/msg/Header header\n\
         geometry_msgs/Pose pose\n\
         geometry_msgs/msg/Pose[] more\n\
         {SEP}\n\
         MSG: std_msgs/Header\n\
         builtin_interfaces/Time stamp\n\
         string frame_id\n\
         {SEP}\n\
         MSG: geometry_msgs/msg/Pose\n\
         Point position\n\
         {SEP}\n\
         MSG: builtin_interfaces/msg/Time\n\
         int32 sec\n\
         uint32 nanosec\n\
         {SEP}\n\
         MSG: geometry_msgs/Point\n\
         float64 x\n"
    );
    let s = schema("geometry_msgs/msg/PoseStamped", &text, Dialect::Ros2);
    assert_eq!(s.root_name(), "geometry_msgs/PoseStamped");
    assert_eq!(s.types().len(), 5);
    let pose = s.root().field("pose").map(|f| f.ty);
    let more = s.root().field("more").map(|f| f.ty);
    assert_eq!(pose, more);
    assert!(s.get("geometry_msgs/msg/Pose").is_some());
    assert_eq!(
        s.get("geometry_msgs/Pose").map(|t| t.name()),
        Some("geometry_msgs/Pose")
    );
    // Unqualified names resolve within the package in ROS2 too.
    assert_eq!(
        field_type_name(&s, "geometry_msgs/Pose", "position"),
        "geometry_msgs/Point"
    );
    assert_eq!(
        field_type_name(&s, "geometry_msgs/PoseStamped", "more"),
        "geometry_msgs/Pose[]"
    );
}

#[test]
fn constants_keep_hashes_and_equals_in_strings() {
    let text = "int32 FOO=3 # three\n\
                string NAME=some text # not a comment in ros1\n\
                string EQ=a=b\n\
                uint8 SPACED = 4\n\
                float64 value\n";
    let s = schema("pkg/C", text, Dialect::Ros1);
    let c: Vec<(&str, &str, &str)> = s
        .root()
        .constants()
        .iter()
        .map(|c| (c.name.as_str(), c.type_name.as_str(), c.value.as_str()))
        .collect();
    assert_eq!(
        c,
        [
            ("FOO", "int32", "3"),
            ("NAME", "string", "some text # not a comment in ros1"),
            ("EQ", "string", "a=b"),
            ("SPACED", "uint8", "4"),
        ]
    );
    // Constants are not fields (not on the wire).
    assert_eq!(s.root().fields().len(), 1);

    let text = "string Q=\"x # y\" # comment\nstring P=plain # comment\nint8 N=-5\nint8 n\n";
    let s = schema("pkg/C", text, Dialect::Ros2);
    let c: Vec<&str> = s
        .root()
        .constants()
        .iter()
        .map(|c| c.value.as_str())
        .collect();
    assert_eq!(c, ["\"x # y\"", "plain", "-5"]);
}

#[test]
fn ros2_defaults_are_kept() {
    let text = "int32 x 5\n\
                float64[] v [1.0, 2.0]\n\
                string s \"hi # not a comment\" # comment\n\
                bool b\n";
    let s = schema("pkg/D", text, Dialect::Ros2);
    let d: Vec<Option<&str>> = s
        .root()
        .fields()
        .iter()
        .map(|f| f.default.as_deref())
        .collect();
    assert_eq!(
        d,
        [
            Some("5"),
            Some("[1.0, 2.0]"),
            Some("\"hi # not a comment\""),
            None
        ]
    );
}

#[test]
fn arrays_and_bounds() {
    let text = "string<=10 s\n\
                int32[<=5] b\n\
                string<=3[<=2] ss\n\
                float64[3] f\n\
                uint8[] data\n\
                wstring w\n";
    let s = schema("pkg/A", text, Dialect::Ros2);
    let f = s.root().fields();
    assert_eq!(f[0].string_bound, Some(10));
    assert_eq!(f[0].array, None);
    assert_eq!(f[1].array, Some(ArrayKind::Bounded(5)));
    assert_eq!(
        (f[2].string_bound, f[2].array),
        (Some(3), Some(ArrayKind::Bounded(2)))
    );
    assert_eq!(f[3].array, Some(ArrayKind::Fixed(3)));
    assert_eq!(f[4].array, Some(ArrayKind::Unbounded));
    assert_eq!(f[5].ty, FieldType::Primitive(Primitive::WString));
    let texts: Vec<String> = f.iter().map(|f| f.type_text()).collect();
    assert_eq!(
        texts,
        [
            "string<=10",
            "int32[<=5]",
            "string<=3[<=2]",
            "float64[3]",
            "uint8[]",
            "wstring"
        ]
    );
}

#[test]
fn header_rule_is_ros1_only() {
    let ros1 =
        format!("Header h\n{SEP}\nMSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id\n");
    let s = schema("my_pkg/Stamped", &ros1, Dialect::Ros1);
    assert_eq!(
        field_type_name(&s, "my_pkg/Stamped", "h"),
        "std_msgs/Header"
    );
    // ROS2: a bare `Header` is my_pkg/Header, which is not defined.
    let ros2 = format!("Header h\n{SEP}\nMSG: std_msgs/Header\nstring frame_id\n");
    match Schema::parse("my_pkg/msg/Stamped", &ros2, Dialect::Ros2) {
        Err(DefinitionError::MissingType {
            type_name,
            referenced_by,
        }) => {
            assert_eq!(type_name, "my_pkg/Header");
            assert_eq!(referenced_by, "my_pkg/Stamped");
        }
        other => panic!("expected MissingType, got {other:?}"),
    }
}

#[test]
fn comments_blank_lines_whitespace_crlf() {
    let text = "# file comment\r\n\
                \r\n\
                   int32   a   # trailing\r\n\
                \t# indented comment\r\n\
                \tfloat32\tb\t\r\n\
                #int32 commented_out\r\n\
                string c#tight comment\r\n";
    let s = schema("pkg/X", text, Dialect::Ros1);
    let names: Vec<&str> = s.root().fields().iter().map(|f| f.name.as_str()).collect();
    assert_eq!(names, ["a", "b", "c"]);
    assert_eq!(
        s.root().fields()[2].ty,
        FieldType::Primitive(Primitive::String)
    );
}

#[test]
fn missing_type_names_it() {
    let text = "geometry_msgs/Point p\nint32 x\n";
    match Schema::parse("pkg/msg/M", text, Dialect::Ros2) {
        Err(e @ DefinitionError::MissingType { .. }) => {
            assert_eq!(
                e,
                DefinitionError::MissingType {
                    type_name: "geometry_msgs/Point".into(),
                    referenced_by: "pkg/M".into()
                }
            );
            assert!(e.to_string().contains("geometry_msgs/Point"), "{e}");
        }
        other => panic!("expected MissingType, got {other:?}"),
    }
    // Missing inside a dependency section names the section's type.
    let text = format!("Inner i\n{SEP}\nMSG: pkg/Inner\nOther o\n");
    match Schema::parse("pkg/Outer", &text, Dialect::Ros1) {
        Err(DefinitionError::MissingType {
            type_name,
            referenced_by,
        }) => {
            assert_eq!(
                (type_name.as_str(), referenced_by.as_str()),
                ("pkg/Other", "pkg/Inner")
            );
        }
        other => panic!("expected MissingType, got {other:?}"),
    }
}

#[test]
fn cycles_are_errors() {
    let text = format!("B[] children\n{SEP}\nMSG: a/B\nA parent\n{SEP}\nMSG: a/A\nint32 x\nB b\n");
    match Schema::parse("a/A", &text, Dialect::Ros1) {
        Err(DefinitionError::Recursive { cycle }) => assert_eq!(cycle, ["a/A", "a/B", "a/A"]),
        other => panic!("expected Recursive, got {other:?}"),
    }
    match Schema::parse("a/Tree", "Tree[] kids\n", Dialect::Ros2) {
        Err(DefinitionError::Recursive { cycle }) => assert_eq!(cycle, ["a/Tree", "a/Tree"]),
        other => panic!("expected Recursive, got {other:?}"),
    }
}

#[test]
fn deep_nesting_is_bounded_without_recursion() {
    // T0 -> T1 -> ... -> T199: beyond MAX_NESTING.
    let mut text = String::from("T1 next\n");
    for i in 1..200 {
        text.push_str(&format!("{SEP}\nMSG: p/T{i}\n"));
        if i < 199 {
            text.push_str(&format!("T{} next\n", i + 1));
        } else {
            text.push_str("int32 leaf\n");
        }
    }
    match Schema::parse("p/T0", &text, Dialect::Ros1) {
        Err(DefinitionError::TooDeep { limit, .. }) => assert_eq!(limit, crate::MAX_NESTING),
        other => panic!("expected TooDeep, got {:?}", other.map(|s| s.types().len())),
    }
    // A long cycle is still found (not a stack overflow).
    let mut text = String::from("T1 next\n");
    for i in 1..50 {
        text.push_str(&format!("{SEP}\nMSG: p/T{i}\nT{} next\n", (i + 1) % 50));
    }
    assert!(matches!(
        Schema::parse("p/T0", &text, Dialect::Ros1),
        Err(DefinitionError::Recursive { .. })
    ));
}

#[test]
fn syntax_error_names_line() {
    let text = "int32 a\n# comment\nfloat64[x] b\nint32 c\n";
    match Schema::parse("pkg/S", text, Dialect::Ros1) {
        Err(DefinitionError::Syntax {
            line,
            text,
            type_name,
            ..
        }) => {
            assert_eq!(line, 3);
            assert_eq!(text, "float64[x] b");
            assert_eq!(type_name, "pkg/S");
        }
        other => panic!("expected Syntax, got {other:?}"),
    }
    // Line numbers count the whole text, through dependency sections.
    let text = format!("Dep d\n{SEP}\nMSG: pkg/Dep\nint32\n");
    match Schema::parse("pkg/S", &text, Dialect::Ros1) {
        Err(e @ DefinitionError::Syntax { .. }) => {
            assert_eq!(
                e,
                DefinitionError::Syntax {
                    type_name: "pkg/Dep".into(),
                    line: 4,
                    text: "int32".into(),
                    reason: "missing field name".into()
                }
            );
            assert!(e.to_string().contains("line 4"), "{e}");
        }
        other => panic!("expected Syntax, got {other:?}"),
    }
    // ROS1 has no default values.
    assert!(matches!(
        Schema::parse("pkg/S", "int32 a 5\n", Dialect::Ros1),
        Err(DefinitionError::Syntax { line: 1, .. })
    ));
    // A separator must be followed by a MSG: header.
    assert!(matches!(
        Schema::parse(
            "pkg/S",
            &format!("int32 a\n{SEP}\nint32 b\n"),
            Dialect::Ros1
        ),
        Err(DefinitionError::Syntax { line: 3, .. })
    ));
    assert!(matches!(
        Schema::parse("pkg/S", "int32 a\nint32 a\n", Dialect::Ros1),
        Err(DefinitionError::Syntax { line: 2, .. })
    ));
    assert!(matches!(
        Schema::parse("not a/name", "int32 a\n", Dialect::Ros1),
        Err(DefinitionError::InvalidTypeName(_))
    ));
}

#[test]
fn idl_sections_and_encodings_are_unsupported() {
    let text = format!("int32 a\n{SEP}\nIDL: pkg/msg/X\nmodule pkg {{}};\n");
    assert!(matches!(
        Schema::parse("pkg/S", &text, Dialect::Ros2),
        Err(DefinitionError::Unsupported(_))
    ));
    assert_eq!(Dialect::from_encoding("ros1msg"), Ok(Dialect::Ros1));
    assert_eq!(Dialect::from_encoding("ros2msg"), Ok(Dialect::Ros2));
    assert!(matches!(
        Dialect::from_encoding("ros2idl"),
        Err(DefinitionError::Unsupported(_))
    ));
    assert!(matches!(
        Dialect::from_encoding("jsonschema"),
        Err(DefinitionError::Unsupported(_))
    ));
    use crate::WireEncoding;
    assert_eq!(
        WireEncoding::from_message_encoding("cdr"),
        Ok(WireEncoding::Cdr)
    );
    assert_eq!(
        WireEncoding::from_message_encoding("ros1"),
        Ok(WireEncoding::Ros1)
    );
    assert!(WireEncoding::from_message_encoding("protobuf").is_err());
}

#[test]
fn duplicate_sections_first_wins_and_unreferenced_are_dropped() {
    let text = format!(
        "Dep d\n{SEP}\nMSG: pkg/Dep\nint32 first\n{SEP}\nMSG: pkg/Dep\nint64 second\n{SEP}\nMSG: pkg/Unused\nint8 z\n"
    );
    let s = schema("pkg/S", &text, Dialect::Ros1);
    assert_eq!(s.types().len(), 2);
    assert!(s.get("pkg/Dep").and_then(|t| t.field("first")).is_some());
    assert!(s.get("pkg/Unused").is_none());
}

#[test]
fn unqualified_root_finds_unique_section() {
    let text = format!("Point p\n{SEP}\nMSG: geometry_msgs/Point\nfloat64 x\n");
    let s = schema("Thing", &text, Dialect::Ros1);
    assert_eq!(field_type_name(&s, "Thing", "p"), "geometry_msgs/Point");
}

#[test]
fn resolver_supplies_missing_types_and_empty_root() {
    let files: HashMap<&str, &str> = HashMap::from([
        (
            "sensor_msgs/JointState",
            "std_msgs/Header header\nstring[] name\nfloat64[] position\n",
        ),
        (
            "std_msgs/Header",
            "builtin_interfaces/Time stamp\nstring frame_id\n",
        ),
        ("builtin_interfaces/Time", "int32 sec\nuint32 nanosec\n"),
    ]);
    let asked = std::cell::RefCell::new(Vec::new());
    let resolver = |name: &str| {
        asked.borrow_mut().push(name.to_owned());
        files.get(name).map(|s| s.to_string())
    };
    let s = Schema::parse_with("sensor_msgs/msg/JointState", "", Dialect::Ros2, &resolver)
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(s.types().len(), 3);
    assert_eq!(
        *asked.borrow(),
        [
            "sensor_msgs/JointState",
            "std_msgs/Header",
            "builtin_interfaces/Time"
        ]
    );
    // Text wins over the resolver; the resolver fills in only what is missing.
    asked.borrow_mut().clear();
    let s = Schema::parse_with(
        "pkg/R",
        "std_msgs/Header h\nint8 x\n",
        Dialect::Ros2,
        &resolver,
    )
    .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(s.root().fields().len(), 2);
    // A type the resolver does not know is still MissingType, asked once.
    match Schema::parse_with(
        "pkg/R",
        "pkg/Nope a\npkg/Nope b\n",
        Dialect::Ros2,
        &resolver,
    ) {
        Err(DefinitionError::MissingType { type_name, .. }) => assert_eq!(type_name, "pkg/Nope"),
        other => panic!("expected MissingType, got {:?}", other.map(|_| ())),
    }
    match Schema::parse_with("pkg/Unknown", "", Dialect::Ros2, &resolver) {
        Err(DefinitionError::MissingType { type_name, .. }) => assert_eq!(type_name, "pkg/Unknown"),
        other => panic!("expected MissingType, got {:?}", other.map(|_| ())),
    }
    // Without a resolver, empty text is an empty message (std_msgs/Empty).
    let s = schema("std_msgs/msg/Empty", "", Dialect::Ros2);
    assert!(s.root().fields().is_empty());
}

#[test]
fn msg_path_lookup() {
    let a = TempDir::new("rosmsg-a");
    let b = TempDir::new("rosmsg-b");
    a.write(
        "sensor_msgs/msg/JointState.msg",
        "std_msgs/Header header\nfloat64[] position\n",
    );
    a.write(
        "std_msgs/Header.msg",
        "builtin_interfaces/Time stamp\nstring frame_id\n",
    );
    b.write(
        "install/builtin_interfaces/share/builtin_interfaces/msg/Time.msg",
        "int32 sec\nuint32 nanosec\n",
    );
    // Too deep to be found (package dir 7 levels down).
    b.write("1/2/3/4/5/6/deep_pkg/msg/Deep.msg", "int32 x\n");
    // 6 levels down is found.
    b.write("1/2/3/4/5/ok_pkg/msg/Ok.msg", "int32 y\n");
    let path = MsgPath::new([a.path().to_path_buf(), b.path().to_path_buf()]);
    assert_eq!(path.dirs().len(), 2);
    assert!(path.find("sensor_msgs/msg/JointState").is_some());
    assert!(path.find("std_msgs/Header").is_some());
    assert!(path.find("builtin_interfaces/Time").is_some());
    assert!(path.find("ok_pkg/Ok").is_some());
    assert!(path.find("deep_pkg/Deep").is_none());
    assert!(path.find("../etc/passwd").is_none());
    assert!(path.find("nope/Nope").is_none());
    let s = Schema::parse_with("sensor_msgs/JointState", "", Dialect::Ros2, &|t| {
        path.lookup(t)
    })
    .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(s.types().len(), 3);
    assert_eq!(
        s.get("builtin_interfaces/msg/Time")
            .map(|t| t.fields().len()),
        Some(2)
    );
}

#[test]
fn path_types() {
    let s = schema(
        "geometry_msgs/PoseStamped",
        &ros1_pose_stamped(),
        Dialect::Ros1,
    );
    assert!(
        matches!(s.path_type(""), Ok(PathType::Message(m)) if m.name() == "geometry_msgs/PoseStamped")
    );
    assert!(matches!(
        s.path_type("pose.position.x"),
        Ok(PathType::Primitive(Primitive::Float64))
    ));
    assert!(matches!(
        s.path_type("header.stamp"),
        Ok(PathType::Primitive(Primitive::Time))
    ));
    assert!(matches!(
        s.path_type("header.stamp.nsec"),
        Ok(PathType::Primitive(Primitive::UInt32))
    ));
    assert!(
        matches!(s.path_type("pose"), Ok(PathType::Message(m)) if m.name() == "geometry_msgs/Pose")
    );
    match s.path_type("pose.position.w") {
        Err(PathError::NoSuchField {
            field, type_name, ..
        }) => {
            assert_eq!(
                (field.as_str(), type_name.as_str()),
                ("w", "geometry_msgs/Point")
            )
        }
        other => panic!("{other:?}"),
    }
    assert!(
        matches!(s.path_type("pose[0]"), Err(PathError::WrongKind { prefix, .. }) if prefix == "pose")
    );
    assert!(matches!(
        s.path_type("pose..x"),
        Err(PathError::Malformed { .. })
    ));

    let s = schema(
        "p/A",
        "float64[3] f\nstring[] names\np/B[] bs\n================\nMSG: p/B\nint8 v\n",
        Dialect::Ros2,
    );
    assert!(matches!(s.path_type("f"), Ok(PathType::Array(f)) if f.name == "f"));
    assert!(matches!(
        s.path_type("f[2]"),
        Ok(PathType::Primitive(Primitive::Float64))
    ));
    assert!(matches!(
        s.path_type("f[3]"),
        Err(PathError::OutOfRange {
            index: 3,
            len: 3,
            ..
        })
    ));
    assert!(matches!(
        s.path_type("names[100]"),
        Ok(PathType::Primitive(Primitive::String))
    ));
    assert!(matches!(
        s.path_type("bs[4].v"),
        Ok(PathType::Primitive(Primitive::Int8))
    ));
    assert!(matches!(
        s.path_type("bs.v"),
        Err(PathError::WrongKind { .. })
    ));
}

#[test]
fn byte_order_mark_is_ignored() {
    let s = schema("pkg/B", "\u{feff}int32 a\n", Dialect::Ros2);
    assert_eq!(s.root().fields()[0].name, "a");
}
