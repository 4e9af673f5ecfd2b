//! The resolved schema: message types, fields, constants, and how they were resolved.

use std::collections::{HashMap, HashSet};
use std::sync::Arc;

use crate::decode::{self, Arr, Elem, Op};
use crate::error::{DecodeError, DefinitionError, PathError};
use crate::parse::{normalize_type_name, parse_sections, RawBase, RawSection};
use crate::path::{parse_path, PathSeg};
use crate::value::{MessageMeta, Value};

/// Nesting limit for message types. Real ROS messages nest less than 10 deep; the limit
/// bounds the decoder's recursion (and so its stack use) on hostile definitions.
pub const MAX_NESTING: usize = 64;

/// Limit on distinct types in one schema, so a misbehaving resolver cannot grow one forever.
pub const MAX_TYPES: usize = 10_000;

/// The text dialect of a message definition.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Dialect {
    /// ROS1 `.msg` text (`ros1msg`): ROS1 bag connection headers, MCAP `ros1` profile.
    Ros1,
    /// ROS2 `.msg` text (`ros2msg`): MCAP `ros2` profile, rosbag2 `message_definitions`.
    Ros2,
}

impl Dialect {
    /// Maps a schema encoding name as logs write it (MCAP `Schema.encoding`, rosbag2
    /// `message_definitions.encoding`) to a dialect. `ros2idl` and anything unknown are
    /// [`DefinitionError::Unsupported`].
    pub fn from_encoding(encoding: &str) -> Result<Dialect, DefinitionError> {
        match encoding {
            "ros1msg" => Ok(Dialect::Ros1),
            "ros2msg" => Ok(Dialect::Ros2),
            "ros2idl" => Err(DefinitionError::Unsupported(
                "schema encoding `ros2idl` (OMG IDL definitions) is not implemented".to_owned(),
            )),
            other => Err(DefinitionError::Unsupported(format!(
                "schema encoding `{other}` is not a ROS message definition encoding"
            ))),
        }
    }
}

/// The wire format of a payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum WireEncoding {
    /// ROS1 serialization: packed little-endian, no alignment.
    Ros1,
    /// CDR (XCDR1) with the 4-byte encapsulation header, as ROS2 middlewares write it.
    Cdr,
}

impl WireEncoding {
    /// Maps a message encoding name (MCAP `Channel.message_encoding`, rosbag2
    /// `serialization_format`) to a wire encoding: `ros1` and `cdr`. Others (e.g. `xcdr2`,
    /// `protobuf`) are [`DecodeError::Unsupported`].
    pub fn from_message_encoding(encoding: &str) -> Result<WireEncoding, DecodeError> {
        match encoding {
            "ros1" => Ok(WireEncoding::Ros1),
            "cdr" => Ok(WireEncoding::Cdr),
            other => Err(DecodeError::Unsupported(format!(
                "message encoding `{other}` (only `ros1` and `cdr` are decoded)"
            ))),
        }
    }
}

/// A primitive (built-in) field type.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Primitive {
    /// `bool`: one byte on the wire.
    Bool,
    /// `byte`: ROS1 a deprecated alias of `int8`; ROS2 an octet (decoded as `u8`).
    Byte,
    /// `char`: ROS1 a deprecated alias of `uint8`; ROS2 a one-byte char (decoded as `u8`).
    Char,
    /// `int8`.
    Int8,
    /// `uint8`.
    UInt8,
    /// `int16`.
    Int16,
    /// `uint16`.
    UInt16,
    /// `int32`.
    Int32,
    /// `uint32`.
    UInt32,
    /// `int64`.
    Int64,
    /// `uint64`.
    UInt64,
    /// `float32`.
    Float32,
    /// `float64`.
    Float64,
    /// `string` (UTF-8 text; bounded `string<=N` keeps the bound in [`Field::string_bound`]).
    String,
    /// `wstring` (ROS2 wide string).
    WString,
    /// ROS1 `time`: `uint32 sec, uint32 nsec`.
    Time,
    /// ROS1 `duration`: `int32 sec, int32 nsec`.
    Duration,
}

