//! Line-level parsing of `.msg` text (ROS1 and ROS2 dialects) into raw, unresolved sections.
//!
//! Resolution of type names, cycle checks and layout happen later in `schema`; this module
//! only knows the syntax.

use crate::error::DefinitionError;
use crate::schema::{ArrayKind, Constant, Dialect, Primitive};

/// The element type of a field as written, before names are resolved.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum RawBase {
    Prim(Primitive),
    /// A message type name as written: `Type`, `pkg/Type` or `pkg/msg/Type`.
    Named(String),
}

#[derive(Debug, Clone)]
pub(crate) struct RawField {
    pub name: String,
    pub base: RawBase,
    pub array: Option<ArrayKind>,
    pub string_bound: Option<usize>,
    pub default: Option<String>,
    pub line: usize,
    pub text: String,
}

/// One type's definition: the root text before the first separator, or one `MSG:` section.
#[derive(Debug, Clone)]
pub(crate) struct RawSection {
    /// Normalized `pkg/Type` name.
    pub name: String,
    pub fields: Vec<RawField>,
    pub constants: Vec<Constant>,
}

enum Item {
    Field(RawField),
    Constant(Constant),
}

/// Splits a definition text into its root section (named `root_name`) and its `MSG:`
/// dependency sections, and parses every line.
pub(crate) fn parse_sections(
    root_name: &str,
    text: &str,
    dialect: Dialect,
) -> Result<Vec<RawSection>, DefinitionError> {
    let mut sections = Vec::new();
    let mut current = RawSection {
        name: root_name.to_owned(),
        fields: Vec::new(),
        constants: Vec::new(),
    };
    // After a separator line the next meaningful line must be the `MSG:` header.
    let mut want_header = false;
    // Some editors write a byte-order mark; it is not part of the first type name.
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    for (idx, line) in text.lines().enumerate() {
        let line_no = idx + 1;
        let trimmed = line.trim();
        if is_separator(trimmed) {
            want_header = true;
            continue;
        }
        if want_header {
            if trimmed.is_empty() || trimmed.starts_with('#') {
                continue;
            }
            if let Some(name) = trimmed.strip_prefix("MSG:") {
                let name = name.trim();
                let normalized = normalize_type_name(name).ok_or_else(|| {
                    syntax(
                        &current.name,
                        line_no,
                        trimmed,
                        "invalid type name in `MSG:` header",
                    )
                })?;
                sections.push(std::mem::replace(
                    &mut current,
                    RawSection {
                        name: normalized,
                        fields: Vec::new(),
                        constants: Vec::new(),
                    },
                ));
                want_header = false;
                continue;
            }
            if trimmed.starts_with("IDL:") {
                return Err(DefinitionError::Unsupported(
                    "IDL sections (ros2idl) inside a ros2msg definition".to_owned(),
                ));
            }
            return Err(syntax(
                &current.name,
                line_no,
                trimmed,
                "expected `MSG: pkg/Type` after a separator line",
            ));
        }
        match parse_line(line, dialect) {
            Ok(None) => {}
            Ok(Some(Item::Field(mut f))) => {
                if current.fields.iter().any(|g| g.name == f.name) {
                    return Err(syntax(
                        &current.name,
                        line_no,
                        trimmed,
                        "duplicate field name",
                    ));
                }
                f.line = line_no;
                f.text = trimmed.to_owned();
                current.fields.push(f);
            }
            Ok(Some(Item::Constant(c))) => current.constants.push(c),
            Err(reason) => return Err(syntax(&current.name, line_no, trimmed, reason)),
        }
    }
    // A trailing separator with no `MSG:` after it is harmless (some writers emit one).
    sections.push(current);
    Ok(sections)
}

fn syntax(type_name: &str, line: usize, text: &str, reason: &str) -> DefinitionError {
    DefinitionError::Syntax {
        type_name: type_name.to_owned(),
        line,
        text: text.to_owned(),
        reason: reason.to_owned(),
    }
}

/// A dependency separator: a line of only `=` (80 in practice; any run of 3+ is accepted
/// because nothing else in the grammar can look like that).
fn is_separator(trimmed: &str) -> bool {
    trimmed.len() >= 3 && trimmed.bytes().all(|b| b == b'=')
}

/// Normalizes `pkg/msg/Type` to `pkg/Type`; keeps `pkg/Type` and `Type`; keeps other
/// three-part names (`pkg/srv/Type_Request`) as they are, since those are distinct
/// namespaces. Returns `None` for anything that is not made of identifier parts.
pub fn normalize_type_name(name: &str) -> Option<String> {
    let parts: Vec<&str> = name.split('/').collect();
    if parts.is_empty() || parts.len() > 3 || !parts.iter().all(|p| is_ident(p)) {
        return None;
    }
    Some(match parts.as_slice() {
        [pkg, "msg", ty] => format!("{pkg}/{ty}"),
        _ => name.to_owned(),
    })
}

fn is_ident(s: &str) -> bool {
    !s.is_empty() && s.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_')
}

