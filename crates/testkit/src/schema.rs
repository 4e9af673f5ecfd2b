//! A checker for the subset of JSON Schema (draft 2020-12) that `schemas/*.json` use, so the
//! tests can hold the schemas, the structs and the files written in step without a schema
//! library. (The full check was run with Python's `jsonschema` when the schemas were written.)
//!
//! [`check`] knows `type` (a name or a list of names), `enum`, `minimum`, `maximum`,
//! `exclusiveMinimum`, `exclusiveMaximum`, `minLength`, `minItems`, `uniqueItems`, `items`,
//! `properties`, `required`, `additionalProperties: false` and `$ref` into `#/$defs/`; other
//! keywords (`const`, `pattern`, `if`/`then`, …) are not checked. [`check_keys`] checks only
//! the key lists: `required`, and `additionalProperties: false` against `properties`.

use std::path::Path;

use serde_json::Value;

/// `schemas/<name>` of the repository, parsed.
pub fn load(name: &str) -> Value {
    let p = crate::repo().join("schemas").join(name);
    from_file(&p)
}

/// A JSON file, parsed (panics naming the file when it cannot be read or parsed).
pub fn from_file(p: &Path) -> Value {
    let bytes = std::fs::read(p).unwrap_or_else(|e| panic!("read {}: {e}", p.display()));
    serde_json::from_slice(&bytes).unwrap_or_else(|e| panic!("parse {}: {e}", p.display()))
}

/// Follows a local `$ref` (`#/$defs/<name>`) of `schema` into `root`.
fn resolve<'a>(root: &'a Value, schema: &'a Value) -> &'a Value {
    match schema.get("$ref").and_then(Value::as_str) {
        Some(r) => &root["$defs"][r.trim_start_matches("#/$defs/")],
        None => schema,
    }
}

/// Checks `doc` against the schema `root` (whose `$defs` local `$ref`s point into); one
/// message per violation, each naming where (`$` is the document).
pub fn check(root: &Value, doc: &Value) -> Vec<String> {
    check_at(root, root, doc, "$")
}

/// Checks `doc` against `schema`, a part of `root` (e.g. one of its `$defs`); messages
/// name places below `at`.
pub fn check_at(root: &Value, schema: &Value, doc: &Value, at: &str) -> Vec<String> {
    let mut errs = Vec::new();
    walk(root, schema, doc, at, &mut errs);
    errs
}

fn walk(root: &Value, schema: &Value, v: &Value, at: &str, errs: &mut Vec<String>) {
    let schema = resolve(root, schema);
    if let Some(t) = schema.get("type") {
        let types: Vec<&str> = match t {
            Value::String(s) => vec![s.as_str()],
            Value::Array(a) => a.iter().filter_map(Value::as_str).collect(),
            _ => vec![],
        };
        let ok = types.iter().any(|t| match *t {
            "object" => v.is_object(),
            "array" => v.is_array(),
            "string" => v.is_string(),
            "boolean" => v.is_boolean(),
            "integer" => v.is_i64() || v.is_u64(),
            "number" => v.is_number(),
            "null" => v.is_null(),
            _ => false,
        });
        if !ok {
            errs.push(format!("{at}: type {types:?}, got {v}"));
            return;
        }
    }
    if let Some(e) = schema.get("enum").and_then(Value::as_array) {
        if !e.contains(v) {
            errs.push(format!("{at}: {v} not in {e:?}"));
        }
    }
    let bound = |k: &str| schema.get(k).and_then(Value::as_f64);
    if let Some(x) = v.as_f64() {
        for (k, bad) in [
            ("minimum", bound("minimum").is_some_and(|m| x < m)),
            ("maximum", bound("maximum").is_some_and(|m| x > m)),
            (
                "exclusiveMinimum",
                bound("exclusiveMinimum").is_some_and(|m| x <= m),
            ),
            (
                "exclusiveMaximum",
                bound("exclusiveMaximum").is_some_and(|m| x >= m),
            ),
        ] {
            if bad {
                errs.push(format!("{at}: {x} out of bounds ({k} {})", schema[k]));
            }
        }
    }
    if let (Some(min), Some(s)) = (schema.get("minLength").and_then(Value::as_u64), v.as_str()) {
        if (s.chars().count() as u64) < min {
            errs.push(format!("{at}: shorter than {min}"));
        }
    }
    if let Some(obj) = v.as_object() {
        let props = schema.get("properties").and_then(Value::as_object);
        for r in required(schema) {
            if !obj.contains_key(r) {
                errs.push(format!("{at}: missing {r}"));
            }
        }
        for (k, x) in obj {
            match props.and_then(|p| p.get(k)) {
                Some(s) => walk(root, s, x, &format!("{at}.{k}"), errs),
                None if closed(schema) => errs.push(format!("{at}: key {k} is not in the schema")),
                None => {}
            }
        }
    }
    if let Some(arr) = v.as_array() {
        if let Some(min) = schema.get("minItems").and_then(Value::as_u64) {
            if (arr.len() as u64) < min {
                errs.push(format!("{at}: fewer than {min} items"));
            }
        }
        if schema.get("uniqueItems") == Some(&Value::Bool(true)) {
            for (i, x) in arr.iter().enumerate() {
                if arr[..i].contains(x) {
                    errs.push(format!("{at}[{i}]: duplicate"));
                }
            }
        }
        if let Some(items) = schema.get("items") {
            for (i, x) in arr.iter().enumerate() {
                walk(root, items, x, &format!("{at}[{i}]"), errs);
            }
        }
    }
}

