//! Config parsing: errors name the key and the line; the fixture config and the JSON Schema
//! agree with the parser.

#![allow(clippy::unwrap_used)]

use std::path::Path;

use quovla_episodes::{ConfigError, ConvertConfig};

const MINIMAL: &str = r#"
[task]
text = "pick"

[[state.parts]]
topic = "/joint_states"
joints = ["a", "b"]

[action]
derive = "delta"
"#;

fn err(text: &str) -> ConfigError {
    match ConvertConfig::from_toml_str(text, "c.toml") {
        Ok(_) => panic!("should fail:\n{text}"),
        Err(e) => e,
    }
}

fn line_of(e: &ConfigError) -> usize {
    match e {
        ConfigError::Parse { line, .. } | ConfigError::Invalid { line, .. } => *line,
        ConfigError::Io { .. } => 0,
    }
}

#[test]
fn minimal_config_and_defaults() {
    let c = ConvertConfig::from_toml_str(MINIMAL, "c.toml").unwrap();
    assert_eq!(c.fps(), 10, "fps defaults to 10");
    assert_eq!(c.state_names(), ["a", "b"]);
    assert_eq!(c.action_names(), ["a.delta", "b.delta"]);
    let s = c.spec();
    assert_eq!(s.sync.max_age, 0.25);
    assert_eq!(s.on_error.stale, quovla_episodes::Policy::Skip);
    assert_eq!(s.on_error.corrupt_image, quovla_episodes::Policy::Error);
    assert_eq!(s.episodes.min_frames, 1);
}

#[test]
fn unknown_key_names_key_and_line() {
    let e = err(&format!("fsp = 10\n{MINIMAL}"));
    assert_eq!(line_of(&e), 1);
    let text = e.to_string();
    assert!(text.starts_with("c.toml:1:"), "{text}");
    assert!(text.contains("fsp"), "{text}");

    let nested = MINIMAL.replace(
        "joints = [\"a\", \"b\"]",
        "joints = [\"a\", \"b\"]\ninterpolat = true",
    );
    let e = err(&nested);
    assert!(e.to_string().contains("interpolat"), "{e}");
    let line = nested
        .lines()
        .position(|l| l.starts_with("interpolat"))
        .unwrap()
        + 1;
    assert_eq!(line_of(&e), line, "{e}");
}

#[test]
fn wrong_type_names_key_and_line() {
    let e = err(&format!("fps = \"ten\"\n{MINIMAL}"));
    assert_eq!(line_of(&e), 1, "{e}");
    assert!(e.to_string().contains("`fps`"), "{e}");

    let text = MINIMAL.replace("derive = \"delta\"", "derive = \"sideways\"");
    let e = err(&text);
    let line = text.lines().position(|l| l.starts_with("derive")).unwrap() + 1;
    assert_eq!(line_of(&e), line, "{e}");
    assert!(e.to_string().contains("action.derive"), "{e}");
    assert!(e.to_string().contains("next"), "lists the choices: {e}");

    let text = format!("{MINIMAL}\n[[cameras]]\nname = \"m\"\ntopic = \"/c\"\nresize = {{ width = \"64\", height = 64 }}\n");
    let e = err(&text);
    assert!(e.to_string().contains("cameras[0].resize.width"), "{e}");
    assert_eq!(line_of(&e), text.lines().count(), "{e}");
}

#[test]
fn missing_key_names_key_and_line() {
    let text = format!("{MINIMAL}\n[[cameras]]\nname = \"m\"\n");
    let e = err(&text);
    assert!(e.to_string().contains("missing field `topic`"), "{e}");
    assert!(e.to_string().contains("cameras"), "{e}");
    let line = line_of(&e);
    assert!(
        line > text.lines().position(|l| l == "[[cameras]]").unwrap(),
        "{e}"
    );

    let e = err("[task]\ntext = \"x\"\n[action]\nderive = \"next\"\n");
    assert!(e.to_string().contains("missing field `state`"), "{e}");
}

#[test]
fn invalid_values_name_key_and_line() {
    let cases: &[(&str, &str, &str)] = &[
        ("fps = 0\n", "`fps`", "fps = 0"),
        (
            "[sync]\nmax_age = -1.0\n",
            "`sync.max_age`",
            "max_age = -1.0",
        ),
        (
            "[[cameras]]\nname = \"m\"\ntopic = \"/c\"\nresize = { width = 0, height = 64 }\n",
            "`cameras[0].resize.width`",
            "resize = { width = 0, height = 64 }",
        ),
        (
            "[[cameras]]\nname = \"m\"\ntopic = \"/c\"\nquality = 80\n",
            "`cameras[0].quality`",
            "quality = 80",
        ),
        (
            "[[cameras]]\nname = \"m\"\ntopic = \"/c\"\n[[cameras]]\nname = \"m\"\ntopic = \"/d\"\n",
            "`cameras[1].name`",
            "name = \"m\"",
        ),
    ];
    for (extra, key, line_text) in cases {
        let text = format!("{extra}{MINIMAL}");
        let e = err(&text);
        assert!(e.to_string().contains(key), "{key}: {e}");
        let lines: Vec<&str> = text.lines().collect();
        let want = lines.iter().rposition(|l| l == line_text).unwrap() + 1;
        assert_eq!(line_of(&e), want, "{key}: {e}");
    }
    // Errors inside [[state.parts]].
    let text = MINIMAL.replace("joints = [\"a\", \"b\"]", "fields = [\"pos[3:]\"]");
    let e = err(&text);
    assert!(e.to_string().contains("state.parts[0].fields[0]"), "{e}");
    assert!(e.to_string().contains("needs an end"), "{e}");
    let want = text.lines().position(|l| l.starts_with("fields")).unwrap() + 1;
    assert_eq!(line_of(&e), want);

    let text = MINIMAL.replace(
        "joints = [\"a\", \"b\"]",
        "joints = [\"a\", \"b\"]\nnames = [\"only_one\"]",
    );
    let e = err(&text);
    assert!(e.to_string().contains("state.parts[0].names"), "{e}");
    assert!(e.to_string().contains("1 names for 2 dimensions"), "{e}");

    let text = MINIMAL.replace(
        "derive = \"delta\"",
        "derive = \"delta\"\n[[action.parts]]\ntopic = \"/cmd\"\nfields = [\"x\"]",
    );
    assert!(err(&text).to_string().contains("not both"));

    let dup = MINIMAL.replace(
        "[action]",
        "[[state.parts]]\ntopic = \"/other\"\njoints = [\"a\"]\n\n[action]",
    );
    let e = err(&dup);
    assert!(e.to_string().contains("both named `a`"), "{e}");
    assert!(e.to_string().contains("state.parts[1]"), "{e}");

    let e = err(
        "[task]\n[[state.parts]]\ntopic = \"/j\"\njoints = [\"a\"]\n[action]\nderive = \"next\"\n",
    );
    assert!(e.to_string().contains("no task source"), "{e}");
    assert_eq!(line_of(&e), 1);
}