/// Parses one line. `Ok(None)` for blank and comment-only lines.
fn parse_line(line: &str, dialect: Dialect) -> Result<Option<Item>, &'static str> {
    let s = line.trim_start();
    if s.is_empty() || s.starts_with('#') {
        return Ok(None);
    }
    let (type_tok, rest) = split_token(s, |c| c.is_whitespace() || c == '#');
    let rest = rest.trim_start();
    if rest.is_empty() || rest.starts_with('#') {
        return Err("missing field name");
    }
    let (name, after) = split_token(rest, |c| c.is_whitespace() || c == '#' || c == '=');
    if !is_ident(name) {
        return Err("invalid field or constant name");
    }
    let after = after.trim_start();
    let (base, array, string_bound) = parse_type(type_tok, dialect)?;

    if let Some(raw_value) = after.strip_prefix('=') {
        // A constant. Only primitive, non-array types may be constants (ROS1 and ROS2 agree).
        let prim = match base {
            RawBase::Prim(p) if array.is_none() => p,
            _ => return Err("constants must have a primitive, non-array type"),
        };
        let value = match (prim, dialect) {
            // ROS1: a string constant is the rest of the line, verbatim: `#` is not a comment.
            (Primitive::String, Dialect::Ros1) => raw_value.trim().to_owned(),
            // ROS2: string constants may be quoted; `#` inside quotes is not a comment.
            (Primitive::String | Primitive::WString, Dialect::Ros2) => {
                strip_comment_quoted(raw_value)?.trim().to_owned()
            }
            _ => strip_comment_plain(raw_value).trim().to_owned(),
        };
        if value.is_empty() && !matches!(prim, Primitive::String | Primitive::WString) {
            return Err("constant without a value");
        }
        return Ok(Some(Item::Constant(Constant {
            name: name.to_owned(),
            type_name: type_tok.to_owned(),
            value,
        })));
    }

    let default = if after.is_empty() || after.starts_with('#') {
        None
    } else {
        match dialect {
            Dialect::Ros1 => return Err("unexpected text after the field name"),
            // ROS2 default value: kept as written (quotes and brackets included).
            Dialect::Ros2 => {
                let d = strip_comment_quoted(after)?.trim();
                (!d.is_empty()).then(|| d.to_owned())
            }
        }
    };
    Ok(Some(Item::Field(RawField {
        name: name.to_owned(),
        base,
        array,
        string_bound,
        default,
        line: 0,
        text: String::new(),
    })))
}

/// Splits `s` at the first char matching `stop`.
fn split_token(s: &str, stop: impl Fn(char) -> bool) -> (&str, &str) {
    match s.char_indices().find(|&(_, c)| stop(c)) {
        Some((i, _)) => s.split_at(i),
        None => (s, ""),
    }
}

fn strip_comment_plain(s: &str) -> &str {
    match s.split_once('#') {
        Some((before, _)) => before,
        None => s,
    }
}

/// Cuts `s` at the first `#` that is outside single or double quotes (backslash escapes
/// honoured inside quotes). An unterminated quote is a syntax error.
fn strip_comment_quoted(s: &str) -> Result<&str, &'static str> {
    let mut quote: Option<char> = None;
    let mut escaped = false;
    for (i, c) in s.char_indices() {
        match quote {
            Some(q) => {
                if escaped {
                    escaped = false;
                } else if c == '\\' {
                    escaped = true;
                } else if c == q {
                    quote = None;
                }
            }
            None => match c {
                '#' => return Ok(s.split_at(i).0),
                '"' | '\'' => quote = Some(c),
                _ => {}
            },
        }
    }
    if quote.is_some() {
        return Err("unterminated quoted string");
    }
    Ok(s)
}

/// Parses a type token such as `float64`, `string<=10[<=3]`, `geometry_msgs/Point[]`.
fn parse_type(
    tok: &str,
    dialect: Dialect,
) -> Result<(RawBase, Option<ArrayKind>, Option<usize>), &'static str> {
    let (base_tok, array) = match tok.split_once('[') {
        None => (tok, None),
        Some((base, arr)) => {
            let inner = arr.strip_suffix(']').ok_or("malformed array suffix")?;
            let kind = if inner.is_empty() {
                ArrayKind::Unbounded
            } else if let Some(n) = inner.strip_prefix("<=") {
                ArrayKind::Bounded(parse_size(n)?)
            } else {
                ArrayKind::Fixed(parse_size(inner)?)
            };
            (base, Some(kind))
        }
    };
    let (base_name, string_bound) = match base_tok.split_once("<=") {
        None => (base_tok, None),
        Some((b @ ("string" | "wstring"), n)) => (b, Some(parse_size(n)?)),
        Some(_) => return Err("only string and wstring can have a `<=` bound"),
    };
    if let Some(p) = Primitive::from_name(base_name, dialect) {
        return Ok((RawBase::Prim(p), array, string_bound));
    }
    if normalize_type_name(base_name).is_none() {
        return Err("invalid type name");
    }
    Ok((RawBase::Named(base_name.to_owned()), array, string_bound))
}

