//! `quovla inspect`: what is in a log, exactly (every message is read; nothing is taken on
//! trust from an index).

use std::io::Write;
use std::path::Path;
use std::process::ExitCode;

use anyhow::Context;
use serde::Serialize;

use crate::timefmt;

#[derive(Serialize)]
struct InspectJson<'a> {
    path: String,
    format: &'a str,
    start_ns: Option<u64>,
    end_ns: Option<u64>,
    message_count: u64,
    topics: Vec<TopicJson<'a>>,
}

#[derive(Serialize)]
struct TopicJson<'a> {
    name: &'a str,
    #[serde(rename = "type")]
    message_type: &'a str,
    encoding: &'a str,
    count: u64,
    first_ns: Option<u64>,
    last_ns: Option<u64>,
    frequency_hz: Option<f64>,
}

pub fn run(path: &Path, json: bool) -> anyhow::Result<ExitCode> {
    let log = quovla_logs::open(path)?;
    let summary = quovla_logs::summarize(&log)?;
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    if json {
        let doc = InspectJson {
            path: path.display().to_string(),
            format: summary.format.as_str(),
            start_ns: summary.start_ns,
            end_ns: summary.end_ns,
            message_count: summary.message_count,
            topics: summary
                .topics
                .iter()
                .map(|t| TopicJson {
                    name: &t.name,
                    message_type: &t.message_type,
                    encoding: &t.encoding,
                    count: t.count,
                    first_ns: t.first_ns,
                    last_ns: t.last_ns,
                    frequency_hz: t.frequency_hz,
                })
                .collect(),
        };
        serde_json::to_writer(&mut out, &doc).context("writing JSON")?;
        writeln!(out)?;
    } else {
        print_human(&mut out, path, &summary)?;
    }
    out.flush()?;
    if let Some(error) = &summary.error {
        eprintln!(
            "error: the log is damaged; the counts above cover the {} messages read before: {error}",
            summary.message_count
        );
        return Ok(ExitCode::from(1));
    }
    Ok(ExitCode::SUCCESS)
}

fn print_human(
    out: &mut impl Write,
    path: &Path,
    summary: &quovla_logs::LogSummary,
) -> std::io::Result<()> {
    let d = &summary.details;
    writeln!(out, "path:        {}", path.display())?;
    let mut format = summary.format.to_string();
    let extras: Vec<String> = [
        d.profile.as_ref().map(|p| format!("profile {p}")),
        d.library.as_ref().map(|l| format!("written by {l}")),
    ]
    .into_iter()
    .flatten()
    .collect();
    if !extras.is_empty() {
        format.push_str(&format!(" ({})", extras.join(", ")));
    }
    writeln!(out, "format:      {format}")?;
    if d.files.len() > 1 {
        writeln!(out, "files:       {}", d.files.len())?;
        for f in &d.files {
            writeln!(out, "             {}", f.display())?;
        }
    }
    writeln!(out, "messages:    {}", summary.message_count)?;
    if let (Some(start), Some(end)) = (summary.start_ns, summary.end_ns) {
        writeln!(
            out,
            "start:       {} ({})",
            timefmt::utc(start),
            timefmt::seconds(start)
        )?;
        writeln!(
            out,
            "end:         {} ({})",
            timefmt::utc(end),
            timefmt::seconds(end)
        )?;
        writeln!(out, "duration:    {}", timefmt::duration(end - start))?;
    }
    if !d.compression.is_empty() {
        let parts: Vec<String> = d
            .compression
            .iter()
            .map(|(k, v)| format!("{k}: {v}"))
            .collect();
        writeln!(out, "compression: {}", parts.join(", "))?;
    }
    if d.chunk_count > 0 {
        writeln!(out, "chunks:      {}", d.chunk_count)?;
    }
    let index = if d.indexed {
        "indexed"
    } else {
        "not indexed (read by a linear scan)"
    };
    writeln!(out, "index:       {index}")?;
    if let Some(problem) = &d.index_problem {
        writeln!(out, "             the index was not used: {problem}")?;
    }
    let name_width = summary
        .topics
        .iter()
        .map(|t| t.name.len())
        .max()
        .unwrap_or(0);
    let type_width = summary
        .topics
        .iter()
        .map(|t| t.message_type.len())
        .max()
        .unwrap_or(0);
    writeln!(out, "topics:      {}", summary.topics.len())?;
    for t in &summary.topics {
        let rate = t
            .frequency_hz
            .map_or_else(|| "-".to_string(), |f| format!("{f:.2} Hz"));
        let gap = t.max_gap_ns.map_or_else(String::new, |g| {
            format!("  max gap {}", timefmt::duration(g))
        });
        let mut notes = Vec::new();
        if t.latched {
            notes.push("latched".to_string());
        }
        if t.channel_count > 1 {
            notes.push(format!("{} connections", t.channel_count));
        }
        let notes = if notes.is_empty() {
            String::new()
        } else {
            format!("  ({})", notes.join(", "))
        };
        writeln!(
            out,
            "  {:name_width$}  {:type_width$}  {:>8} msgs  {:>10}  {}  {:>10} B{gap}{notes}",
            t.name, t.message_type, t.count, rate, t.encoding, t.bytes
        )?;
    }
    if !d.attachments.is_empty() {
        writeln!(out, "attachments: {}", d.attachments.len())?;
        for a in &d.attachments {
            writeln!(
                out,
                "  {}  {}  {} B  at {}",
                a.name,
                a.media_type,
                a.size,
                timefmt::seconds(a.log_time_ns)
            )?;
        }
    }
    if !d.metadata.is_empty() {
        writeln!(out, "metadata:    {}", d.metadata.len())?;
        for m in &d.metadata {
            let entries: Vec<String> = m.entries.iter().map(|(k, v)| format!("{k}={v}")).collect();
            writeln!(out, "  {}: {}", m.name, entries.join(", "))?;
        }
    }
    Ok(())
}
