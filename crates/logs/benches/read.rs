//! Ingest throughput: read (and decode) a whole log with `quovla-logs`, or only
//! zstd-decompress the chunks of an MCAP file as a floor to compare with.
//!
//! ```text
//! cargo bench -p quovla-logs --bench read -- decode    PATH   # open + messages() + Decoder::decode + walk
//! cargo bench -p quovla-logs --bench read -- read      PATH   # open + messages(), payload lengths only
//! cargo bench -p quovla-logs --bench read -- bare-zstd PATH   # MCAP chunk records, zstd only
//!   --min-seconds S   repeat whole passes (open included) until S seconds have gone by
//!   --check-at N      also report the walk's checksum after exactly N messages
//! ```
//!
//! (`cargo bench` runs it in `crates/logs`; relative paths not found there are taken from the
//! workspace root.)
//!
//! Prints one JSON line: `{"tool", "mode", "path", "bytes", "messages", "seconds", ...}`.
//! `bytes` is the size on disk (all files of a ROS2 bag folder); `seconds` is the wall time of
//! one pass, from before `open` to after the last message (process start and exit are not
//! included; with several `passes`, their mean); `cpu_seconds` the CPU time (user + system, all
//! threads) of one pass. `sum + len` is the checksum a peer compares.
//!
//! What "decode" touches, so that nothing is optimized away and the Python peers
//! (`bench/py_read.py`) can do the same work: every field of every message is visited; numbers
//! (also every element of numeric arrays, and ROS1 time/duration sec + nsec) are summed as
//! `f64`, strings add their byte length, byte arrays (`uint8[]`, e.g. `Image.data`) add their
//! length only (they stay borrowed slices of the payload, as Python keeps them as `bytes` /
//! `ndarray` without looking at the pixels).

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use quovla_logs::Value;

/// Sums kept by the walk over decoded values.
#[derive(Default)]
struct Touch {
    sum: f64,
    len: u64,
    fields: u64,
}

impl Touch {
    fn walk(&mut self, value: &Value<'_>) {
        self.fields += 1;
        match value {
            Value::Bool(b) => self.sum += f64::from(u8::from(*b)),
            Value::I8(x) => self.sum += f64::from(*x),
            Value::U8(x) => self.sum += f64::from(*x),
            Value::I16(x) => self.sum += f64::from(*x),
            Value::U16(x) => self.sum += f64::from(*x),
            Value::I32(x) => self.sum += f64::from(*x),
            Value::U32(x) => self.sum += f64::from(*x),
            Value::I64(x) => self.sum += *x as f64,
            Value::U64(x) => self.sum += *x as f64,
            Value::F32(x) => self.sum += f64::from(*x),
            Value::F64(x) => self.sum += *x,
            Value::String(s) => self.len += s.len() as u64,
            Value::Time { sec, nsec } => self.sum += f64::from(*sec) + f64::from(*nsec),
            Value::Duration { sec, nsec } => self.sum += f64::from(*sec) + f64::from(*nsec),
            Value::Bytes(b) => self.len += b.len() as u64,
            Value::BoolArray(v) => {
                self.sum += v.iter().map(|&b| f64::from(u8::from(b))).sum::<f64>()
            }
            Value::I8Array(v) => self.sum += v.iter().map(|&x| f64::from(x)).sum::<f64>(),
            Value::I16Array(v) => self.sum += v.iter().map(|&x| f64::from(x)).sum::<f64>(),
            Value::U16Array(v) => self.sum += v.iter().map(|&x| f64::from(x)).sum::<f64>(),
            Value::I32Array(v) => self.sum += v.iter().map(|&x| f64::from(x)).sum::<f64>(),
            Value::U32Array(v) => self.sum += v.iter().map(|&x| f64::from(x)).sum::<f64>(),
            Value::I64Array(v) => self.sum += v.iter().map(|&x| x as f64).sum::<f64>(),
            Value::U64Array(v) => self.sum += v.iter().map(|&x| x as f64).sum::<f64>(),
            Value::F32Array(v) => self.sum += v.iter().map(|&x| f64::from(x)).sum::<f64>(),
            Value::F64Array(v) => self.sum += v.iter().sum::<f64>(),
            Value::Array(items) => items.iter().for_each(|item| self.walk(item)),
            Value::Message(m) => m.values().iter().for_each(|item| self.walk(item)),
        }
    }
}

/// Size on disk: the file, or every file under a folder (a ROS2 bag).
fn disk_bytes(path: &Path) -> u64 {
    let Ok(meta) = std::fs::metadata(path) else {
        return 0;
    };
    if !meta.is_dir() {
        return meta.len();
    }
    std::fs::read_dir(path)
        .map(|entries| {
            entries
                .filter_map(Result::ok)
                .map(|e| disk_bytes(&e.path()))
                .sum()
        })
        .unwrap_or(0)
}