impl Primitive {
    /// Looks up a primitive by its `.msg` name in a dialect (`time` and `duration` are
    /// primitives only in ROS1).
    pub fn from_name(name: &str, dialect: Dialect) -> Option<Primitive> {
        Some(match name {
            "bool" => Primitive::Bool,
            "byte" => Primitive::Byte,
            "char" => Primitive::Char,
            "int8" => Primitive::Int8,
            "uint8" => Primitive::UInt8,
            "int16" => Primitive::Int16,
            "uint16" => Primitive::UInt16,
            "int32" => Primitive::Int32,
            "uint32" => Primitive::UInt32,
            "int64" => Primitive::Int64,
            "uint64" => Primitive::UInt64,
            "float32" => Primitive::Float32,
            "float64" => Primitive::Float64,
            "string" => Primitive::String,
            "wstring" => Primitive::WString,
            "time" if dialect == Dialect::Ros1 => Primitive::Time,
            "duration" if dialect == Dialect::Ros1 => Primitive::Duration,
            _ => return None,
        })
    }

    /// The `.msg` name.
    pub fn name(self) -> &'static str {
        match self {
            Primitive::Bool => "bool",
            Primitive::Byte => "byte",
            Primitive::Char => "char",
            Primitive::Int8 => "int8",
            Primitive::UInt8 => "uint8",
            Primitive::Int16 => "int16",
            Primitive::UInt16 => "uint16",
            Primitive::Int32 => "int32",
            Primitive::UInt32 => "uint32",
            Primitive::Int64 => "int64",
            Primitive::UInt64 => "uint64",
            Primitive::Float32 => "float32",
            Primitive::Float64 => "float64",
            Primitive::String => "string",
            Primitive::WString => "wstring",
            Primitive::Time => "time",
            Primitive::Duration => "duration",
        }
    }

    /// The decoder's element kind. Byte signedness depends on the dialect.
    fn elem(self, dialect: Dialect) -> Elem {
        match self {
            Primitive::Bool => Elem::Bool,
            Primitive::Byte if dialect == Dialect::Ros1 => Elem::ByteI8,
            Primitive::Byte | Primitive::Char | Primitive::UInt8 => Elem::U8,
            Primitive::Int8 => Elem::I8,
            Primitive::Int16 => Elem::I16,
            Primitive::UInt16 => Elem::U16,
            Primitive::Int32 => Elem::I32,
            Primitive::UInt32 => Elem::U32,
            Primitive::Int64 => Elem::I64,
            Primitive::UInt64 => Elem::U64,
            Primitive::Float32 => Elem::F32,
            Primitive::Float64 => Elem::F64,
            Primitive::String => Elem::Str,
            Primitive::WString => Elem::WStr,
            Primitive::Time => Elem::Time,
            Primitive::Duration => Elem::Duration,
        }
    }
}

/// How a field repeats its element type.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ArrayKind {
    /// `T[]`: a count on the wire, then the elements.
    Unbounded,
    /// `T[N]`: exactly N elements, no count on the wire.
    Fixed(usize),
    /// `T[<=N]` (ROS2): like `T[]` on the wire. The bound is not enforced when decoding (a
    /// log reader shows what was recorded).
    Bounded(usize),
}

/// The element type of a field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FieldType {
    /// A primitive type.
    Primitive(Primitive),
    /// A message type: an index into [`Schema::types`].
    Message(usize),
}

/// A field of a message type.
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub struct Field {
    /// The field name, exactly as written.
    pub name: String,
    /// The element type.
    pub ty: FieldType,
    /// The element type's name: a primitive name (`float64`, `byte`) or the resolved,
    /// normalized message type name (`std_msgs/Header`).
    pub type_name: String,
    /// `None` for a single value, else the array kind.
    pub array: Option<ArrayKind>,
    /// The `N` of `string<=N` / `wstring<=N` (not enforced when decoding).
    pub string_bound: Option<usize>,
    /// A ROS2 default value, as written (`5`, `[1.0, 2.0]`, `"hi"`). Not on the wire.
    pub default: Option<String>,
}

impl Field {
    /// The type as `.msg` text would write it, normalized: `string<=5[<=3]`,
    /// `geometry_msgs/Point[]`, `float64[9]`.
    pub fn type_text(&self) -> String {
        let mut s = self.type_name.clone();
        if let Some(n) = self.string_bound {
            s.push_str(&format!("<={n}"));
        }
        match self.array {
            None => {}
            Some(ArrayKind::Unbounded) => s.push_str("[]"),
            Some(ArrayKind::Fixed(n)) => s.push_str(&format!("[{n}]")),
            Some(ArrayKind::Bounded(n)) => s.push_str(&format!("[<={n}]")),
        }
        s
    }
}

