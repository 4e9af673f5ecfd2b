//! Where a key of a TOML config is: the line of a dotted key path (`cameras[1].resize.width`)
//! and the key path at a byte offset, so config errors (parse errors too) can name both.
//! Shared by the convert config and the train config.

use crate::ConfigError;

/// A toml parse error as a [`ConfigError::Parse`] with line, column and, where toml did not
/// name it, the key at the error's place.
pub fn parse_error(text: &str, source_name: &str, e: &toml::de::Error) -> ConfigError {
    let (line, column) = e.span().map(|s| line_col(text, s.start)).unwrap_or((1, 1));
    let message = e.message().trim_end();
    // toml names an unknown or missing key but not the key whose value has the wrong type:
    // prefix the key path found at the error's place.
    let message = match e.span().and_then(|s| key_at(text, s.start)) {
        Some(key) if !key.is_empty() => format!("`{key}`: {message}"),
        _ => message.to_owned(),
    };
    ConfigError::Parse {
        source_name: source_name.to_owned(),
        line,
        column,
        message,
    }
}

/// 1-based line and column of a byte offset.
pub fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let before = text.get(..offset.min(text.len())).unwrap_or("");
    let line = before.matches('\n').count() + 1;
    let column = before
        .rfind('\n')
        .map_or(before.len(), |j| before.len() - j - 1)
        + 1;
    (line, column)
}

/// The line of a key path like `cameras[1].resize.width` in the TOML text: the deepest part of
/// the path that exists (so a missing key points at its table).
pub fn locate(text: &str, key: &str) -> usize {
    use toml::de::{DeTable, DeValue};
    let Ok(root) = DeTable::parse(text) else {
        return 0;
    };
    let mut offset = None;
    let mut table: Option<&DeTable<'_>> = Some(root.get_ref());
    let mut value: Option<&DeValue<'_>> = None;
    for seg in split_key(key) {
        match seg {
            KeySeg::Name(name) => {
                let Some(t) = table else { break };
                let Some((k, v)) = t.get_key_value(name) else {
                    break;
                };
                offset = Some(k.span().start);
                value = Some(v.get_ref());
                table = v.get_ref().as_table();
            }
            KeySeg::Index(i) => {
                let Some(item) = value.and_then(|v| v.as_array()).and_then(|a| a.get(i)) else {
                    break;
                };
                offset = Some(item.span().start);
                value = Some(item.get_ref());
                table = item.get_ref().as_table();
            }
        }
    }
    offset.map_or(0, |o| line_col(text, o).0)
}

/// The dotted key path (`cameras[1].resize.width`) of the innermost key or value whose span
/// holds `offset`. Every table is searched, because a table opened by a `[header]` does not
/// span its keys.
pub fn key_at(text: &str, offset: usize) -> Option<String> {
    use toml::de::{DeTable, DeValue};
    fn walk(value: &DeValue<'_>, offset: usize, path: &str, best: &mut Option<(usize, String)>) {
        fn consider(
            span: std::ops::Range<usize>,
            offset: usize,
            p: &str,
            best: &mut Option<(usize, String)>,
        ) {
            if span.contains(&offset) && best.as_ref().is_none_or(|(len, _)| span.len() <= *len) {
                *best = Some((span.len(), p.to_owned()));
            }
        }
        match value {
            DeValue::Table(t) => {
                for (k, v) in t.iter() {
                    let p = if path.is_empty() {
                        k.get_ref().to_string()
                    } else {
                        format!("{path}.{}", k.get_ref())
                    };
                    consider(k.span(), offset, &p, best);
                    consider(v.span(), offset, &p, best);
                    walk(v.get_ref(), offset, &p, best);
                }
            }
            DeValue::Array(a) => {
                for (i, v) in a.iter().enumerate() {
                    let p = format!("{path}[{i}]");
                    consider(v.span(), offset, &p, best);
                    walk(v.get_ref(), offset, &p, best);
                }
            }
            _ => {}
        }
    }
    let root = DeTable::parse(text).ok()?;
    let mut best = None;
    walk(&DeValue::Table(root.into_inner()), offset, "", &mut best);
    best.map(|(_, p)| p)
}

enum KeySeg<'a> {
    Name(&'a str),
    Index(usize),
}

fn split_key(key: &str) -> Vec<KeySeg<'_>> {
    let mut out = Vec::new();
    for part in key.split('.') {
        let (name, rest) = part.split_at(part.find('[').unwrap_or(part.len()));
        if !name.is_empty() {
            out.push(KeySeg::Name(name));
        }
        for idx in rest.split('[').filter(|s| !s.is_empty()) {
            if let Ok(i) = idx.trim_end_matches(']').parse() {
                out.push(KeySeg::Index(i));
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn locates_keys() {
        let text = "fps = 10\n[task]\ntext = \"x\"\n\n[[cameras]]\nname = \"a\"\n\n[[cameras]]\nname = \"b\"\nresize = { width = 0, height = 4 }\n";
        assert_eq!(locate(text, "fps"), 1);
        assert_eq!(locate(text, "task.text"), 3);
        assert_eq!(locate(text, "cameras[1].name"), 9);
        assert_eq!(locate(text, "cameras[1].resize.width"), 10);
        assert_eq!(locate(text, "cameras[1].nothere"), 8);
        assert_eq!(line_col("ab\ncd", 4), (2, 2));
    }
}
