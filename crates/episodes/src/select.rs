//! Picking numbers out of messages: field paths (`pose.position.x`, `position[2]`), slices
//! (`joint_delta[0:7]`) and joints by name (`sensor_msgs/JointState`), checked against the
//! topic's schema before any message is read, then applied to every message.

use quovla_rosmsg::{ArrayKind, FieldType, PathType, Primitive, Schema, Value};

/// One entry of a part's `fields` list.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum FieldSel {
    /// A path to one number (`gripper`, `pose.position.x`, `position[2]`).
    Scalar { path: String },
    /// Elements `start..end` (half-open, as in Python) of a numeric array field.
    Slice {
        path: String,
        start: usize,
        end: usize,
    },
}

impl FieldSel {
    /// Parses a `fields` entry. The error says what is expected.
    pub(crate) fn parse(text: &str) -> Result<FieldSel, String> {
        let text = text.trim();
        if let Some(open) = text.rfind('[') {
            let inner = &text[open + 1..];
            if let Some(range) = inner.strip_suffix(']').filter(|r| r.contains(':')) {
                let path = &text[..open];
                check_path_syntax(path)?;
                let (a, b) = range.split_once(':').unwrap_or((range, ""));
                let start = if a.trim().is_empty() {
                    0
                } else {
                    parse_index(a)?
                };
                if b.trim().is_empty() {
                    return Err(format!(
                        "slice `{text}` needs an end (`{path}[{start}:N]`): the dimension must be \
                         known before any log is read"
                    ));
                }
                let end = parse_index(b)?;
                if end <= start {
                    return Err(format!(
                        "slice `{text}` is empty: the end must be greater than the start"
                    ));
                }
                if end - start > MAX_SLICE {
                    return Err(format!(
                        "slice `{text}` has {} elements; at most {MAX_SLICE} are allowed",
                        end - start
                    ));
                }
                return Ok(FieldSel::Slice {
                    path: path.to_owned(),
                    start,
                    end,
                });
            }
        }
        check_path_syntax(text)?;
        Ok(FieldSel::Scalar {
            path: text.to_owned(),
        })
    }

    /// Number of dimensions it contributes.
    pub(crate) fn dim(&self) -> usize {
        match self {
            FieldSel::Scalar { .. } => 1,
            FieldSel::Slice { start, end, .. } => end - start,
        }
    }

    /// Default dimension names: the path, with a slice expanded element by element.
    pub(crate) fn default_names(&self) -> Vec<String> {
        match self {
            FieldSel::Scalar { path } => vec![path.clone()],
            FieldSel::Slice { path, start, end } => {
                (*start..*end).map(|i| format!("{path}[{i}]")).collect()
            }
        }
    }

    fn text(&self) -> String {
        match self {
            FieldSel::Scalar { path } => path.clone(),
            FieldSel::Slice { path, start, end } => format!("{path}[{start}:{end}]"),
        }
    }
}

/// A bound on slice lengths, so a typo like `[0:70000000]` is a config error rather than an
/// allocation.
const MAX_SLICE: usize = 4096;

fn parse_index(s: &str) -> Result<usize, String> {
    let s = s.trim();
    if s.is_empty() || !s.bytes().all(|b| b.is_ascii_digit()) {
        return Err(format!(
            "`{s}` is not a slice bound: expected a non-negative integer"
        ));
    }
    s.parse()
        .map_err(|_| format!("slice bound `{s}` is too large"))
}

/// The path grammar of `quovla_rosmsg` (`a.b[3].c`), checked here so a config error comes
/// with the key and line rather than later against each log.
pub(crate) fn check_path_syntax(path: &str) -> Result<(), String> {
    let bad = || {
        format!(
            "`{path}` is not a field path: expected names joined by `.`, each optionally followed \
             by `[index]`, like `pose.position.x` or `position[2]` (slices: `position[0:7]`)"
        )
    };
    if path.is_empty() {
        return Err(bad());
    }
    for part in path.split('.') {
        let (name, mut rest) = match part.find('[') {
            Some(j) => part.split_at(j),
            None => (part, ""),
        };
        if name.is_empty() || !name.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_') {
            return Err(bad());
        }
        while !rest.is_empty() {
            let inner = rest.strip_prefix('[').ok_or_else(bad)?;
            let close = inner.find(']').ok_or_else(bad)?;
            let digits = &inner[..close];
            if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
                return Err(bad());
            }
            rest = &inner[close + 1..];
        }
    }
    Ok(())
}

