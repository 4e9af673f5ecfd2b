//! The real sample logs under `shared/samples/` (read in place, never copied): every
//! message of the uncompressed MCAP files and ROS1 bag decodes, consumes its payload, and
//! serializes; selected values match what Python `rosbags` reads. Skipped, with a note,
//! only when the samples folder is absent and `CI` is not set (under CI that fails).
//!
//! The container walkers here are minimal test scaffolding (uncompressed chunks only); the
//! real readers live in `quovla-logs`.

use std::collections::HashMap;
use std::path::PathBuf;

use crate::{Dialect, Schema, Value, WireEncoding};

/// The shared samples folder; `None` (with a note) where this checkout has none, a failure
/// under CI (quovla_testkit::prerequisite).
fn samples_dir() -> Option<PathBuf> {
    quovla_testkit::samples()
}

fn read(path: &PathBuf) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// A little-endian cursor for the container formats.
struct Rd<'a> {
    b: &'a [u8],
    p: usize,
}

impl<'a> Rd<'a> {
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let s = self.b.get(self.p..self.p.checked_add(n)?)?;
        self.p += n;
        Some(s)
    }
    fn u16(&mut self) -> Option<u16> {
        Some(u16::from_le_bytes(self.take(2)?.try_into().ok()?))
    }
    fn u32(&mut self) -> Option<u32> {
        Some(u32::from_le_bytes(self.take(4)?.try_into().ok()?))
    }
    fn u64(&mut self) -> Option<u64> {
        Some(u64::from_le_bytes(self.take(8)?.try_into().ok()?))
    }
    fn str(&mut self) -> Option<String> {
        let n = self.u32()? as usize;
        Some(String::from_utf8_lossy(self.take(n)?).into_owned())
    }
    fn done(&self) -> bool {
        self.p >= self.b.len()
    }
}

struct Msg {
    type_name: String,
    dialect: Dialect,
    encoding: WireEncoding,
    definition: String,
    topic: String,
    data: Vec<u8>,
}

/// Schemas, channels and messages of an MCAP file whose chunks are uncompressed.
fn mcap_messages(bytes: &[u8]) -> Vec<Msg> {
    let mut schemas: HashMap<u16, (String, String, String)> = HashMap::new();
    let mut channels: HashMap<u16, (u16, String, String)> = HashMap::new();
    let mut out = Vec::new();
    fn walk(
        recs: &[u8],
        schemas: &mut HashMap<u16, (String, String, String)>,
        channels: &mut HashMap<u16, (u16, String, String)>,
        out: &mut Vec<Msg>,
    ) -> Option<()> {
        let mut r = Rd { b: recs, p: 0 };
        while !r.done() {
            let op = r.take(1)?[0];
            let len = usize::try_from(r.u64()?).ok()?;
            let body = r.take(len)?;
            let mut c = Rd { b: body, p: 0 };
            match op {
                0x03 => {
                    let id = c.u16()?;
                    let name = c.str()?;
                    let enc = c.str()?;
                    let data = c.str()?;
                    schemas.insert(id, (name, enc, data));
                }
                0x04 => {
                    let id = c.u16()?;
                    let schema = c.u16()?;
                    let topic = c.str()?;
                    let enc = c.str()?;
                    channels.insert(id, (schema, topic, enc));
                }
                0x05 => {
                    let ch = c.u16()?;
                    c.take(4 + 8 + 8)?;
                    let data = body.get(c.p..)?.to_vec();
                    let (sid, topic, enc) = channels.get(&ch)?.clone();
                    let (name, senc, def) = schemas.get(&sid)?.clone();
                    out.push(Msg {
                        type_name: name,
                        dialect: Dialect::from_encoding(&senc).ok()?,
                        encoding: WireEncoding::from_message_encoding(&enc).ok()?,
                        definition: def,
                        topic,
                        data,
                    });
                }
                0x06 => {
                    c.take(8 + 8 + 8 + 4)?;
                    let compression = c.str()?;
                    let n = usize::try_from(c.u64()?).ok()?;
                    let inner = c.take(n)?;
                    assert_eq!(
                        compression, "",
                        "test walker reads uncompressed chunks only"
                    );
                    walk(inner, schemas, channels, out)?;
                }
                _ => {}
            }
        }
        Some(())
    }
    let body = bytes
        .get(8..bytes.len().saturating_sub(8))
        .unwrap_or_default();
    walk(body, &mut schemas, &mut channels, &mut out);
    out
}

/// Header fields of a ROS1 bag record (`name=value` entries).
fn bag_fields(h: &[u8]) -> HashMap<String, Vec<u8>> {
    let mut r = Rd { b: h, p: 0 };
    let mut out = HashMap::new();
    while !r.done() {
        let Some(n) = r.u32() else { break };
        let Some(f) = r.take(n as usize) else { break };
        if let Some(eq) = f.iter().position(|&b| b == b'=') {
            out.insert(
                String::from_utf8_lossy(&f[..eq]).into_owned(),
                f[eq + 1..].to_vec(),
            );
        }
    }
    out
}