/// A constant declared in a message type (`int32 FOO=3`). Constants are not on the wire.
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub struct Constant {
    /// The constant's name.
    pub name: String,
    /// Its type as written (a primitive name).
    pub type_name: String,
    /// Its value text: for ROS1 strings the rest of the line verbatim (trimmed); ROS2
    /// quoted strings keep their quotes; other values trimmed, comment removed.
    pub value: String,
}

/// One message type of a schema.
#[derive(Debug, Clone)]
pub struct MessageType {
    name: String,
    fields: Vec<Field>,
    constants: Vec<Constant>,
    pub(crate) meta: Arc<MessageMeta>,
    pub(crate) ops: Box<[Op]>,
    /// Minimum encoded size in bytes (ROS1, CDR), a lower bound used to refuse counts that
    /// cannot fit before allocating.
    pub(crate) min_size: [u64; 2],
}

impl MessageType {
    /// The normalized type name, `pkg/Type`.
    pub fn name(&self) -> &str {
        &self.name
    }
    /// The fields in definition (and wire) order.
    pub fn fields(&self) -> &[Field] {
        &self.fields
    }
    /// The constants in definition order.
    pub fn constants(&self) -> &[Constant] {
        &self.constants
    }
    /// The field with this exact name.
    pub fn field(&self, name: &str) -> Option<&Field> {
        self.fields.iter().find(|f| f.name == name)
    }
}