fn json_str(s: &str) -> String {
    let mut out = String::with_capacity(s.len() + 2);
    out.push('"');
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            c if (c as u32) < 0x20 => out.push_str(&format!("\\u{:04x}", c as u32)),
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

type Fallible<T> = Result<T, Box<dyn std::error::Error>>;

/// CPU time (user + system, all threads) of this process so far, from `/proc/self/stat`, in
/// seconds (10 ms ticks); 0 where that file is unreadable. On a shared machine it is steadier
/// than wall time, which also counts the time other processes held the cores.
fn cpu_seconds() -> f64 {
    const TICKS_PER_SECOND: f64 = 100.0; // USER_HZ, fixed by the Linux ABI
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    // Fields after the parenthesised command name: state is the first, utime the 12th.
    let Some((_, rest)) = stat.rsplit_once(')') else {
        return 0.0;
    };
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let tick = |i: usize| {
        fields
            .get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    (tick(11) + tick(12)) / TICKS_PER_SECOND
}

/// What one pass over a log found.
#[derive(Default)]
struct Pass {
    messages: u64,
    payload: u64,
    touch: Touch,
    /// `touch.sum + touch.len` after exactly `check_at` messages (to compare with a peer that
    /// read only that prefix).
    check_at: Option<f64>,
}

/// One `decode` (`decode == true`) or `read` pass: the library path a converter takes.
fn read_pass(path: &Path, decode: bool, check_at: u64) -> Fallible<(Pass, quovla_logs::LogFormat)> {
    let log = quovla_logs::open(path)?;
    let mut decoder = quovla_logs::Decoder::new();
    let mut pass = Pass::default();
    for message in log.messages()? {
        let message = message?;
        pass.messages += 1;
        pass.payload += message.data.len() as u64;
        if decode {
            let value = decoder.decode(&message)?;
            pass.touch.walk(&value);
        }
        if pass.messages == check_at {
            pass.check_at = Some(pass.touch.sum + pass.touch.len as f64);
        }
    }
    Ok((pass, log.format()))
}

/// Passes over the log until `min_seconds` have gone by (at least one); reports the time of
/// one pass (the mean).
fn read_log(path: &Path, decode: bool, opts: &Opts) -> Fallible<String> {
    let cpu_start = cpu_seconds();
    let start = Instant::now();
    let mut passes = 0u32;
    let (pass, format) = loop {
        let (pass, format) = read_pass(path, decode, opts.check_at)?;
        passes += 1;
        if start.elapsed().as_secs_f64() >= opts.min_seconds {
            break (pass, format);
        }
    };
    let seconds = start.elapsed().as_secs_f64() / f64::from(passes);
    let cpu = (cpu_seconds() - cpu_start) / f64::from(passes);
    let check_at = pass
        .check_at
        .map_or("null".to_string(), |c| format!("{c:e}"));
    Ok(format!(
        "{{\"tool\":\"quovla-logs\",\"mode\":\"{}\",\"path\":{},\"format\":\"{}\",\"bytes\":{},\"messages\":{},\"seconds\":{:.6},\"cpu_seconds\":{:.3},\"passes\":{},\"payload_bytes\":{},\"sum\":{:e},\"len\":{},\"fields\":{},\"check_at\":{},\"check_at_messages\":{}}}",
        if decode { "decode" } else { "read" },
        json_str(&path.display().to_string()),
        format,
        disk_bytes(path),
        pass.messages,
        seconds,
        cpu,
        passes,
        pass.payload,
        pass.touch.sum,
        pass.touch.len,
        pass.touch.fields,
        check_at,
        if opts.check_at == u64::MAX {
            "null".to_string()
        } else {
            opts.check_at.to_string()
        },
    ))
}

fn le_u32(b: &[u8], at: usize) -> Fallible<u32> {
    let s = b.get(at..at + 4).ok_or("chunk record too short")?;
    Ok(u32::from_le_bytes(s.try_into()?))
}

fn le_u64(b: &[u8], at: usize) -> Fallible<u64> {
    let s = b.get(at..at + 8).ok_or("chunk record too short")?;
    Ok(u64::from_le_bytes(s.try_into()?))
}

/// The floor for MCAP: walk the file's records (from the start magic to the footer), read
/// each chunk record into a reused buffer and zstd-decompress its records into another reused
/// buffer. No CRC, no record parsing, no allocation per chunk once the buffers have grown.
fn bare_zstd(path: &Path, opts: &Opts) -> Fallible<String> {
    let cpu_start = cpu_seconds();
    let start = Instant::now();
    let mut passes = 0u32;
    let line = loop {
        let line = bare_zstd_pass(path)?;
        passes += 1;
        if start.elapsed().as_secs_f64() >= opts.min_seconds {
            break line;
        }
    };
    let seconds = start.elapsed().as_secs_f64() / f64::from(passes);
    let cpu = (cpu_seconds() - cpu_start) / f64::from(passes);
    Ok(format!(
        "{{\"tool\":\"bare-zstd\",\"mode\":\"bare-zstd\",\"path\":{},\"format\":\"mcap\",\"messages\":0,\"seconds\":{seconds:.6},\"cpu_seconds\":{cpu:.3},\"passes\":{passes},{line}}}",
        json_str(&path.display().to_string()),
    ))
}

/// One pass of [`bare_zstd`]; returns its counts as JSON members.
fn bare_zstd_pass(path: &Path) -> Fallible<String> {
    const OP_FOOTER: u8 = 0x02;
    const OP_CHUNK: u8 = 0x06;
    let mut file = File::open(path)?;
    let file_len = file.metadata()?.len();
    let mut offset = 8u64; // magic
    file.seek(SeekFrom::Start(offset))?;
    let mut body = Vec::new();
    let mut out = Vec::new();
    let mut decompressor = zstd::bulk::Decompressor::new()?;
    let (mut chunks, mut compressed, mut decompressed) = (0u64, 0u64, 0u64);
    let mut checksum = 0u64;
    while offset + 9 <= file_len {
        let mut prefix = [0u8; 9];
        file.read_exact(&mut prefix)?;
        let opcode = prefix[0];
        let len = u64::from_le_bytes(prefix[1..9].try_into()?);
        offset += 9 + len;
        if opcode == OP_FOOTER {
            break;
        }
        if opcode != OP_CHUNK {
            file.seek(SeekFrom::Start(offset))?;
            continue;
        }
        body.resize(usize::try_from(len)?, 0);
        file.read_exact(&mut body)?;
        // start(8) end(8) uncompressed_size(8) uncompressed_crc(4) compression(str) records(u64 + bytes)
        let uncompressed_size = usize::try_from(le_u64(&body, 16)?)?;
        let name_len = le_u32(&body, 28)? as usize;
        let name = body
            .get(32..32 + name_len)
            .ok_or("chunk record too short")?;
        let records_at = 32 + name_len;
        let records_len = usize::try_from(le_u64(&body, records_at)?)?;
        let records = body
            .get(records_at + 8..records_at + 8 + records_len)
            .ok_or("chunk record too short")?;
        if name != b"zstd" {
            return Err(format!(
                "chunk at {} uses {:?}, not zstd",
                offset - 9 - len,
                String::from_utf8_lossy(name)
            )
            .into());
        }
        out.clear();
        out.reserve(uncompressed_size);
        let n = decompressor.decompress_to_buffer(records, &mut out)?;
        if n != uncompressed_size {
            return Err(format!("chunk decompressed to {n} bytes, not {uncompressed_size}").into());
        }
        checksum = checksum.wrapping_add(u64::from(out.last().copied().unwrap_or(0)));
        chunks += 1;
        compressed += records_len as u64;
        decompressed += n as u64;
    }
    Ok(format!(
        "\"bytes\":{},\"chunks\":{},\"compressed_bytes\":{},\"decompressed_bytes\":{},\"checksum\":{}",
        file_len,
        chunks,
        compressed,
        decompressed,
        checksum,
    ))
}

/// Command-line options.
struct Opts {
    /// Repeat whole passes until this much time has gone by.
    min_seconds: f64,
    /// Record the walk's checksum after this many messages.
    check_at: u64,
}

const USAGE: &str = "usage: cargo bench -p quovla-logs --bench read -- decode|read|bare-zstd PATH \
                     [--min-seconds S] [--check-at N]";

/// `cargo bench` runs benches in the package folder (`crates/logs`): a relative path that
/// is not found there is taken from the workspace root instead.
fn resolve(path: PathBuf) -> PathBuf {
    if path.is_relative() && !path.exists() {
        let from_root = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../..")
            .join(&path);
        if from_root.exists() {
            return from_root;
        }
    }
    path
}

fn parse_args() -> Result<(String, PathBuf, Opts), String> {
    let mut opts = Opts {
        min_seconds: 0.0,
        check_at: u64::MAX,
    };
    let mut positional = Vec::new();
    let mut args = std::env::args().skip(1);
    while let Some(arg) = args.next() {
        match arg.as_str() {
            // `cargo bench` passes `--bench` to harness-less benches.
            "--bench" => {}
            "--min-seconds" => {
                opts.min_seconds = args
                    .next()
                    .and_then(|v| v.parse().ok())
                    .ok_or("--min-seconds needs a number")?;
            }
            "--check-at" => {
                opts.check_at = args
                    .next()
                    .and_then(|v| v.parse().ok())
                    .ok_or("--check-at needs a count")?;
            }
            a if a.starts_with("--") => return Err(format!("unknown option {a}")),
            _ => positional.push(arg),
        }
    }
    match <[String; 2]>::try_from(positional) {
        Ok([mode, path]) => Ok((mode, resolve(PathBuf::from(path)), opts)),
        Err(_) => Err("expected a mode and a path".into()),
    }
}

fn main() -> ExitCode {
    let (mode, path, opts) = match parse_args() {
        Ok(parsed) => parsed,
        Err(e) => {
            eprintln!("{e}\n{USAGE}");
            return ExitCode::from(2);
        }
    };
    let result = match mode.as_str() {
        "decode" => read_log(&path, true, &opts),
        "read" => read_log(&path, false, &opts),
        "bare-zstd" => bare_zstd(&path, &opts),
        other => {
            eprintln!("unknown mode {other:?}: decode, read or bare-zstd\n{USAGE}");
            return ExitCode::from(2);
        }
    };
    match result {
        Ok(line) => {
            println!("{line}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {}: {e}", path.display());
            ExitCode::FAILURE
        }
    }
}
