//! Small logs made in memory for the tests: a CDR encoder for the few message types the tests
//! use, and an MCAP writer around the `mcap` crate.

#![allow(dead_code, clippy::unwrap_used, missing_docs)]

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::Path;
use std::sync::Arc;

use quovla_episodes::{extract_log, ConvertConfig, ExtractOptions, LogExtraction};
use quovla_logs::{Log, MemorySource, OpenOptions};

pub const BASE: u64 = 1_700_000_000_000_000_000;
pub const MS: u64 = 1_000_000;

const HEADER_DEFS: &str =
    "\n================================================================================\n\
MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n\
================================================================================\n\
MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";

pub fn def_with_header(body: &str) -> String {
    format!("std_msgs/Header header\n{body}{HEADER_DEFS}")
}

pub fn joint_state_def() -> String {
    def_with_header("string[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n")
}
pub fn image_def() -> String {
    def_with_header(
        "uint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n",
    )
}
pub fn compressed_def() -> String {
    def_with_header("string format\nuint8[] data\n")
}
/// `test_msgs/msg/Vec`: a header and a float64 array.
pub fn vec_def() -> String {
    def_with_header("float64[] data\n")
}
pub const STRING_DEF: &str = "string data\n";

/// A CDR (little-endian, XCDR1) payload; alignment counts from after the 4-byte header.
#[derive(Default)]
pub struct Cdr(Vec<u8>);

impl Cdr {
    pub fn new() -> Cdr {
        Cdr(vec![0, 1, 0, 0])
    }
    fn align(&mut self, n: usize) {
        while !(self.0.len() - 4).is_multiple_of(n) {
            self.0.push(0);
        }
    }
    pub fn u8(mut self, v: u8) -> Self {
        self.0.push(v);
        self
    }
    pub fn u32(mut self, v: u32) -> Self {
        self.align(4);
        self.0.extend(v.to_le_bytes());
        self
    }
    pub fn i32(mut self, v: i32) -> Self {
        self.align(4);
        self.0.extend(v.to_le_bytes());
        self
    }
    pub fn f32(mut self, v: f32) -> Self {
        self.align(4);
        self.0.extend(v.to_le_bytes());
        self
    }
    pub fn string(mut self, s: &str) -> Self {
        self = self.u32(s.len() as u32 + 1);
        self.0.extend(s.as_bytes());
        self.0.push(0);
        self
    }
    pub fn strings(mut self, v: &[&str]) -> Self {
        self = self.u32(v.len() as u32);
        for s in v {
            self = self.string(s);
        }
        self
    }
    pub fn f64s(mut self, v: &[f64]) -> Self {
        self = self.u32(v.len() as u32);
        if !v.is_empty() {
            self.align(8);
        }
        for x in v {
            self.0.extend(x.to_le_bytes());
        }
        self
    }
    pub fn bytes(mut self, v: &[u8]) -> Self {
        self = self.u32(v.len() as u32);
        self.0.extend(v);
        self
    }
    /// `std_msgs/Header` with this stamp (ns since the epoch).
    pub fn header(self, stamp_ns: u64) -> Self {
        self.i32((stamp_ns / 1_000_000_000) as i32)
            .u32((stamp_ns % 1_000_000_000) as u32)
            .string("frame")
    }
    pub fn done(self) -> Vec<u8> {
        self.0
    }
}

pub fn joint_state(stamp: u64, names: &[&str], pos: &[f64]) -> Vec<u8> {
    Cdr::new()
        .header(stamp)
        .strings(names)
        .f64s(pos)
        .f64s(&[])
        .f64s(&[])
        .done()
}

pub fn vec_msg(stamp: u64, data: &[f64]) -> Vec<u8> {
    Cdr::new().header(stamp).f64s(data).done()
}

pub fn string_msg(s: &str) -> Vec<u8> {
    Cdr::new().string(s).done()
}

pub fn image_msg(stamp: u64, w: u32, h: u32, encoding: &str, step: u32, data: &[u8]) -> Vec<u8> {
    Cdr::new()
        .header(stamp)
        .u32(h)
        .u32(w)
        .string(encoding)
        .u8(0)
        .u32(step)
        .bytes(data)
        .done()
}

pub fn compressed_msg(stamp: u64, format: &str, data: &[u8]) -> Vec<u8> {
    Cdr::new().header(stamp).string(format).bytes(data).done()
}

/// A solid-colour rgb8 image message.
pub fn rgb_image(stamp: u64, w: u32, h: u32, rgb: [u8; 3]) -> Vec<u8> {
    let data: Vec<u8> = (0..w * h).flat_map(|_| rgb).collect();
    image_msg(stamp, w, h, "rgb8", w * 3, &data)
}

