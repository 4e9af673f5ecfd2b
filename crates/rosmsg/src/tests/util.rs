//! Test helpers: a tiny payload writer (ROS1 and CDR, both byte orders), hex decoding.

use crate::{Dialect, Schema, Value, WireEncoding};

/// Writes payloads the way ROS1 and CDR writers do, so tests can state values, not bytes.
pub struct Writer {
    pub buf: Vec<u8>,
    cdr: bool,
    be: bool,
}

impl Writer {
    pub fn ros1() -> Writer {
        Writer {
            buf: Vec::new(),
            cdr: false,
            be: false,
        }
    }

    pub fn cdr_le() -> Writer {
        Writer {
            buf: vec![0, 1, 0, 0],
            cdr: true,
            be: false,
        }
    }

    pub fn cdr_be() -> Writer {
        Writer {
            buf: vec![0, 0, 0, 0],
            cdr: true,
            be: true,
        }
    }

    pub fn cdr(be: bool) -> Writer {
        if be {
            Writer::cdr_be()
        } else {
            Writer::cdr_le()
        }
    }

    pub fn align(&mut self, n: usize) -> &mut Self {
        if self.cdr {
            while !(self.buf.len() - 4).is_multiple_of(n) {
                self.buf.push(0);
            }
        }
        self
    }

    fn num(&mut self, le: &[u8], be: &[u8]) -> &mut Self {
        self.align(le.len().min(8));
        self.buf.extend_from_slice(if self.be { be } else { le });
        self
    }

    pub fn u8(&mut self, v: u8) -> &mut Self {
        self.buf.push(v);
        self
    }
    pub fn i8(&mut self, v: i8) -> &mut Self {
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }
    pub fn bool(&mut self, v: bool) -> &mut Self {
        self.u8(u8::from(v))
    }
    pub fn i16(&mut self, v: i16) -> &mut Self {
        self.num(&v.to_le_bytes(), &v.to_be_bytes())
    }
    pub fn u16(&mut self, v: u16) -> &mut Self {
        self.num(&v.to_le_bytes(), &v.to_be_bytes())
    }
    pub fn i32(&mut self, v: i32) -> &mut Self {
        self.num(&v.to_le_bytes(), &v.to_be_bytes())
    }
    pub fn u32(&mut self, v: u32) -> &mut Self {
        self.num(&v.to_le_bytes(), &v.to_be_bytes())
    }
    pub fn i64(&mut self, v: i64) -> &mut Self {
        self.num(&v.to_le_bytes(), &v.to_be_bytes())
    }
    pub fn u64(&mut self, v: u64) -> &mut Self {
        self.num(&v.to_le_bytes(), &v.to_be_bytes())
    }
    pub fn f32(&mut self, v: f32) -> &mut Self {
        self.num(&v.to_le_bytes(), &v.to_be_bytes())
    }
    pub fn f64(&mut self, v: f64) -> &mut Self {
        self.num(&v.to_le_bytes(), &v.to_be_bytes())
    }
    /// A string: CDR counts and writes the NUL terminator, ROS1 does not.
    pub fn str(&mut self, s: &str) -> &mut Self {
        let n = s.len() + usize::from(self.cdr);
        self.u32(n as u32);
        self.buf.extend_from_slice(s.as_bytes());
        if self.cdr {
            self.buf.push(0);
        }
        self
    }
    pub fn bytes(&mut self, b: &[u8]) -> &mut Self {
        self.buf.extend_from_slice(b);
        self
    }
    pub fn done(&mut self) -> Vec<u8> {
        std::mem::take(&mut self.buf)
    }
}

pub fn hex(s: &str) -> Vec<u8> {
    let s: Vec<u8> = s.bytes().filter(|b| b.is_ascii_hexdigit()).collect();
    s.chunks(2)
        .map(|p| u8::from_str_radix(std::str::from_utf8(p).unwrap_or("00"), 16).unwrap_or(0))
        .collect()
}

pub fn schema(root: &str, text: &str, d: Dialect) -> Schema {
    match Schema::parse(root, text, d) {
        Ok(s) => s,
        Err(e) => panic!("definition of {root} failed: {e}"),
    }
}

pub fn decode<'a>(s: &Schema, payload: &'a [u8], enc: WireEncoding) -> Value<'a> {
    match s.decode(payload, enc) {
        Ok(v) => v,
        Err(e) => panic!("decode of {} failed: {e}", s.root_name()),
    }
}

pub fn json(v: &Value<'_>) -> serde_json::Value {
    match serde_json::to_value(v) {
        Ok(j) => j,
        Err(e) => panic!("serialize failed: {e}"),
    }
}

pub fn f64_at(v: &Value<'_>, path: &str) -> f64 {
    match v.path(path).and_then(|x| x.as_f64()) {
        Some(x) => x,
        None => panic!("no number at {path}"),
    }
}

pub fn str_at(v: &Value<'_>, path: &str) -> String {
    match v.path(path) {
        Some(x) => x
            .as_str()
            .map(str::to_owned)
            .unwrap_or_else(|| panic!("{path} not a string")),
        None => panic!("no value at {path}"),
    }
}