/// What a field path designates in a schema (see [`Schema::path_type`]).
#[derive(Debug, Clone, Copy)]
pub enum PathType<'s> {
    /// A single message (the root, a message field, or one element of a message array).
    Message(&'s MessageType),
    /// A single primitive value (a field, one array element, or `sec`/`nsec` of a ROS1
    /// `time`/`duration`).
    Primitive(Primitive),
    /// A whole array field.
    Array(&'s Field),
}

/// A parsed, fully resolved message definition: the root type and every type it uses.
///
/// Build one per connection/channel (parsing is far slower than decoding) and reuse it for
/// every message; it is `Send + Sync`.
#[derive(Debug, Clone)]
pub struct Schema {
    dialect: Dialect,
    /// Root first, then the other types in the order they were first referenced.
    types: Vec<MessageType>,
}

impl Schema {
    /// Parses a definition text whose root type is `root_type` (`pkg/Type` or
    /// `pkg/msg/Type`). Every referenced type must be in the text's `MSG:` sections.
    pub fn parse(root_type: &str, text: &str, dialect: Dialect) -> Result<Schema, DefinitionError> {
        Builder::new(dialect, None).build(root_type, text)
    }

    /// Like [`Schema::parse`], but types missing from the text are asked of `resolver`,
    /// which gets a normalized `pkg/Type` name and returns that type's `.msg` text (see
    /// [`MsgPath`](crate::MsgPath)). When `text` is blank the root type itself is looked up
    /// too — for logs that carry no definitions (rosbag2 Foxy/Galactic). Call this only
    /// when the log has no definition: a log's empty definition (e.g. `std_msgs/Empty`)
    /// is a real empty message for [`Schema::parse`].
    pub fn parse_with(
        root_type: &str,
        text: &str,
        dialect: Dialect,
        resolver: &dyn Fn(&str) -> Option<String>,
    ) -> Result<Schema, DefinitionError> {
        Builder::new(dialect, Some(resolver)).build(root_type, text)
    }

    /// The dialect the definitions were written in.
    pub fn dialect(&self) -> Dialect {
        self.dialect
    }

    /// The root type's normalized name, `pkg/Type`.
    pub fn root_name(&self) -> &str {
        self.root().name()
    }

    /// The root type.
    pub fn root(&self) -> &MessageType {
        // `types` is never empty: `build` always places the root first.
        &self.types[0]
    }

    /// All types the root uses (itself first), each once. [`FieldType::Message`] indexes this.
    pub fn types(&self) -> &[MessageType] {
        &self.types
    }

    /// Looks up a type by name, with or without `/msg/`.
    pub fn get(&self, type_name: &str) -> Option<&MessageType> {
        let n = normalize_type_name(type_name)?;
        self.types.iter().find(|t| t.name == n)
    }

    /// The message type a [`FieldType::Message`] refers to.
    pub fn message_type(&self, index: usize) -> Option<&MessageType> {
        self.types.get(index)
    }

    /// Decodes one payload into a value tree borrowing strings and byte arrays from it.
    ///
    /// Bytes after the message are ignored (CDR writers pad to 4 bytes).
    pub fn decode<'a>(
        &self,
        payload: &'a [u8],
        encoding: WireEncoding,
    ) -> Result<Value<'a>, DecodeError> {
        decode::decode(self, payload, encoding).map(|(v, _)| v)
    }

    /// Like [`Schema::decode`], also returning how many payload bytes the message used
    /// (CDR header included), for callers that check for trailing data.
    pub fn decode_prefix<'a>(
        &self,
        payload: &'a [u8],
        encoding: WireEncoding,
    ) -> Result<(Value<'a>, usize), DecodeError> {
        decode::decode(self, payload, encoding)
    }

    /// Checks a field path (`pose.position.x`, `transforms[0].header`, `position[2]`)
    /// against the schema without any data, and says what it designates. Indexes into
    /// variable-length arrays are not checked (they depend on the data).
    pub fn path_type(&self, path: &str) -> Result<PathType<'_>, PathError> {
        let segs = parse_path(path).ok_or_else(|| PathError::Malformed {
            path: path.to_owned(),
        })?;
        let mut cur = PathType::Message(self.root());
        let mut consumed = 0usize;
        for (seg, end) in segs {
            let prefix = || path.get(..consumed).unwrap_or(path).to_owned();
            cur = match (cur, seg) {
                (PathType::Message(m), PathSeg::Name(name)) => {
                    let f = m.field(name).ok_or_else(|| PathError::NoSuchField {
                        path: path.to_owned(),
                        field: name.to_owned(),
                        type_name: m.name.clone(),
                    })?;
                    if f.array.is_some() {
                        PathType::Array(f)
                    } else {
                        self.element_type(f)
                    }
                }
                (
                    PathType::Primitive(p @ (Primitive::Time | Primitive::Duration)),
                    PathSeg::Name(n),
                ) if n == "sec" || n == "nsec" => PathType::Primitive(if p == Primitive::Time {
                    Primitive::UInt32
                } else {
                    Primitive::Int32
                }),
                (PathType::Array(f), PathSeg::Index(i)) => {
                    if let Some(ArrayKind::Fixed(n)) = f.array {
                        if i >= n {
                            return Err(PathError::OutOfRange {
                                path: path.to_owned(),
                                prefix: prefix(),
                                index: i,
                                len: n,
                            });
                        }
                    }
                    self.element_type(f)
                }
                (_, PathSeg::Index(_)) => {
                    return Err(PathError::WrongKind {
                        path: path.to_owned(),
                        prefix: prefix(),
                        expected: "an array",
                    })
                }
                (_, PathSeg::Name(_)) => {
                    return Err(PathError::WrongKind {
                        path: path.to_owned(),
                        prefix: prefix(),
                        expected: "a message",
                    })
                }
            };
            consumed = end;
        }
        Ok(cur)
    }

    fn element_type(&self, f: &Field) -> PathType<'_> {
        match f.ty {
            FieldType::Primitive(p) => PathType::Primitive(p),
            FieldType::Message(i) => PathType::Message(&self.types[i]),
        }
    }
}

type Resolver<'r> = &'r dyn Fn(&str) -> Option<String>;

/// Resolves raw sections into indexed types, asking the resolver for missing ones.
struct Builder<'r> {
    dialect: Dialect,
    resolver: Option<Resolver<'r>>,
    /// Definitions known but not yet placed, by normalized name.
    available: HashMap<String, RawSection>,
    /// Names already asked of the resolver (each is asked at most once).
    asked: HashSet<String>,
    /// Placed types: name -> index into `placed`.
    index: HashMap<String, usize>,
    placed: Vec<RawSection>,
}