fn parse_size(s: &str) -> Result<usize, &'static str> {
    if s.is_empty() || !s.bytes().all(|b| b.is_ascii_digit()) {
        return Err("array or string bound is not a number");
    }
    s.parse::<usize>()
        .map_err(|_| "array or string bound is too large")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn field(line: &str, d: Dialect) -> RawField {
        match parse_line(line, d) {
            Ok(Some(Item::Field(f))) => f,
            other => panic!("not a field: {line:?}: {:?}", other.err()),
        }
    }

    fn constant(line: &str, d: Dialect) -> Constant {
        match parse_line(line, d) {
            Ok(Some(Item::Constant(c))) => c,
            other => panic!("not a constant: {line:?}: {:?}", other.err()),
        }
    }

    #[test]
    fn type_tokens() {
        let f = field("  string<=5[<=3] names  # c", Dialect::Ros2);
        assert_eq!(f.base, RawBase::Prim(Primitive::String));
        assert_eq!(f.string_bound, Some(5));
        assert_eq!(f.array, Some(ArrayKind::Bounded(3)));
        assert_eq!(f.default, None);
        let f = field("geometry_msgs/msg/Point[4] pts", Dialect::Ros2);
        assert_eq!(f.base, RawBase::Named("geometry_msgs/msg/Point".into()));
        assert_eq!(f.array, Some(ArrayKind::Fixed(4)));
        let f = field("\tfloat64[]\tv\t", Dialect::Ros1);
        assert_eq!(f.array, Some(ArrayKind::Unbounded));
        assert_eq!(f.name, "v");
        let f = field("time t#comment", Dialect::Ros1);
        assert_eq!(f.base, RawBase::Prim(Primitive::Time));
        // `time` is not a ROS2 primitive: it is a (missing) message type there.
        let f = field("time t", Dialect::Ros2);
        assert_eq!(f.base, RawBase::Named("time".into()));
    }

    #[test]
    fn constants_and_comments() {
        let c = constant(
            "string NAME=some text # not a comment in ros1",
            Dialect::Ros1,
        );
        assert_eq!(c.name, "NAME");
        assert_eq!(c.value, "some text # not a comment in ros1");
        let c = constant("string EQ = a=b=c", Dialect::Ros1);
        assert_eq!(c.name, "EQ");
        assert_eq!(c.value, "a=b=c");
        let c = constant("int32 FOO = 3 # three", Dialect::Ros1);
        assert_eq!((c.name.as_str(), c.value.as_str()), ("FOO", "3"));
        let c = constant("string S=\"quoted # hash\" # real comment", Dialect::Ros2);
        assert_eq!(c.value, "\"quoted # hash\"");
        let c = constant("string S=plain # comment", Dialect::Ros2);
        assert_eq!(c.value, "plain");
        // A `=` inside a comment does not make a constant.
        let f = field("int32 x # a=b", Dialect::Ros1);
        assert_eq!(f.name, "x");
        assert!(parse_line("# only = comment", Dialect::Ros1)
            .map(|o| o.is_none())
            .unwrap_or(false));
    }

    #[test]
    fn defaults() {
        let f = field("int32 x 5", Dialect::Ros2);
        assert_eq!(f.default.as_deref(), Some("5"));
        let f = field("float64[] v [1.0, 2.0] # c", Dialect::Ros2);
        assert_eq!(f.default.as_deref(), Some("[1.0, 2.0]"));
        let f = field("string s \"hi # there\"", Dialect::Ros2);
        assert_eq!(f.default.as_deref(), Some("\"hi # there\""));
        let f = field("string[3] s [\"\", \"a=b\", 'c']", Dialect::Ros2);
        assert_eq!(f.default.as_deref(), Some("[\"\", \"a=b\", 'c']"));
        assert!(parse_line("int32 x 5", Dialect::Ros1).is_err());
    }

    #[test]
    fn syntax_errors() {
        for bad in [
            "int32",
            "int32[ x",
            "int32[x] y",
            "int32[<=] y",
            "int32 a-b",
            "foo<=3 x",
            "int32[] C=3",
            "bad/type/name/x y",
            "string s \"unterminated",
            "int32 C=",
        ] {
            assert!(parse_line(bad, Dialect::Ros2).is_err(), "{bad:?} parsed");
        }
    }

    #[test]
    fn names() {
        assert_eq!(normalize_type_name("a/msg/B").as_deref(), Some("a/B"));
        assert_eq!(normalize_type_name("a/B").as_deref(), Some("a/B"));
        assert_eq!(normalize_type_name("B").as_deref(), Some("B"));
        assert_eq!(
            normalize_type_name("a/srv/B_Request").as_deref(),
            Some("a/srv/B_Request")
        );
        assert_eq!(normalize_type_name("a//B"), None);
        assert_eq!(normalize_type_name("../B"), None);
        assert_eq!(normalize_type_name(""), None);
    }
}
