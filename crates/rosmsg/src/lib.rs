//! ROS message definitions and payloads, without a ROS install.
//!
//! Robot logs (MCAP, ROS1 bags, rosbag2) embed the text of each topic's message
//! definition. This crate parses that text — ROS1 `.msg` (`ros1msg`) or ROS2 `.msg`
//! (`ros2msg`), with its `MSG:` dependency sections — into a [`Schema`], with no
//! hard-coded list of message types, and decodes payloads (ROS1 serialization or CDR) into
//! a dynamic [`Value`] tree that borrows strings and byte arrays from the payload. Values
//! serialize to the JSON that `quovla cat` prints, and can be read by field path
//! (`pose.position.x`) for the dataset converter.
//!
//! Payloads and definitions come from files of unknown origin: decoding never panics,
//! checks every length against the bytes left before allocating, bounds nesting and the
//! size of the value tree, and reports the field path and byte offset of what went wrong.
//!
//! ```
//! use quovla_rosmsg::{Dialect, Schema, WireEncoding};
//!
//! let schema = Schema::parse("demo/Point", "float64 x\nfloat64 y\n", Dialect::Ros2)?;
//! let mut payload = vec![0, 1, 0, 0]; // CDR, little-endian
//! payload.extend(1.5f64.to_le_bytes());
//! payload.extend((-2.0f64).to_le_bytes());
//! let value = schema.decode(&payload, WireEncoding::Cdr)?;
//! assert_eq!(value.path("y").and_then(|v| v.as_f64()), Some(-2.0));
//! assert_eq!(serde_json::to_string(&value)?, r#"{"x":1.5,"y":-2.0}"#);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

mod decode;
mod error;
mod msgpath;
mod parse;
mod path;
mod schema;
mod value;

#[cfg(test)]
mod tests;

pub use error::{DecodeError, DefinitionError, PathError};
pub use msgpath::{MsgPath, MAX_SEARCH_DEPTH};
pub use parse::normalize_type_name;
pub use schema::{
    ArrayKind, Constant, Dialect, Field, FieldType, MessageType, PathType, Primitive, Schema,
    WireEncoding, MAX_NESTING, MAX_TYPES,
};
pub use value::{Message, Value};
