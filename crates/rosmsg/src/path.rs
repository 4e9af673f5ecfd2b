//! Field path syntax shared by [`Value::path`](crate::Value::path) and
//! [`Schema::path_type`](crate::Schema::path_type): `a.b[3].c`, `[0].x`, `position[2]`.

/// One step of a path.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum PathSeg<'p> {
    Name(&'p str),
    Index(usize),
}

/// Splits a path into segments, each with the byte offset where it ends (for error
/// messages). The empty path is the value itself. `None` if malformed.
pub(crate) fn parse_path(path: &str) -> Option<Vec<(PathSeg<'_>, usize)>> {
    let mut out = Vec::new();
    if path.is_empty() {
        return Some(out);
    }
    let mut offset = 0;
    for (k, part) in path.split('.').enumerate() {
        let (name, mut rest) = match part.find('[') {
            Some(j) => part.split_at(j),
            None => (part, ""),
        };
        if name.is_empty() {
            // Only the first part may start with an index (`[0].x` on an array value).
            if k != 0 || rest.is_empty() {
                return None;
            }
        } else {
            if !name.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_') {
                return None;
            }
            out.push((PathSeg::Name(name), offset + name.len()));
        }
        let mut end = offset + name.len();
        while !rest.is_empty() {
            let inner = rest.strip_prefix('[')?;
            let close = inner.find(']')?;
            let digits = inner.get(..close)?;
            if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
                return None;
            }
            let index = digits.parse().ok()?;
            end += close + 2;
            out.push((PathSeg::Index(index), end));
            rest = inner.get(close + 1..)?;
        }
        offset += part.len() + 1;
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn segs(p: &str) -> Option<Vec<PathSeg<'_>>> {
        parse_path(p).map(|v| v.into_iter().map(|(s, _)| s).collect())
    }

    #[test]
    fn paths() {
        use PathSeg::*;
        assert_eq!(segs(""), Some(vec![]));
        assert_eq!(
            segs("pose.position.x"),
            Some(vec![Name("pose"), Name("position"), Name("x")])
        );
        assert_eq!(
            segs("a.b[3].c"),
            Some(vec![Name("a"), Name("b"), Index(3), Name("c")])
        );
        assert_eq!(segs("[0][1].x"), Some(vec![Index(0), Index(1), Name("x")]));
        let ends: Vec<usize> = parse_path("ab.cd[12].e")
            .unwrap_or_default()
            .into_iter()
            .map(|(_, e)| e)
            .collect();
        assert_eq!(ends, vec![2, 5, 9, 11]);
        for bad in [
            "a.", ".a", "a..b", "a[", "a[]", "a[x]", "a[1]b", "a-b", "a.[1]", "a[-1]",
        ] {
            assert_eq!(segs(bad), None, "{bad}");
        }
    }
}