/// Messages of a ROS1 bag v2.0 whose chunks are uncompressed.
fn bag_messages(bytes: &[u8]) -> Vec<Msg> {
    let mut conns: HashMap<u32, (String, String, String)> = HashMap::new();
    let mut out = Vec::new();
    fn walk(
        recs: &[u8],
        conns: &mut HashMap<u32, (String, String, String)>,
        out: &mut Vec<Msg>,
    ) -> Option<()> {
        let mut r = Rd { b: recs, p: 0 };
        while !r.done() {
            let hl = r.u32()? as usize;
            let header = bag_fields(r.take(hl)?);
            let dl = r.u32()? as usize;
            let data = r.take(dl)?;
            let text = |m: &HashMap<String, Vec<u8>>, k: &str| {
                String::from_utf8_lossy(m.get(k).map(Vec::as_slice).unwrap_or_default())
                    .into_owned()
            };
            match header.get("op").and_then(|o| o.first()) {
                Some(0x05) => {
                    assert_eq!(
                        text(&header, "compression"),
                        "none",
                        "uncompressed chunks only"
                    );
                    walk(data, conns, out)?;
                }
                Some(0x07) => {
                    let id = u32::from_le_bytes(header.get("conn")?.as_slice().try_into().ok()?);
                    let d = bag_fields(data);
                    conns.insert(
                        id,
                        (
                            text(&d, "type"),
                            text(&d, "message_definition"),
                            text(&header, "topic"),
                        ),
                    );
                }
                Some(0x02) => {
                    let id = u32::from_le_bytes(header.get("conn")?.as_slice().try_into().ok()?);
                    let (ty, def, topic) = conns.get(&id)?.clone();
                    out.push(Msg {
                        type_name: ty,
                        dialect: Dialect::Ros1,
                        encoding: WireEncoding::Ros1,
                        definition: def,
                        topic,
                        data: data.to_vec(),
                    });
                }
                _ => {}
            }
        }
        Some(())
    }
    let body = bytes.get(13..).unwrap_or_default();
    walk(body, &mut conns, &mut out);
    out
}

/// Decodes every message; returns the decoded JSON of the first message of each topic.
fn decode_all(log: &str, msgs: &[Msg]) -> HashMap<String, serde_json::Value> {
    let mut schemas: HashMap<(String, String), Schema> = HashMap::new();
    let mut first = HashMap::new();
    for m in msgs {
        let key = (m.type_name.clone(), m.definition.clone());
        let schema = schemas.entry(key).or_insert_with(|| {
            Schema::parse(&m.type_name, &m.definition, m.dialect)
                .unwrap_or_else(|e| panic!("{log}: {}: {e}", m.type_name))
        });
        let (v, used) = schema
            .decode_prefix(&m.data, m.encoding)
            .unwrap_or_else(|e| panic!("{log}: {} ({}): {e}", m.topic, m.type_name));
        let slack = m.data.len() - used;
        match m.encoding {
            WireEncoding::Ros1 => assert_eq!(slack, 0, "{log}: {}", m.topic),
            WireEncoding::Cdr => assert!(slack < 4, "{log}: {}: {slack} bytes left", m.topic),
        }
        let j = serde_json::to_value(&v).unwrap_or_else(|e| panic!("{e}"));
        first.entry(m.topic.clone()).or_insert(j);
    }
    first
}

#[test]
fn sample_mcap_ros1_profile() {
    let Some(dir) = samples_dir() else { return };
    let msgs = mcap_messages(&read(&dir.join("mcap-crate/uncompressed.mcap")));
    // expected.json: 52 /diagnostics + 774 /tf.
    assert_eq!(msgs.len(), 826);
    let first = decode_all("uncompressed.mcap", &msgs);
    let tf = &first["/tf"];
    assert_eq!(
        tf["transforms"][0]["header"]["stamp"],
        serde_json::json!({"sec": 1490149580, "nsec": 117017840})
    );
    assert_eq!(tf["transforms"][0]["child_frame_id"], "radar");
    assert_eq!(tf["transforms"][0]["transform"]["translation"]["x"], 3.835);
    assert!(first["/diagnostics"]["status"].is_array());
}

