//! The page: one HTML file with its pictures embedded as `data:` URIs (so it can be mailed
//! alone), a small inline stylesheet, and no script.

use base64::Engine;

use crate::model::{Block, Cell, Report, Table};

/// Escapes text for HTML element content and attribute values.
pub fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

const STYLE: &str = "
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;margin:0 auto;max-width:1160px;
padding:0 20px 40px;color:#1d1d1f;line-height:1.45}
h1{font-size:1.6em;margin:24px 0 4px}h2{margin-top:34px;border-bottom:1px solid #ddd;padding-bottom:4px}
.sub{color:#666;margin:0 0 12px}
nav{font-size:.92em;margin:8px 0 16px}nav a{margin-right:14px;color:#0b63b6;text-decoration:none}
table{border-collapse:collapse;margin:10px 0;font-size:.9em}
th,td{border:1px solid #ddd;padding:3px 8px;text-align:left;vertical-align:top}
th{background:#f4f4f6}td.num{text-align:right;font-variant-numeric:tabular-nums}
td.flag{background:#ffe2e2;color:#8a1010;font-weight:600}
figure{margin:12px 0}figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{color:#555;font-size:.9em}
.missing{background:#fff4d6;border-left:4px solid #e0a800;padding:6px 10px;margin:10px 0}
.warning{background:#ffe9e2;border-left:4px solid #d05020;padding:6px 10px;margin:10px 0}
ul.flags{background:#ffe9e2;border-left:4px solid #d05020;padding:8px 8px 8px 28px}
.ok{background:#e6f5ea;border-left:4px solid #2e9e4f;padding:6px 10px}
";

/// The whole page; `files_dir` is the folder name the PNGs are written to beside it, named
/// in each caption so a reader of the file finds them.
pub fn render(report: &Report, files_dir: &str) -> String {
    let title = format!(
        "quovla report: {} {}",
        report.subject.describe(),
        report.source.display()
    );
    let mut h = String::new();
    h.push_str("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n");
    h.push_str("<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n");
    h.push_str(&format!("<title>{}</title>\n", escape(&title)));
    h.push_str(&format!("<style>{STYLE}</style>\n</head>\n<body>\n"));
    h.push_str(&format!(
        "<h1>{}</h1>\n<p class=\"sub\">{} · <code>{}</code> · written by quovla {}</p>\n",
        escape(&format!("quovla report: {}", report.subject.describe())),
        escape(report.subject.describe()),
        escape(&report.source.display().to_string()),
        env!("CARGO_PKG_VERSION"),
    ));
    h.push_str("<nav>");
    for s in &report.sections {
        h.push_str(&format!(
            "<a href=\"#{}\">{}</a>",
            escape(&s.id),
            escape(&s.title)
        ));
    }
    h.push_str("</nav>\n");
    if report.flags.is_empty() {
        h.push_str("<p class=\"ok\">Nothing flagged.</p>\n");
    } else {
        h.push_str("<ul class=\"flags\" id=\"flags\">\n");
        for f in &report.flags {
            h.push_str(&format!("<li>{}</li>\n", escape(f)));
        }
        h.push_str("</ul>\n");
    }
    for s in &report.sections {
        h.push_str(&format!(
            "<section id=\"{}\">\n<h2>{}</h2>\n",
            escape(&s.id),
            escape(&s.title)
        ));
        for b in &s.blocks {
            block(&mut h, b, files_dir);
        }
        h.push_str("</section>\n");
    }
    h.push_str("</body>\n</html>\n");
    h
}

fn block(h: &mut String, b: &Block, files_dir: &str) {
    match b {
        Block::Text(t) => h.push_str(&format!("<p>{}</p>\n", escape(t))),
        Block::Warning(t) => h.push_str(&format!("<p class=\"warning\">{}</p>\n", escape(t))),
        Block::Missing(m) => h.push_str(&format!(
            "<p class=\"missing\"><b>Missing: {}</b> — {}</p>\n",
            escape(&m.what),
            escape(&m.reason)
        )),
        Block::Table(t) => table(h, t),
        Block::Figure(f) => {
            let data = base64::engine::general_purpose::STANDARD.encode(&f.png);
            h.push_str(&format!(
                "<figure><img src=\"data:image/png;base64,{data}\" width=\"{}\" height=\"{}\" alt=\"{}\">\
                 <figcaption>{} <small>({}/{}.png)</small></figcaption></figure>\n",
                f.width,
                f.height,
                escape(&f.caption),
                escape(&f.caption),
                escape(files_dir),
                escape(&f.name),
            ));
        }
    }
}

fn table(h: &mut String, t: &Table) {
    h.push_str("<table>\n<thead><tr>");
    for c in &t.header {
        h.push_str(&format!("<th>{}</th>", escape(c)));
    }
    h.push_str("</tr></thead>\n<tbody>\n");
    for row in &t.rows {
        h.push_str("<tr>");
        for c in row {
            cell(h, c);
        }
        h.push_str("</tr>\n");
    }
    h.push_str("</tbody>\n</table>\n");
}

fn cell(h: &mut String, c: &Cell) {
    let numeric = !c.text.is_empty()
        && c.text
            .chars()
            .all(|ch| ch.is_ascii_digit() || "+-.e %–".contains(ch));
    let class = match (c.flagged, numeric) {
        (true, _) => " class=\"flag\"",
        (false, true) => " class=\"num\"",
        (false, false) => "",
    };
    h.push_str(&format!("<td{class}>{}</td>", escape(&c.text)));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_is_escaped() {
        assert_eq!(
            escape("<script>\"a\" & 'b'</script>"),
            "&lt;script&gt;&quot;a&quot; &amp; &#39;b&#39;&lt;/script&gt;"
        );
    }
}