/// A JPEG of a solid colour.
pub fn jpeg(w: u32, h: u32, rgb: [u8; 3]) -> Vec<u8> {
    let img = image::RgbImage::from_pixel(w, h, image::Rgb(rgb));
    quovla_episodes::image::encode(&img, quovla_episodes::image::OutputFormat::Jpeg(90)).unwrap()
}

/// Messages to write; sorted by log time when built.
#[derive(Default)]
pub struct LogBuilder {
    msgs: Vec<(String, String, String, u64, Vec<u8>)>,
    metadata: Vec<(String, BTreeMap<String, String>)>,
}

impl LogBuilder {
    pub fn new() -> Self {
        Self::default()
    }
    pub fn msg(
        &mut self,
        topic: &str,
        ty: &str,
        def: &str,
        log_t: u64,
        data: Vec<u8>,
    ) -> &mut Self {
        self.msgs
            .push((topic.into(), ty.into(), def.into(), log_t, data));
        self
    }
    pub fn metadata(&mut self, name: &str, entries: &[(&str, &str)]) -> &mut Self {
        self.metadata.push((
            name.into(),
            entries
                .iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect(),
        ));
        self
    }
    /// JointState messages with their stamp `latency` before the log time.
    pub fn joints(&mut self, log_t: u64, latency: u64, names: &[&str], pos: &[f64]) -> &mut Self {
        self.msg(
            "/joint_states",
            "sensor_msgs/msg/JointState",
            &joint_state_def(),
            log_t,
            joint_state(log_t - latency, names, pos),
        )
    }
    pub fn vec(&mut self, topic: &str, log_t: u64, stamp: u64, data: &[f64]) -> &mut Self {
        self.msg(
            topic,
            "test_msgs/msg/Vec",
            &vec_def(),
            log_t,
            vec_msg(stamp, data),
        )
    }
    pub fn image(&mut self, topic: &str, log_t: u64, data: Vec<u8>) -> &mut Self {
        self.msg(topic, "sensor_msgs/msg/Image", &image_def(), log_t, data)
    }
    pub fn compressed(&mut self, topic: &str, log_t: u64, data: Vec<u8>) -> &mut Self {
        self.msg(
            topic,
            "sensor_msgs/msg/CompressedImage",
            &compressed_def(),
            log_t,
            data,
        )
    }
    pub fn string(&mut self, topic: &str, log_t: u64, s: &str) -> &mut Self {
        self.msg(
            topic,
            "std_msgs/msg/String",
            STRING_DEF,
            log_t,
            string_msg(s),
        )
    }

    pub fn bytes(&self) -> Vec<u8> {
        let mut msgs: Vec<_> = self.msgs.iter().collect();
        msgs.sort_by_key(|m| m.3);
        let mut w = mcap::Writer::new(Cursor::new(Vec::new())).unwrap();
        let mut channels: BTreeMap<String, u16> = BTreeMap::new();
        for (topic, ty, def, log_t, data) in msgs {
            let id = match channels.get(topic) {
                Some(&id) => id,
                None => {
                    let schema = w.add_schema(ty, "ros2msg", def.as_bytes()).unwrap();
                    let id = w
                        .add_channel(schema, topic, "cdr", &BTreeMap::new())
                        .unwrap();
                    channels.insert(topic.clone(), id);
                    id
                }
            };
            w.write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: id,
                    sequence: 0,
                    log_time: *log_t,
                    publish_time: *log_t,
                },
                data,
            )
            .unwrap();
        }
        for (name, entries) in &self.metadata {
            w.write_metadata(&mcap::records::Metadata {
                name: name.clone(),
                metadata: entries.clone(),
            })
            .unwrap();
        }
        w.finish().unwrap();
        w.into_inner().into_inner()
    }

    pub fn log(&self, name: &str) -> Log {
        let bytes: Arc<[u8]> = self.bytes().into();
        Log::from_mcap_source(
            Path::new(name),
            Arc::new(MemorySource(bytes)),
            &OpenOptions::default(),
        )
        .unwrap()
    }

    pub fn extract(
        &self,
        name: &str,
        config: &ConvertConfig,
    ) -> Result<LogExtraction, quovla_episodes::EpisodeError> {
        extract_log(&self.log(name), config, &ExtractOptions::default())
    }
}

pub fn config(text: &str) -> ConvertConfig {
    match ConvertConfig::from_toml_str(text, "test.toml") {
        Ok(c) => c,
        Err(e) => panic!("config: {e}"),
    }
}

/// Decodes an encoded output image.
pub fn decode(bytes: &[u8]) -> image::RgbImage {
    image::load_from_memory(bytes).unwrap().into_rgb8()
}