impl<'r> Builder<'r> {
    fn new(dialect: Dialect, resolver: Option<Resolver<'r>>) -> Self {
        Builder {
            dialect,
            resolver,
            available: HashMap::new(),
            asked: HashSet::new(),
            index: HashMap::new(),
            placed: Vec::new(),
        }
    }

    fn add_available(&mut self, sections: Vec<RawSection>) {
        for s in sections {
            // First definition wins; some writers repeat a dependency section.
            if !self.index.contains_key(&s.name) {
                self.available.entry(s.name.clone()).or_insert(s);
            }
        }
    }

    fn place(&mut self, section: RawSection) -> Result<usize, DefinitionError> {
        if self.placed.len() >= MAX_TYPES {
            return Err(DefinitionError::TooManyTypes { limit: MAX_TYPES });
        }
        let i = self.placed.len();
        self.index.insert(section.name.clone(), i);
        self.placed.push(section);
        Ok(i)
    }

    fn build(mut self, root_type: &str, text: &str) -> Result<Schema, DefinitionError> {
        let root = normalize_type_name(root_type.trim())
            .ok_or_else(|| DefinitionError::InvalidTypeName(root_type.to_owned()))?;
        let mut sections = match self.resolver {
            Some(resolve) if text.trim().is_empty() => {
                self.asked.insert(root.clone());
                let own = resolve(&root).ok_or_else(|| DefinitionError::MissingType {
                    type_name: root.clone(),
                    referenced_by: root.clone(),
                })?;
                parse_sections(&root, &own, self.dialect)?
            }
            _ => parse_sections(&root, text, self.dialect)?,
        };
        // parse_sections always yields the root section first.
        let root_section = sections.remove(0);
        self.place(root_section)?;
        self.add_available(sections);

        // Breadth-first over placed types, resolving each named field type.
        let mut resolved: Vec<Vec<FieldType>> = Vec::new();
        let mut t = 0;
        while t < self.placed.len() {
            let enclosing = self.placed[t].name.clone();
            let mut tys = Vec::with_capacity(self.placed[t].fields.len());
            for fi in 0..self.placed[t].fields.len() {
                let ty = match &self.placed[t].fields[fi].base {
                    RawBase::Prim(p) => FieldType::Primitive(*p),
                    RawBase::Named(written) => {
                        let written = written.clone();
                        FieldType::Message(self.resolve(&written, &enclosing)?)
                    }
                };
                tys.push(ty);
            }
            resolved.push(tys);
            t += 1;
        }

        let dialect = self.dialect;
        let names: Vec<String> = self.placed.iter().map(|s| s.name.clone()).collect();
        let mut types: Vec<MessageType> = self
            .placed
            .into_iter()
            .zip(resolved)
            .map(|(sec, tys)| {
                let fields: Vec<Field> = sec
                    .fields
                    .into_iter()
                    .zip(tys)
                    .map(|(rf, ty)| Field {
                        type_name: match ty {
                            FieldType::Primitive(p) => p.name().to_owned(),
                            FieldType::Message(i) => names[i].clone(),
                        },
                        name: rf.name,
                        ty,
                        array: rf.array,
                        string_bound: rf.string_bound,
                        default: rf.default,
                    })
                    .collect();
                let ops = fields
                    .iter()
                    .map(|f| Op {
                        elem: match f.ty {
                            FieldType::Primitive(p) => p.elem(dialect),
                            FieldType::Message(i) => Elem::Msg(i),
                        },
                        arr: match f.array {
                            None => Arr::One,
                            Some(ArrayKind::Fixed(n)) => Arr::Fixed(n),
                            Some(ArrayKind::Unbounded | ArrayKind::Bounded(_)) => Arr::Seq,
                        },
                    })
                    .collect();
                let meta = Arc::new(MessageMeta {
                    type_name: sec.name.clone().into_boxed_str(),
                    field_names: fields
                        .iter()
                        .map(|f| f.name.clone().into_boxed_str())
                        .collect(),
                });
                MessageType {
                    name: sec.name,
                    fields,
                    constants: sec.constants,
                    meta,
                    ops,
                    min_size: [0, 0],
                }
            })
            .collect();
        analyze(&mut types)?;
        Ok(Schema { dialect, types })
    }