/// What one state/action part selects.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum PartSel {
    /// Numbers by field path, concatenated in order.
    Fields(Vec<FieldSel>),
    /// Elements of the array field `field` (e.g. `position`) picked by the entry of the
    /// parallel `name` array, in the configured joint order.
    Joints { joints: Vec<String>, field: String },
}

impl PartSel {
    pub(crate) fn dim(&self) -> usize {
        match self {
            PartSel::Fields(f) => f.iter().map(FieldSel::dim).sum(),
            PartSel::Joints { joints, .. } => joints.len(),
        }
    }

    pub(crate) fn default_names(&self) -> Vec<String> {
        match self {
            PartSel::Fields(f) => f.iter().flat_map(FieldSel::default_names).collect(),
            // Joint positions are what a state usually is, so they keep the bare joint name;
            // other fields get a suffix so position and velocity parts never collide.
            PartSel::Joints { joints, field } if field == "position" => joints.clone(),
            PartSel::Joints { joints, field } => {
                joints.iter().map(|j| format!("{j}.{field}")).collect()
            }
        }
    }

    /// Checks the selection against a topic's schema. `Err((path, message))` names the
    /// configured path that does not fit.
    pub(crate) fn check(&self, schema: &Schema) -> Result<(), (String, String)> {
        match self {
            PartSel::Fields(fields) => {
                for f in fields {
                    match f {
                        FieldSel::Scalar { path } => {
                            check_scalar(schema, path).map_err(|m| (f.text(), m))?
                        }
                        FieldSel::Slice { path, end, .. } => {
                            check_numeric_array(schema, path, Some(*end))
                                .map_err(|m| (f.text(), m))?
                        }
                    }
                }
                Ok(())
            }
            PartSel::Joints { field, .. } => {
                match schema.path_type("name") {
                    Ok(PathType::Array(f))
                        if matches!(
                            f.ty,
                            FieldType::Primitive(Primitive::String | Primitive::WString)
                        ) => {}
                    Ok(_) => {
                        return Err((
                            "name".into(),
                            "is not a string array; `joints` needs a `string[] name` field \
                             like sensor_msgs/JointState's"
                                .into(),
                        ))
                    }
                    Err(e) => {
                        return Err((
                            "name".into(),
                            format!("{e}; `joints` needs a `string[] name` field like sensor_msgs/JointState's"),
                        ))
                    }
                }
                check_numeric_array(schema, field, None).map_err(|m| (field.clone(), m))
            }
        }
    }
}

fn is_numeric(p: Primitive) -> bool {
    !matches!(p, Primitive::String | Primitive::WString)
}

fn check_scalar(schema: &Schema, path: &str) -> Result<(), String> {
    match schema.path_type(path).map_err(|e| e.to_string())? {
        PathType::Primitive(p) if is_numeric(p) => Ok(()),
        PathType::Primitive(p) => Err(format!("is a {}, not a number", p.name())),
        PathType::Message(m) => Err(format!(
            "is a message ({}), not a number; select its numeric fields, e.g. `{path}.{}`",
            m.name(),
            m.fields().first().map(|f| f.name.as_str()).unwrap_or("x")
        )),
        PathType::Array(f) => Err(format!(
            "is an array ({}); select elements with a slice like `{path}[0:N]` or one element \
             with `{path}[i]`",
            f.type_text()
        )),
    }
}