#[test]
fn sample_mcap_ros2_profile() {
    let Some(dir) = samples_dir() else { return };
    let msgs = mcap_messages(&read(
        &dir.join("rosbags-rs/test_bag_mcap/test_bag_mcap.mcap"),
    ));
    assert_eq!(msgs.len(), 188);
    let first = decode_all("test_bag_mcap.mcap", &msgs);
    assert_eq!(first.len(), 94);
    let js = &first["/test/sensor_msgs/joint_state"];
    assert_eq!(
        js["name"],
        serde_json::json!(["joint1", "joint2", "joint3"])
    );
    assert_eq!(js["position"], serde_json::json!([0.1, 0.2, 0.3]));
    assert_eq!(first["/test/std_msgs/empty"], serde_json::json!({}));

    let msgs = mcap_messages(&read(
        &dir.join("rosbag2/rosbag2_tests/resources/mcap/cdr_test/cdr_test_0.mcap"),
    ));
    assert_eq!(msgs.len(), 7);
    let first = decode_all("cdr_test_0.mcap", &msgs);
    assert_eq!(first["/test_topic"]["int32_value"], 123);
    assert_eq!(
        first["/array_topic"]["string_values"],
        serde_json::json!(["Complex Hello1", "Complex Hello2", "Complex Hello3"])
    );
}

#[test]
fn sample_ros1_bag() {
    let Some(dir) = samples_dir() else { return };
    let msgs = bag_messages(&read(&dir.join("rosbag.js/example.bag")));
    let total: usize = [10, 2688, 1, 357, 1351, 1344, 208, 1344, 1344].iter().sum();
    assert_eq!(msgs.len(), total);
    let first = decode_all("example.bag", &msgs);
    let pose = &first["/turtle1/pose"];
    assert_eq!(pose["x"].as_f64().map(|x| x as f32), Some(5.544_444_6_f32));
    assert_eq!(first["/rosout"]["msg"], "Subscribing to /rosout");
    assert_eq!(
        first["/rosout"]["header"]["stamp"],
        serde_json::json!({"sec": 1396293887, "nsec": 843869098})
    );
    assert_eq!(first["/rosout"]["topics"], serde_json::json!(["/rosout"]));
}

fn close(a: &serde_json::Value, b: &serde_json::Value) -> bool {
    use serde_json::Value as J;
    match (a, b) {
        (J::Number(x), J::Number(y)) => match (x.as_f64(), y.as_f64()) {
            _ if x == y => true,
            (Some(x), Some(y)) => x == y || (x - y).abs() <= 1e-12 * x.abs().max(y.abs()),
            _ => false,
        },
        (J::Array(x), J::Array(y)) => {
            x.len() == y.len() && x.iter().zip(y).all(|(a, b)| close(a, b))
        }
        (J::Object(x), J::Object(y)) => {
            x.len() == y.len()
                && x.iter()
                    .zip(y.iter())
                    .all(|((ka, va), (kb, vb))| ka == kb && close(va, vb))
        }
        _ => a == b,
    }
}

/// Compares with Python `rosbags` on every record of a file written by
/// `tools/xcheck.py` (set `QUOVLA_ROSMSG_XCHECK` to its path).
#[test]
#[ignore = "needs a file from tools/xcheck.py"]
fn xcheck_against_rosbags() {
    let Ok(path) = std::env::var("QUOVLA_ROSMSG_XCHECK") else {
        eprintln!("note: set QUOVLA_ROSMSG_XCHECK to the output of tools/xcheck.py");
        return;
    };
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let (mut same, mut refused_by_rosbags, mut mismatches) = (0, 0, Vec::new());
    for line in text.lines() {
        let rec: serde_json::Value = serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}"));
        let field = |k: &str| rec[k].as_str().unwrap_or_default().to_owned();
        let dialect = Dialect::from_encoding(&field("dialect")).unwrap_or_else(|e| panic!("{e}"));
        let enc = WireEncoding::from_message_encoding(&field("encoding"))
            .unwrap_or_else(|e| panic!("{e}"));
        let payload = super::util::hex(&field("payload"));
        let who = format!("{} {}", field("log"), field("type"));
        let got: Result<(Value<'_>, usize), String> =
            Schema::parse(&field("type"), &field("definition"), dialect)
                .map_err(|e| e.to_string())
                .and_then(|s| s.decode_prefix(&payload, enc).map_err(|e| e.to_string()));
        let expected = &rec["expected"];
        if expected.get("error").is_some() && expected.as_object().map(|o| o.len()) == Some(1) {
            refused_by_rosbags += 1;
            let note = match &got {
                Ok((_, used)) => format!(
                    "we decode it, leaving {} of {} bytes",
                    payload.len() - used,
                    payload.len()
                ),
                Err(e) => format!("we refuse too: {e}"),
            };
            eprintln!("rosbags refused {who} ({}); {note}", expected["error"]);
            continue;
        }
        match got {
            Ok((v, _)) => {
                let j = serde_json::to_value(&v).unwrap_or_else(|e| panic!("{e}"));
                if close(&j, expected) {
                    same += 1;
                } else {
                    mismatches.push(format!("{who}:\n  ours  {j}\n  theirs {expected}"));
                }
            }
            Err(e) => mismatches.push(format!("{who}: {e}")),
        }
    }
    eprintln!(
        "xcheck: {same} identical, {refused_by_rosbags} refused by rosbags, {} mismatches",
        mismatches.len()
    );
    assert!(mismatches.is_empty(), "{}", mismatches.join("\n"));
    assert!(same > 0);
}
