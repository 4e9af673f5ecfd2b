//! Typed errors for definition parsing, decoding and path lookup.

use thiserror::Error;

/// A message definition could not be turned into a [`Schema`](crate::Schema).
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum DefinitionError {
    /// A line of definition text is not valid `.msg` syntax.
    #[error("syntax error in the definition of `{type_name}`, line {line}: {reason}: `{text}`")]
    Syntax {
        /// The type whose section holds the line (`pkg/Type`).
        type_name: String,
        /// 1-based line number within the text that was parsed (the log's definition text,
        /// or the `.msg` text a resolver returned for `type_name`).
        line: usize,
        /// The offending line, trimmed.
        text: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A field refers to a type that is neither in the text nor found by the resolver.
    #[error("message type `{type_name}` (used by `{referenced_by}`) is not defined")]
    MissingType {
        /// The missing type, normalized to `pkg/Type`.
        type_name: String,
        /// The type that refers to it (or the root type itself when its own text is missing).
        referenced_by: String,
    },
    /// A type contains itself, directly or through other types, so it has no finite encoding.
    #[error("recursive message definition: {}", cycle.join(" -> "))]
    Recursive {
        /// The chain of types, starting and ending with the same type.
        cycle: Vec<String>,
    },
    /// Types nest deeper than the decoder allows (this bounds the decoder's recursion).
    #[error("message types nest more than {limit} levels deep (at `{type_name}`)")]
    TooDeep {
        /// The type at which the limit was passed.
        type_name: String,
        /// The nesting limit.
        limit: usize,
    },
    /// More distinct types than the parser accepts in one schema.
    #[error("more than {limit} message types in one definition")]
    TooManyTypes {
        /// The limit.
        limit: usize,
    },
    /// A type name (root or `MSG:` header) is not of the form `pkg/Type`, `pkg/msg/Type` or
    /// `Type`.
    #[error("invalid message type name `{0}`")]
    InvalidTypeName(String),
    /// The definition uses a feature or encoding this crate does not implement
    /// (e.g. `ros2idl`).
    #[error("unsupported: {0}")]
    Unsupported(String),
}

/// A payload could not be decoded with a [`Schema`](crate::Schema).
///
/// `path` names the field being decoded, e.g. `pose.position.x` or `data[3]`; it is empty
/// when the problem is the message as a whole (e.g. the CDR header). `offset` is the byte
/// offset in the payload (counting the CDR header) where the failing read started.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum DecodeError {
    /// The payload ends inside a fixed-size value.
    #[error(
        "payload ends early: {} needs {needed} bytes at offset {offset}, only {available} left",
        show_path(path)
    )]
    Truncated {
        /// Field path.
        path: String,
        /// Byte offset of the read.
        offset: usize,
        /// Bytes the value needs.
        needed: usize,
        /// Bytes left in the payload at `offset`.
        available: usize,
    },
    /// A length or element count (read from the payload, or a fixed array size from the
    /// definition) cannot fit in the bytes that are left. Checked before anything is
    /// allocated.
    #[error(
        "{} at offset {offset}: length {length} needs at least {needed} bytes, only {available} left",
        show_path(path)
    )]
    LengthTooLarge {
        /// Field path.
        path: String,
        /// Byte offset of the data the length describes.
        offset: usize,
        /// The length or count as read (or the fixed array size from the definition).
        length: u64,
        /// The minimum number of bytes that many elements occupy.
        needed: u64,
        /// Bytes left in the payload at `offset`.
        available: usize,
    },
    /// The message would expand to far more values than its size can justify: 8 per payload
    /// byte plus 65 536. Only definitions built of zero-size parts (empty ROS1 messages,
    /// `T[0]` arrays) reach it; refused to bound memory and time.
    #[error(
        "{} at offset {offset}: message expands to more than {limit} values",
        show_path(path)
    )]
    TooManyValues {
        /// Field path.
        path: String,
        /// Byte offset.
        offset: usize,
        /// The value budget that was exhausted.
        limit: usize,
    },
    /// The CDR encapsulation header names a representation this crate does not decode.
    #[error("unsupported CDR representation 0x{kind:04x} ({name})")]
    UnsupportedEncapsulation {
        /// The representation identifier (bytes 0 and 1 of the header, big-endian).
        kind: u16,
        /// Its name.
        name: &'static str,
    },
    /// Something else this crate does not decode (e.g. `wstring` in the ROS1 encoding, or an
    /// unknown message encoding name).
    #[error("unsupported: {0}")]
    Unsupported(String),
}

fn show_path(path: &str) -> String {
    if path.is_empty() {
        "the message".to_owned()
    } else {
        format!("field `{path}`")
    }
}

/// A field path does not exist in a schema (see [`Schema::path_type`](crate::Schema::path_type)).
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum PathError {
    /// The path text is malformed (e.g. `a..b`, `a[x]`, `a[1`).
    #[error("malformed field path `{path}`")]
    Malformed {
        /// The whole path.
        path: String,
    },
    /// A segment names a field the message type does not have.
    #[error("`{type_name}` has no field `{field}` (in path `{path}`)")]
    NoSuchField {
        /// The whole path.
        path: String,
        /// The missing field name.
        field: String,
        /// The message type searched.
        type_name: String,
    },
    /// A `[i]` index is applied to something that is not an array, or a `.name` to something
    /// that is not a message.
    #[error("`{prefix}` is not {expected} (in path `{path}`)")]
    WrongKind {
        /// The whole path.
        path: String,
        /// The part of the path before the failing segment.
        prefix: String,
        /// What the segment needs (`an array`, `a message`).
        expected: &'static str,
    },
    /// A `[i]` index is beyond a fixed-size array.
    #[error("index {index} is out of range for `{prefix}` ({len} elements) (in path `{path}`)")]
    OutOfRange {
        /// The whole path.
        path: String,
        /// The part of the path before the index.
        prefix: String,
        /// The index.
        index: usize,
        /// The fixed array size.
        len: usize,
    },
}
