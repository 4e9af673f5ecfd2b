//! Per-dimension summaries and histograms of a vector feature (state, action), in two passes
//! over the rows: the first finds each dim's range, the second counts the bins. Memory is a
//! few numbers per dim, whatever the number of frames.

use quovla_stats::is_degenerate;

use crate::error::Result;
use crate::model::{num, percent, Block, Cell, Section, Table};
use crate::plot::{self, Hist, Marker};

/// Bins of each histogram.
pub(crate) const BINS: usize = 40;
/// Dims drawn (the table lists them all): beyond this the picture is too large to read.
pub(crate) const MAX_PLOTTED_DIMS: usize = 64;

/// Pass 1: range, mean and spread of each dim, from the data itself.
#[derive(Debug, Clone)]
pub(crate) struct Summary {
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    sum: Vec<f64>,
    sumsq: Vec<f64>,
    /// Finite values per dim.
    pub n: Vec<u64>,
    /// NaN/±inf values per dim (left out of everything else).
    pub nonfinite: Vec<u64>,
}

impl Summary {
    pub fn new(dim: usize) -> Summary {
        Summary {
            min: vec![f64::INFINITY; dim],
            max: vec![f64::NEG_INFINITY; dim],
            sum: vec![0.0; dim],
            sumsq: vec![0.0; dim],
            n: vec![0; dim],
            nonfinite: vec![0; dim],
        }
    }

    pub fn dim(&self) -> usize {
        self.min.len()
    }

    /// One row (its first `dim` values).
    pub fn add(&mut self, row: &[f32]) {
        for (d, &v) in row.iter().take(self.dim()).enumerate() {
            let v = f64::from(v);
            if !v.is_finite() {
                self.nonfinite[d] += 1;
                continue;
            }
            self.min[d] = self.min[d].min(v);
            self.max[d] = self.max[d].max(v);
            self.sum[d] += v;
            self.sumsq[d] += v * v;
            self.n[d] += 1;
        }
    }

    pub fn mean(&self, d: usize) -> f64 {
        self.sum[d] / self.n[d].max(1) as f64
    }

    pub fn std(&self, d: usize) -> f64 {
        let n = self.n[d].max(1) as f64;
        let m = self.sum[d] / n;
        (self.sumsq[d] / n - m * m).max(0.0).sqrt()
    }
}

/// Pass 2: the bins over each dim's range, and how many values fall outside a given range
/// (the normalization's).
#[derive(Debug, Clone)]
pub(crate) struct Histograms {
    lo: Vec<f64>,
    hi: Vec<f64>,
    pub bins: Vec<Vec<u64>>,
    range: Option<(Vec<f64>, Vec<f64>)>,
    /// Values below / above `range`, per dim.
    pub outside: Vec<u64>,
}

impl Histograms {
    pub fn new(summary: &Summary, range: Option<(Vec<f64>, Vec<f64>)>) -> Histograms {
        let dim = summary.dim();
        let (lo, hi): (Vec<f64>, Vec<f64>) = (0..dim)
            .map(|d| {
                if summary.n[d] == 0 {
                    (0.0, 0.0)
                } else {
                    (summary.min[d], summary.max[d])
                }
            })
            .unzip();
        Histograms {
            lo,
            hi,
            bins: vec![vec![0; BINS]; dim],
            range,
            outside: vec![0; dim],
        }
    }

    pub fn add(&mut self, row: &[f32]) {
        for (d, &v) in row.iter().take(self.lo.len()).enumerate() {
            let v = f64::from(v);
            if !v.is_finite() {
                continue;
            }
            let span = self.hi[d] - self.lo[d];
            let bin = if span > 0.0 {
                (((v - self.lo[d]) / span * BINS as f64) as usize).min(BINS - 1)
            } else {
                0
            };
            self.bins[d][bin] += 1;
            if let Some((lo, hi)) = &self.range {
                if v < lo[d] || v > hi[d] {
                    self.outside[d] += 1;
                }
            }
        }
    }
}

/// The stored statistics a section compares the data with.
#[derive(Debug, Clone)]
pub(crate) struct Stored {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    pub q01: Vec<f64>,
    pub q99: Vec<f64>,
}

/// How a dims section reads.
pub(crate) struct DimsView<'a> {
    /// Section anchor and figure name stem.
    pub id: &'a str,
    /// Heading.
    pub title: String,
    /// The feature key, for flags.
    pub key: &'a str,
    /// Names of the dims (may be shorter than the dim).
    pub names: &'a [String],
    /// Stored stats; `None` when the file or entry is missing (said by the caller).
    pub stored: Option<&'a Stored>,
    /// The range drawn in red on each histogram: the stored q01/q99 (frame dataset) or
    /// [−1, 1] (a chunk dataset's normalized values).
    pub marked: Option<(Vec<f64>, Vec<f64>)>,
    /// Caption's words for the red lines.
    pub marked_words: &'a str,
    /// Dims already known degenerate (a chunk dataset's own list).
    pub known_degenerate: &'a [usize],
    /// What a value counts (`frames`, `action steps`).
    pub unit: &'a str,
    /// Where the numbers come from, after the count.
    pub intro: String,
}