#[test]
fn fixture_config_parses_with_expected_features() {
    let c = ConvertConfig::load(&fixtures().join("convert.toml")).unwrap();
    assert_eq!(c.fps(), 10);
    let f = c.features();
    let keys: Vec<&str> = f.features.iter().map(|f| f.key.as_str()).collect();
    assert_eq!(
        keys,
        [
            "observation.state",
            "action",
            "observation.images.main",
            "observation.images.wrist"
        ]
    );
    assert_eq!(
        f.features[0].names,
        ["joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6", "gripper"]
    );
    assert_eq!(f.features[0].shape, [7]);
    assert_eq!(f.features[1].shape, [7]);
    assert_eq!(f.features[2].shape, [64, 64, 3]);
    assert_eq!(f.features[2].names, ["height", "width", "channels"]);
    let json = f.to_lerobot_json();
    assert_eq!(json["observation.images.wrist"]["dtype"], "image");
    assert_eq!(json["observation.state"]["shape"][0], 7);
    assert_eq!(json["action"]["names"][6], "gripper");
}

#[test]
fn load_names_the_file() {
    let e = ConvertConfig::load(Path::new("/nonexistent/convert.toml")).unwrap_err();
    assert!(e.to_string().contains("/nonexistent/convert.toml"), "{e}");
}

fn fixtures() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures")
}

// --- The JSON Schema agrees with the parser ------------------------------------------------

/// `schemas/convert.schema.json`, checked with the shared checker (quovla-testkit: `type`,
/// `properties`, `additionalProperties: false`, `required`, `items`, `enum`, bounds,
/// `minItems`, `$ref` into `$defs`).
fn schema() -> serde_json::Value {
    quovla_testkit::schema::load("convert.schema.json")
}

fn toml_to_json(text: &str) -> serde_json::Value {
    let v: toml::Value = toml::from_str(text).unwrap();
    serde_json::to_value(v).unwrap()
}

#[test]
fn schema_accepts_the_fixture_config_and_every_default() {
    let schema = schema();
    let text = std::fs::read_to_string(fixtures().join("convert.toml")).unwrap();
    let errs = quovla_testkit::schema::check(&schema, &toml_to_json(&text));
    assert!(errs.is_empty(), "{errs:#?}");
    // The fully defaulted config, serialized, uses every key the parser knows: the schema
    // must know each of them too.
    let c = ConvertConfig::from_toml_str(&text, "fixtures/convert.toml").unwrap();
    let mut full = serde_json::to_value(c.spec()).unwrap();
    strip_nulls(&mut full);
    let errs = quovla_testkit::schema::check(&schema, &full);
    assert!(errs.is_empty(), "{errs:#?}");
    let reparsed: quovla_episodes::ConfigSpec = serde_json::from_value(full).unwrap();
    assert_eq!(&reparsed, c.spec());
}

#[test]
fn schema_rejects_what_the_parser_rejects() {
    let schema = schema();
    for bad in [
        format!("fsp = 1\n{MINIMAL}"),
        MINIMAL.replace("derive = \"delta\"", "derive = \"sideways\""),
        format!("{MINIMAL}\n[on_error]\nstale = \"ignore\"\n"),
        format!("{MINIMAL}\n[[cameras]]\nname = \"m\"\n"),
    ] {
        assert!(ConvertConfig::from_toml_str(&bad, "x").is_err());
        let v: Result<toml::Value, _> = toml::from_str(&bad);
        if let Ok(v) = v {
            let errs = quovla_testkit::schema::check(&schema, &serde_json::to_value(v).unwrap());
            assert!(
                !errs.is_empty(),
                "schema accepts what the parser refuses:\n{bad}"
            );
        }
    }
}

fn strip_nulls(v: &mut serde_json::Value) {
    match v {
        serde_json::Value::Object(m) => {
            m.retain(|_, x| !x.is_null());
            m.values_mut().for_each(strip_nulls);
        }
        serde_json::Value::Array(a) => a.iter_mut().for_each(strip_nulls),
        _ => {}
    }
}