fn required(schema: &Value) -> impl Iterator<Item = &str> {
    schema
        .get("required")
        .and_then(Value::as_array)
        .into_iter()
        .flatten()
        .filter_map(Value::as_str)
}

fn closed(schema: &Value) -> bool {
    schema.get("additionalProperties") == Some(&Value::Bool(false))
}

/// Checks only the key lists of `doc` against `schema` (a part of `root`, following local
/// `$ref`s): every `required` key is present, and where `additionalProperties` is `false`
/// every key is among `properties`; recursively for objects whose schema lists properties.
/// Values are not checked.
pub fn check_keys(root: &Value, schema: &Value, doc: &Value, at: &str) -> Vec<String> {
    let mut errs = Vec::new();
    keys(root, schema, doc, at, &mut errs);
    errs
}

fn keys(root: &Value, schema: &Value, doc: &Value, at: &str, errs: &mut Vec<String>) {
    let schema = resolve(root, schema);
    let (Some(props), Some(obj)) = (
        schema.get("properties").and_then(Value::as_object),
        doc.as_object(),
    ) else {
        return;
    };
    for req in required(schema) {
        if !obj.contains_key(req) {
            errs.push(format!("{at}: required {req:?} is not written"));
        }
    }
    for (k, v) in obj {
        match props.get(k) {
            Some(s) => keys(root, s, v, &format!("{at}.{k}"), errs),
            None if closed(schema) => {
                errs.push(format!("{at}: {k:?} is written but not in the schema"))
            }
            None => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn schema() -> Value {
        json!({
            "type": "object",
            "additionalProperties": false,
            "required": ["fps"],
            "properties": {
                "fps": { "type": "integer", "exclusiveMinimum": 0 },
                "name": { "type": ["string", "null"], "minLength": 1 },
                "cams": { "type": "array", "uniqueItems": true, "minItems": 1,
                          "items": { "$ref": "#/$defs/cam" } }
            },
            "$defs": { "cam": { "type": "object", "additionalProperties": false,
                                "properties": { "w": { "type": "integer", "maximum": 10 } } } }
        })
    }

    #[test]
    fn accepts_a_valid_document() {
        let s = schema();
        let doc = json!({ "fps": 10, "name": null, "cams": [{ "w": 3 }, { "w": 4 }] });
        assert!(check(&s, &doc).is_empty(), "{:?}", check(&s, &doc));
        assert!(check_keys(&s, &s, &doc, "$").is_empty());
    }

    #[test]
    fn names_each_violation() {
        let s = schema();
        let doc = json!({ "fsp": 1, "name": "", "cams": [{ "w": 11 }, { "w": 11 }, { "h": 1 }] });
        let errs = check(&s, &doc);
        for want in [
            "$: missing fps",
            "$: key fsp is not in the schema",
            "$.name: shorter than 1",
            "$.cams[1]: duplicate",
            "$.cams[0].w: 11 out of bounds",
            "$.cams[2]: key h is not in the schema",
        ] {
            assert!(
                errs.iter().any(|e| e.starts_with(want)),
                "{want}: {errs:#?}"
            );
        }
        let errs = check(&s, &json!({ "fps": 0 }));
        assert!(errs[0].contains("exclusiveMinimum"), "{errs:?}");
        let errs = check_keys(&s, &s, &json!({ "fsp": "x" }), "$");
        assert_eq!(errs.len(), 2, "{errs:?}");
    }
}