    /// Resolves a field's type name (as written inside `enclosing`) to a placed index.
    fn resolve(&mut self, written: &str, enclosing: &str) -> Result<usize, DefinitionError> {
        let enclosing_pkg = enclosing.split_once('/').map(|(p, _)| p);
        let name = if written.contains('/') {
            normalize_type_name(written)
                .ok_or_else(|| DefinitionError::InvalidTypeName(written.to_owned()))?
        } else if self.dialect == Dialect::Ros1 && written == "Header" {
            // ROS1's one special case: a bare `Header` is always std_msgs/Header.
            "std_msgs/Header".to_owned()
        } else {
            match enclosing_pkg {
                // Unqualified names mean the enclosing type's package (ROS1 and ROS2).
                Some(pkg) => format!("{pkg}/{written}"),
                None => written.to_owned(),
            }
        };
        if let Some(&i) = self.index.get(&name) {
            return Ok(i);
        }
        if let Some(sec) = self.available.remove(&name) {
            return self.place(sec);
        }
        if let Some(resolve) = self.resolver {
            if self.asked.insert(name.clone()) {
                if let Some(text) = resolve(&name) {
                    let sections = parse_sections(&name, &text, self.dialect)?;
                    self.add_available(sections);
                    if let Some(sec) = self.available.remove(&name) {
                        return self.place(sec);
                    }
                }
            }
        }
        // A root type named without a package cannot qualify its references; accept a
        // unique section whose short name matches, as the writer evidently meant.
        if enclosing_pkg.is_none() && !written.contains('/') {
            let suffix = format!("/{written}");
            let mut candidates = self
                .available
                .keys()
                .chain(self.index.keys())
                .filter(|k| k.ends_with(&suffix))
                .cloned();
            if let (Some(only), None) = (candidates.next(), candidates.next()) {
                if let Some(&i) = self.index.get(&only) {
                    return Ok(i);
                }
                if let Some(sec) = self.available.remove(&only) {
                    return self.place(sec);
                }
            }
        }
        Err(DefinitionError::MissingType {
            type_name: name,
            referenced_by: enclosing.to_owned(),
        })
    }
}

/// Detects cycles, bounds the nesting depth and computes minimum wire sizes, with an
/// explicit stack so a hostile definition cannot overflow ours.
fn analyze(types: &mut [MessageType]) -> Result<(), DefinitionError> {
    const NEW: u8 = 0;
    const OPEN: u8 = 1;
    const DONE: u8 = 2;
    let mut state = vec![NEW; types.len()];
    let mut stack: Vec<(usize, usize)> = vec![(0, 0)];
    state[0] = OPEN;
    while let Some(top) = stack.last_mut() {
        let (t, next) = *top;
        if let Some(op) = types[t].ops.get(next) {
            top.1 += 1;
            if let Elem::Msg(c) = op.elem {
                match state[c] {
                    NEW => {
                        if stack.len() >= MAX_NESTING {
                            return Err(DefinitionError::TooDeep {
                                type_name: types[c].name.clone(),
                                limit: MAX_NESTING,
                            });
                        }
                        state[c] = OPEN;
                        stack.push((c, 0));
                    }
                    OPEN => {
                        let start = stack.iter().position(|&(s, _)| s == c).unwrap_or(0);
                        let mut cycle: Vec<String> = stack[start..]
                            .iter()
                            .map(|&(s, _)| types[s].name.clone())
                            .collect();
                        cycle.push(types[c].name.clone());
                        return Err(DefinitionError::Recursive { cycle });
                    }
                    _ => {}
                }
            }
        } else {
            // Every child is done: this type's sizes can be computed.
            let mut min = [0u64; 2];
            for op in types[t].ops.iter() {
                for (enc, m) in min.iter_mut().enumerate() {
                    let elem = match op.elem {
                        Elem::Msg(c) => types[c].min_size[enc],
                        e => e.prim_size(),
                    };
                    let field = match op.arr {
                        Arr::One => elem,
                        Arr::Fixed(n) => elem.saturating_mul(n as u64),
                        Arr::Seq => 4,
                    };
                    *m = m.saturating_add(field);
                }
            }
            if types[t].ops.is_empty() {
                // CDR gives an empty struct one dummy byte; ROS1 gives it none.
                min[1] = 1;
            }
            types[t].min_size = min;
            state[t] = DONE;
            stack.pop();
        }
    }
    Ok(())
}