/// The table and histogram grid of one vector feature; appends its problems to `flags`.
pub(crate) fn section(
    view: &DimsView<'_>,
    summary: &Summary,
    hists: &Histograms,
    flags: &mut Vec<String>,
) -> Result<Section> {
    let mut s = Section::new(view.id, view.title.clone());
    let dim = summary.dim();
    let total = summary.n.iter().copied().max().unwrap_or(0);
    s.blocks.push(Block::Text(format!(
        "{dim} dims over {total} {}. {}",
        view.unit, view.intro
    )));
    let mut table = Table::new([
        "dim",
        "name",
        "min",
        "q01",
        "mean",
        "std",
        "q99",
        "max",
        "outside marked range",
        "flags",
    ]);
    let mut panels = Vec::new();
    for d in 0..dim {
        let name = view.names.get(d).cloned().unwrap_or_default();
        let mut problems: Vec<String> = Vec::new();
        if summary.nonfinite[d] > 0 {
            problems.push(format!("{} non-finite values", summary.nonfinite[d]));
        }
        if summary.n[d] == 0 {
            problems.push("no finite value".into());
        } else if summary.min[d] == summary.max[d] {
            problems.push(format!("constant ({})", num(summary.min[d])));
        }
        let stored = view.stored.map(|st| {
            (
                st.q01.get(d).copied().unwrap_or(f64::NAN),
                st.mean.get(d).copied().unwrap_or(f64::NAN),
                st.std.get(d).copied().unwrap_or(f64::NAN),
                st.q99.get(d).copied().unwrap_or(f64::NAN),
            )
        });
        if let Some((q01, _, std, q99)) = stored {
            if is_degenerate(q01, q99) {
                problems.push(
                    "q99 − q01 < 1e-6: quantile normalization maps it to 0 (no information)".into(),
                );
            } else if std == 0.0 {
                problems.push("std = 0".into());
            }
        }
        if view.known_degenerate.contains(&d) && !problems.iter().any(|p| p.contains("normaliz")) {
            problems.push("listed degenerate by chunk_info.json: normalizes to 0".into());
        }
        let flagged = !problems.is_empty();
        let stat = |v: Option<f64>| v.map_or(Cell::plain("–"), |v| Cell::plain(num(v)));
        let (min, max) = if summary.n[d] > 0 {
            (num(summary.min[d]), num(summary.max[d]))
        } else {
            ("–".into(), "–".into())
        };
        let outside = if view.marked.is_some() {
            Cell::plain(percent(hists.outside[d] as f64, summary.n[d] as f64))
        } else {
            Cell::plain("–")
        };
        table.rows.push(vec![
            Cell::plain(d.to_string()),
            Cell::plain(name.clone()),
            Cell::plain(min),
            stat(stored.map(|s| s.0)),
            // Without stored stats, the data's own mean and std (said in the intro).
            stat(stored.map_or((summary.n[d] > 0).then(|| summary.mean(d)), |s| Some(s.1))),
            stat(stored.map_or((summary.n[d] > 0).then(|| summary.std(d)), |s| Some(s.2))),
            stat(stored.map(|s| s.3)),
            Cell::plain(max),
            outside,
            if flagged {
                Cell::flagged(problems.join("; "))
            } else {
                Cell::plain("")
            },
        ]);
        if flagged {
            let label = if name.is_empty() {
                format!("{} dim {d}", view.key)
            } else {
                format!("{} dim {d} ({name})", view.key)
            };
            flags.push(format!("{label}: {}", problems.join("; ")));
        }
        if d < MAX_PLOTTED_DIMS {
            let mut markers = Vec::new();
            if let Some((lo, hi)) = &view.marked {
                markers.push(Marker {
                    x: lo[d],
                    strong: true,
                });
                markers.push(Marker {
                    x: hi[d],
                    strong: true,
                });
            }
            if let Some((_, mean, _, _)) = stored {
                markers.push(Marker {
                    x: mean,
                    strong: false,
                });
            }
            panels.push(Hist {
                label: if name.is_empty() {
                    format!("{d}")
                } else {
                    format!("{d} {name}")
                },
                lo: if summary.n[d] > 0 {
                    summary.min[d]
                } else {
                    0.0
                },
                hi: if summary.n[d] > 0 {
                    summary.max[d]
                } else {
                    0.0
                },
                bins: hists.bins[d].clone(),
                markers,
                flagged,
            });
        }
    }
    s.blocks.push(Block::Table(table));
    if dim > MAX_PLOTTED_DIMS {
        s.blocks.push(Block::Warning(format!(
            "Only the first {MAX_PLOTTED_DIMS} of {dim} dims are drawn; the table lists all."
        )));
    }
    if !panels.is_empty() && total > 0 {
        let caption = format!(
            "Per-dim histograms of {} ({BINS} bins over each dim's min..max). Red lines: {}; \
             grey line: the stored mean; red panels: flagged dims.",
            view.key, view.marked_words
        );
        s.blocks.push(Block::Figure(plot::histogram_grid(
            &format!("{}_hist", view.id),
            &caption,
            &panels,
        )?));
    } else {
        s.blocks.push(Block::Text(format!(
            "No {} to draw a histogram of.",
            view.unit
        )));
    }
    Ok(s)
}
