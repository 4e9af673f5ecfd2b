//! The JSON Schema, the struct and the committed configs agree.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use quovla_train::TrainConfig;
use serde_json::{json, Value};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn schema() -> Value {
    quovla_testkit::schema::load("train.schema.json")
}

/// The subset of JSON Schema the train schema uses, with the shared checker (quovla-testkit).
fn validate(schema: &Value, v: &Value) -> Vec<String> {
    quovla_testkit::schema::check(schema, v)
}

/// A value for every key of the schema: its default, else one that fits its type.
fn every_key(schema: &Value) -> Value {
    if let Some(props) = schema.get("properties").and_then(Value::as_object) {
        let mut o = serde_json::Map::new();
        for (k, s) in props {
            o.insert(k.clone(), every_key(s));
        }
        return Value::Object(o);
    }
    if let Some(d) = schema.get("default") {
        return d.clone();
    }
    match schema.get("type").and_then(Value::as_str) {
        Some("array") => json!(["wrist"]),
        Some("string") => json!("x"),
        Some("integer") => json!(64),
        Some("number") => json!(0.5),
        Some("boolean") => json!(true),
        _ => panic!("no value for {schema}"),
    }
}

fn json_to_toml(v: &Value) -> String {
    let t: toml::Value = serde_json::from_value(v.clone()).unwrap();
    toml::to_string(&t).unwrap()
}

#[test]
fn every_schema_key_is_accepted_and_every_struct_key_is_in_the_schema() {
    let schema = schema();
    let mut all = every_key(&schema);
    all["cameras"] = json!(["main", "wrist"]);
    assert!(validate(&schema, &all).is_empty());
    // Schema ⊆ struct: deny_unknown_fields would refuse a key the struct lacks.
    let config = TrainConfig::from_toml_str(&json_to_toml(&all), "every-key.toml").unwrap();
    // Struct ⊆ schema: the config written back has only schema keys, with valid values.
    let back: toml::Value = toml::from_str(&config.to_toml()).unwrap();
    let back = serde_json::to_value(back).unwrap();
    let errs = validate(&schema, &back);
    assert!(errs.is_empty(), "{errs:#?}");
    // Every key of the struct was set, so both sides have the same key sets.
    fn keys(v: &Value, at: &str, out: &mut Vec<String>) {
        if let Some(o) = v.as_object() {
            for (k, x) in o {
                let p = format!("{at}.{k}");
                out.push(p.clone());
                keys(x, &p, out);
            }
        }
    }
    let (mut a, mut b) = (Vec::new(), Vec::new());
    keys(&all, "", &mut a);
    keys(&back, "", &mut b);
    a.sort();
    b.sort();
    assert_eq!(a, b);
}

#[test]
fn schema_defaults_are_the_struct_defaults() {
    let schema = schema();
    let config = TrainConfig::from_toml_str("dataset = \"d\"\n", "min.toml").unwrap();
    let back: toml::Value = toml::from_str(&config.to_toml()).unwrap();
    let back = serde_json::to_value(back).unwrap();
    let mut checked = 0;
    fn walk(s: &Value, v: &Value, at: &str, checked: &mut usize) {
        for (k, sub) in s
            .get("properties")
            .and_then(Value::as_object)
            .into_iter()
            .flatten()
        {
            let p = format!("{at}.{k}");
            if let Some(d) = sub.get("default") {
                let got = &v[k];
                let same = match (d.as_f64(), got.as_f64()) {
                    (Some(x), Some(y)) => x == y,
                    _ => d == got,
                };
                assert!(same, "{p}: schema default {d}, struct default {got}");
                *checked += 1;
            }
            if sub.get("properties").is_some() {
                walk(sub, &v[k], &p, checked);
            }
        }
    }
    walk(&schema, &back, "", &mut checked);
    assert!(checked >= 40, "{checked}");
}

#[test]
fn committed_configs_parse_and_match_the_schema() {
    let schema = schema();
    let mut files = vec![
        repo().join("configs/demo.toml"),
        repo().join("configs/pi05_libero.toml"),
    ];
    let ablations: Vec<PathBuf> = std::fs::read_dir(repo().join("configs/ablations"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    for name in [
        "no_quant",
        "lq2",
        "lq6",
        "b4",
        "b16",
        "standard_ste",
        "no_dual",
        "no_constraint",
    ] {
        assert!(
            ablations.contains(&repo().join(format!("configs/ablations/{name}.toml"))),
            "{name}"
        );
    }
    files.extend(ablations);
    let main = TrainConfig::load(&repo().join("configs/pi05_libero.toml")).unwrap();
    for f in &files {
        let c = TrainConfig::load(f).unwrap_or_else(|e| panic!("{e}"));
        let text = std::fs::read_to_string(f).unwrap();
        let v = serde_json::to_value(toml::from_str::<toml::Value>(&text).unwrap()).unwrap();
        let errs = validate(&schema, &v);
        assert!(errs.is_empty(), "{}: {errs:#?}", f.display());
        let name = f.file_stem().unwrap().to_str().unwrap();
        // Each ablation differs from the main setting where its name says.
        let q = &c.quotient;
        let o = &c.objective;
        match name {
            "no_quant" => assert!(!q.enabled && !o.dual_branch),
            "lq2" => assert_eq!(q.layers, 2),
            "lq6" => assert_eq!(q.layers, 6),
            "b4" => assert_eq!(q.bits, 4),
            "b16" => assert_eq!(q.bits, 16),
            "standard_ste" => assert_eq!(q.ste, quovla_train::config::Ste::Standard),
            "no_dual" => assert!(!o.dual_branch && q.enabled),
            "no_constraint" => assert_eq!(o.lambda_tc, 0.0),
            "demo" => assert_eq!(c.preset, quovla_train::config::Preset::Tiny),
            _ => {}
        }
        if name != "demo" {
            let mut same = c.clone();
            same.output = main.output.clone();
            same.quotient = main.quotient.clone();
            same.objective = main.objective.clone();
            assert_eq!(same, main, "{name}: only quotient/objective/output differ");
        }
    }
}
