//! The page model: what a report says, before it is HTML. The tests read this; the HTML
//! writer ([`crate::html`]) only lays it out.

use std::path::PathBuf;

/// What the report is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Subject {
    /// A LeRobot v3.0 frame dataset (`meta/info.json`).
    FrameDataset,
    /// A quovla chunk dataset (`meta/chunk_info.json`).
    ChunkDataset,
    /// A training run's folder (`metrics.jsonl`).
    TrainingRun,
}

impl Subject {
    /// Words for the page.
    pub fn describe(self) -> &'static str {
        match self {
            Subject::FrameDataset => "frame dataset",
            Subject::ChunkDataset => "chunk dataset",
            Subject::TrainingRun => "training run",
        }
    }
}

/// A whole report.
#[derive(Debug, Clone)]
pub struct Report {
    /// What it describes.
    pub subject: Subject,
    /// The folder it describes.
    pub source: PathBuf,
    /// Things a reader should look at first (degenerate dims, drops, a missing file…), each
    /// also said in its section.
    pub flags: Vec<String>,
    /// The sections, in page order.
    pub sections: Vec<Section>,
}

impl Report {
    /// The section with this id.
    pub fn section(&self, id: &str) -> Option<&Section> {
        self.sections.iter().find(|s| s.id == id)
    }

    /// Every figure, in page order.
    pub fn figures(&self) -> impl Iterator<Item = &Figure> {
        self.sections.iter().flat_map(|s| {
            s.blocks.iter().filter_map(|b| match b {
                Block::Figure(f) => Some(f),
                _ => None,
            })
        })
    }
}

/// One section of the page.
#[derive(Debug, Clone)]
pub struct Section {
    /// Anchor id (`overview`, `state`, `sync`…).
    pub id: String,
    /// Heading.
    pub title: String,
    /// Contents, in order.
    pub blocks: Vec<Block>,
}

impl Section {
    /// An empty section.
    pub fn new(id: &str, title: impl Into<String>) -> Section {
        Section {
            id: id.into(),
            title: title.into(),
            blocks: Vec::new(),
        }
    }

    /// The tables of the section.
    pub fn tables(&self) -> impl Iterator<Item = &Table> {
        self.blocks.iter().filter_map(|b| match b {
            Block::Table(t) => Some(t),
            _ => None,
        })
    }

    /// The figures of the section.
    pub fn figures(&self) -> impl Iterator<Item = &Figure> {
        self.blocks.iter().filter_map(|b| match b {
            Block::Figure(f) => Some(f),
            _ => None,
        })
    }

    /// The "missing" notes of the section.
    pub fn missing(&self) -> impl Iterator<Item = &Missing> {
        self.blocks.iter().filter_map(|b| match b {
            Block::Missing(m) => Some(m),
            _ => None,
        })
    }
}

/// A piece of a section.
#[derive(Debug, Clone)]
pub enum Block {
    /// A paragraph of plain text.
    Text(String),
    /// A table.
    Table(Table),
    /// A plot or picture.
    Figure(Figure),
    /// Something the page would show but could not: clearly marked, with why.
    Missing(Missing),
    /// A warning about what is shown.
    Warning(String),
}

/// A table: header and rows of cells.
#[derive(Debug, Clone, Default)]
pub struct Table {
    /// Column headings.
    pub header: Vec<String>,
    /// Rows; each as long as the header.
    pub rows: Vec<Vec<Cell>>,
}

impl Table {
    /// A table with these headings.
    pub fn new<S: Into<String>>(header: impl IntoIterator<Item = S>) -> Table {
        Table {
            header: header.into_iter().map(Into::into).collect(),
            rows: Vec::new(),
        }
    }

    /// The column named `heading`, as text, row by row.
    pub fn column(&self, heading: &str) -> Option<Vec<&str>> {
        let i = self.header.iter().position(|h| h == heading)?;
        Some(
            self.rows
                .iter()
                .map(|r| r.get(i).map_or("", |c| c.text.as_str()))
                .collect(),
        )
    }
}

/// One table cell.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Cell {
    /// Its text.
    pub text: String,
    /// Shown highlighted: the value is a problem.
    pub flagged: bool,
}

impl Cell {
    /// A plain cell.
    pub fn plain(text: impl Into<String>) -> Cell {
        Cell {
            text: text.into(),
            flagged: false,
        }
    }

    /// A highlighted cell.
    pub fn flagged(text: impl Into<String>) -> Cell {
        Cell {
            text: text.into(),
            flagged: true,
        }
    }
}

impl<S: Into<String>> From<S> for Cell {
    fn from(text: S) -> Cell {
        Cell::plain(text)
    }
}

/// A picture: PNG bytes, written beside the page and embedded in it.
#[derive(Debug, Clone)]
pub struct Figure {
    /// File stem, unique in the report (`state_hist` → `state_hist.png`).
    pub name: String,
    /// Caption under the picture (also its alt text).
    pub caption: String,
    /// The PNG.
    pub png: Vec<u8>,
    /// Pixels.
    pub width: u32,
    /// Pixels.
    pub height: u32,
}

/// A part of the report that could not be made.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Missing {
    /// What is missing (`meta/stats.json`, `the sync report`…).
    pub what: String,
    /// Why.
    pub reason: String,
}

/// A number for a table: 4 significant digits, plain notation where that reads well.
pub fn num(v: f64) -> String {
    if !v.is_finite() {
        return format!("{v}");
    }
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    if (1e-3..1e5).contains(&a) {
        let digits = (3 - a.log10().floor() as i32).max(0) as usize;
        let s = format!("{v:.digits$}");
        // Trailing zeros after the point say nothing.
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            s
        }
    } else {
        format!("{v:.3e}")
    }
}

/// A fraction as a percentage, one decimal.
pub fn percent(part: f64, whole: f64) -> String {
    if whole <= 0.0 {
        "–".into()
    } else {
        format!("{:.1} %", 100.0 * part / whole)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_read_short() {
        assert_eq!(num(0.0), "0");
        assert_eq!(num(1.5), "1.5");
        assert_eq!(num(-1.7263701355457306), "-1.726");
        assert_eq!(num(2.0), "2");
        assert_eq!(num(123.456), "123.5");
        assert_eq!(num(1e-6), "1.000e-6");
        assert_eq!(num(f64::NAN), "NaN");
        assert_eq!(percent(1.0, 4.0), "25.0 %");
        assert_eq!(percent(1.0, 0.0), "–");
    }
}