fn check_numeric_array(schema: &Schema, path: &str, end: Option<usize>) -> Result<(), String> {
    match schema.path_type(path).map_err(|e| e.to_string())? {
        PathType::Array(f) => {
            match f.ty {
                FieldType::Primitive(p) if is_numeric(p) => {}
                _ => return Err(format!("is an array of {}, not of numbers", f.type_name)),
            }
            if let (Some(ArrayKind::Fixed(n)), Some(end)) = (f.array, end) {
                if end > n {
                    return Err(format!(
                        "the slice ends at {end} but the array has {n} elements ({})",
                        f.type_text()
                    ));
                }
            }
            Ok(())
        }
        _ => Err("is not an array field".into()),
    }
}

/// Per-stream memory of the last joint order seen, so the name lookup runs only when the
/// driver changes the order (which real drivers do, see fixtures/mcap/episode_001.mcap).
#[derive(Debug, Default)]
pub(crate) struct JointCache {
    names: Vec<String>,
    /// For each configured joint, its index in `names`.
    index: Vec<usize>,
}

/// Takes the configured numbers out of one decoded message, in order, appending to `out`.
/// `Err` describes a length problem (`on_error.length_change`).
pub(crate) fn extract(
    sel: &PartSel,
    value: &Value<'_>,
    cache: &mut JointCache,
    out: &mut Vec<f64>,
) -> Result<(), String> {
    match sel {
        PartSel::Fields(fields) => {
            for f in fields {
                match f {
                    FieldSel::Scalar { path } => {
                        let v = value.path(path).ok_or_else(|| {
                            format!("`{path}` is missing (an index beyond the array?)")
                        })?;
                        out.push(
                            v.as_f64()
                                .ok_or_else(|| format!("`{path}` is not a number"))?,
                        );
                    }
                    FieldSel::Slice { path, start, end } => {
                        let arr = value
                            .path(path)
                            .ok_or_else(|| format!("`{path}` is missing"))?;
                        let len = arr.len().unwrap_or(0);
                        if len < *end {
                            return Err(format!(
                                "`{path}` has {len} elements, the slice [{start}:{end}] needs {end}"
                            ));
                        }
                        for i in *start..*end {
                            let x = arr
                                .get(i)
                                .and_then(|e| e.as_f64())
                                .ok_or_else(|| format!("`{path}[{i}]` is not a number"))?;
                            out.push(x);
                        }
                    }
                }
            }
            Ok(())
        }
        PartSel::Joints { joints, field } => {
            let names = value
                .field("name")
                .and_then(Value::as_array)
                .ok_or("the message has no `name` array")?;
            let same = names.len() == cache.names.len()
                && names
                    .iter()
                    .zip(&cache.names)
                    .all(|(a, b)| a.as_str() == Some(b.as_str()));
            if !same {
                let new: Vec<String> = names
                    .iter()
                    .map(|n| n.as_str().unwrap_or_default().to_owned())
                    .collect();
                let mut index = Vec::with_capacity(joints.len());
                for j in joints {
                    let i = new.iter().position(|n| n == j).ok_or_else(|| {
                        format!("joint `{j}` is not in the message's names {new:?}")
                    })?;
                    index.push(i);
                }
                cache.names = new;
                cache.index = index;
            }
            let arr = value
                .path(field)
                .ok_or_else(|| format!("the message has no `{field}` array"))?;
            let len = arr.len().unwrap_or(0);
            if len != cache.names.len() {
                return Err(format!(
                    "`{field}` has {len} elements but `name` has {}",
                    cache.names.len()
                ));
            }
            for (&i, j) in cache.index.iter().zip(joints) {
                let x = arr
                    .get(i)
                    .and_then(|e| e.as_f64())
                    .ok_or_else(|| format!("`{field}` of joint `{j}` is not a number"))?;
                out.push(x);
            }
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use quovla_rosmsg::{Dialect, WireEncoding};

    #[test]
    fn parses_paths_and_slices() {
        assert_eq!(
            FieldSel::parse("joint_delta[0:7]"),
            Ok(FieldSel::Slice {
                path: "joint_delta".into(),
                start: 0,
                end: 7
            })
        );
        assert_eq!(
            FieldSel::parse("a.b[2:4]").map(|f| f.default_names()),
            Ok(vec!["a.b[2]".to_string(), "a.b[3]".to_string()])
        );
        assert!(
            FieldSel::parse("[:3]").is_err(),
            "a slice needs a field name"
        );
        assert_eq!(FieldSel::parse("x[:3]").map(|f| f.dim()), Ok(3));
        assert_eq!(FieldSel::parse("pose.position.x").map(|f| f.dim()), Ok(1));
        assert_eq!(FieldSel::parse("position[2]").map(|f| f.dim()), Ok(1));
        for bad in [
            "a[3:]",
            "a[3:3]",
            "a[4:2]",
            "a..b",
            "a[x:2]",
            "",
            "a-b",
            "a[0:99999]",
        ] {
            assert!(FieldSel::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn checks_against_schema() {
        let schema = Schema::parse(
            "demo/Cmd",
            "float64[] joint_targets\nfloat32 gripper\nstring mode\nfloat64[3] xyz\n\
             geometry_msgs/Point p\n================\nMSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n",
            Dialect::Ros2,
        )
        .expect("schema");
        let fields = |v: &[&str]| {
            PartSel::Fields(
                v.iter()
                    .map(|s| FieldSel::parse(s).expect("parse"))
                    .collect(),
            )
        };
        assert_eq!(
            fields(&["joint_targets[0:6]", "gripper", "p.x", "xyz[0:3]"]).check(&schema),
            Ok(())
        );
        let err = |v: &[&str]| fields(v).check(&schema).expect_err("should fail");
        assert!(err(&["mode"]).1.contains("not a number"));
        assert!(err(&["p"]).1.contains("`p.x`"), "{:?}", err(&["p"]));
        assert!(err(&["joint_targets"]).1.contains("slice"));
        assert!(err(&["xyz[0:4]"]).1.contains("3 elements"));
        let e = err(&["grip"]);
        assert_eq!(e.0, "grip");
        assert!(e.1.contains("no field `grip`"), "{}", e.1);
        let joints = PartSel::Joints {
            joints: vec!["a".into()],
            field: "position".into(),
        };
        assert_eq!(joints.check(&schema).expect_err("no name").0, "name");
    }

    #[test]
    fn joints_by_name_follow_reordering() {
        let schema = Schema::parse(
            "sensor_msgs/JointState",
            "string[] name\nfloat64[] position\n",
            Dialect::Ros2,
        )
        .expect("schema");
        let encode = |names: &[&str], pos: &[f64]| {
            let mut b = vec![0u8, 1, 0, 0];
            b.extend((names.len() as u32).to_le_bytes());
            for n in names {
                while b.len() % 4 != 0 {
                    b.push(0);
                }
                b.extend((n.len() as u32 + 1).to_le_bytes());
                b.extend(n.as_bytes());
                b.push(0);
            }
            while b.len() % 4 != 0 {
                b.push(0);
            }
            b.extend((pos.len() as u32).to_le_bytes());
            while (b.len() - 4) % 8 != 0 {
                b.push(0);
            }
            for p in pos {
                b.extend(p.to_le_bytes());
            }
            b
        };
        let sel = PartSel::Joints {
            joints: vec!["j1".into(), "j2".into(), "g".into()],
            field: "position".into(),
        };
        let mut cache = JointCache::default();
        let mut run = |names: &[&str], pos: &[f64]| {
            let payload = encode(names, pos);
            let v = schema.decode(&payload, WireEncoding::Cdr).expect("decode");
            let mut out = Vec::new();
            extract(&sel, &v, &mut cache, &mut out).map(|_| out)
        };
        assert_eq!(
            run(&["j1", "j2", "g"], &[1.0, 2.0, 3.0]),
            Ok(vec![1.0, 2.0, 3.0])
        );
        assert_eq!(
            run(&["g", "j2", "j1"], &[3.0, 2.0, 1.0]),
            Ok(vec![1.0, 2.0, 3.0])
        );
        assert!(run(&["g", "j2"], &[3.0, 2.0])
            .expect_err("missing")
            .contains("`j1`"));
        assert!(run(&["j1", "j2", "g"], &[1.0])
            .expect_err("short")
            .contains("1 elements"));
    }
}
