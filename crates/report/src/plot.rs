//! The plots, drawn with plotters' bitmap backend into an RGB buffer that quovla-image
//! encodes as PNG. Text uses the DejaVu Sans subset embedded in the binary
//! (`fonts/LICENSE`), registered with plotters' ab_glyph backend, so no system font is
//! looked up and the same PNGs come out on every machine.

use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::FontStyle;

use crate::error::{ReportError, Result};
use crate::model::{num, Figure};

/// The family every text of a plot names; plotters' own defaults ask for `sans-serif` too.
// Sizes are even: plotters' ab_glyph backend places a glyph at `size / 2 + top` truncated
// to a pixel, which at odd sizes sets some glyphs (the decimal point) a pixel too high.
const FAMILY: &str = "sans-serif";
static FONT: &[u8] = include_bytes!("../fonts/DejaVuSans-subset.ttf");

/// Registers the embedded font once; false if ab_glyph refused it (then no plot is drawn).
fn font_ready() -> bool {
    static READY: OnceLock<bool> = OnceLock::new();
    *READY.get_or_init(|| plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_ok())
}

/// Colours of the series, in order (a colour-blind-safe set: Okabe and Ito).
pub(crate) const COLORS: [RGBColor; 7] = [
    RGBColor(0, 114, 178),
    RGBColor(213, 94, 0),
    RGBColor(0, 158, 115),
    RGBColor(204, 121, 167),
    RGBColor(230, 159, 0),
    RGBColor(86, 180, 233),
    RGBColor(0, 0, 0),
];
const MARK: RGBColor = RGBColor(200, 30, 30);
const FLAG_BG: RGBColor = RGBColor(255, 226, 226);
const BAR: RGBColor = RGBColor(0, 114, 178);

/// Draws a `width × height` picture with `draw` and encodes it as the figure `name`.
pub(crate) fn figure(
    name: &str,
    caption: impl Into<String>,
    (width, height): (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> std::result::Result<(), String>,
) -> Result<Figure> {
    let plot_error = |message: String| ReportError::Plot {
        name: name.into(),
        message,
    };
    if !font_ready() {
        return Err(plot_error("the embedded font did not load".into()));
    }
    let mut buf = vec![255u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        draw(&root).map_err(plot_error)?;
        root.present().map_err(|e| plot_error(e.to_string()))?;
    }
    encode(name, caption, width, height, buf)
}

/// Encodes packed RGB as the PNG of figure `name`.
pub(crate) fn encode(
    name: &str,
    caption: impl Into<String>,
    width: u32,
    height: u32,
    rgb: Vec<u8>,
) -> Result<Figure> {
    let image_error = |source| ReportError::Image {
        what: format!("encoding {name}.png"),
        source,
    };
    let img =
        quovla_image::RgbImage::from_raw(width, height, rgb).ok_or_else(|| ReportError::Plot {
            name: name.into(),
            message: "the picture buffer has the wrong size".into(),
        })?;
    let png = quovla_image::encode(
        &img,
        quovla_image::OutputFormat::Png(quovla_image::PngCompression::Default),
    )
    .map_err(image_error)?;
    Ok(Figure {
        name: name.into(),
        caption: caption.into(),
        png,
        width,
        height,
    })
}

fn err(e: impl std::fmt::Display) -> String {
    e.to_string()
}

/// A vertical line across a histogram.
#[derive(Debug, Clone)]
pub(crate) struct Marker {
    /// Where.
    pub x: f64,
    /// Drawn in the marker colour (the normalization range) or grey (other).
    pub strong: bool,
}

/// One small histogram of a grid.
#[derive(Debug, Clone)]
pub(crate) struct Hist {
    /// Title of the panel.
    pub label: String,
    /// Range the bins cover.
    pub lo: f64,
    /// Upper end.
    pub hi: f64,
    /// Counts per equal-width bin.
    pub bins: Vec<u64>,
    /// Lines drawn over it.
    pub markers: Vec<Marker>,
    /// Panel tinted red: the dim is a problem.
    pub flagged: bool,
}

/// Panels of a histogram grid per row.
const GRID_COLS: usize = 4;
const PANEL: (u32, u32) = (260, 170);

/// A grid of small histograms, one per dim.
pub(crate) fn histogram_grid(name: &str, caption: &str, hists: &[Hist]) -> Result<Figure> {
    let cols = GRID_COLS.min(hists.len().max(1));
    let rows = hists.len().div_ceil(cols).max(1);
    let size = (PANEL.0 * cols as u32, PANEL.1 * rows as u32);
    figure(name, caption, size, |root| {
        root.fill(&WHITE).map_err(err)?;
        let panels = root.split_evenly((rows, cols));
        for (h, area) in hists.iter().zip(panels.iter()) {
            draw_hist(h, area)?;
        }
        Ok(())
    })
}

fn draw_hist(
    h: &Hist,
    area: &DrawingArea<BitMapBackend<'_>, Shift>,
) -> std::result::Result<(), String> {
    if h.flagged {
        area.fill(&FLAG_BG).map_err(err)?;
    }
    // A constant dim has lo == hi: widen so the axis exists and the bar sits in the middle.
    let (mut lo, mut hi) = (h.lo, h.hi);
    for m in &h.markers {
        if m.x.is_finite() {
            lo = lo.min(m.x);
            hi = hi.max(m.x);
        }
    }
    // Also NaN bounds: the comparison is false.
    if hi.partial_cmp(&lo) != Some(std::cmp::Ordering::Greater) {
        let pad = if lo == 0.0 { 1.0 } else { lo.abs() * 0.1 };
        lo -= pad;
        hi += pad;
    }
    let span = hi - lo;
    let (lo, hi) = (lo - span * 0.03, hi + span * 0.03);
    let top = h.bins.iter().copied().max().unwrap_or(0).max(1) as f64 * 1.08;
    let mut chart = ChartBuilder::on(area)
        .caption(&h.label, (FAMILY, 14))
        .margin(6)
        .x_label_area_size(20)
        .y_label_area_size(34)
        .build_cartesian_2d(lo..hi, 0f64..top)
        .map_err(err)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_labels(4)
        .y_labels(3)
        .label_style((FAMILY, 12))
        .x_label_formatter(&|v| num(*v))
        .y_label_formatter(&|v| format!("{}", *v as u64))
        .draw()
        .map_err(err)?;
    let n = h.bins.len().max(1);
    let width = (h.hi - h.lo) / n as f64;
    if width > 0.0 {
        chart
            .draw_series(
                h.bins
                    .iter()
                    .enumerate()
                    .filter(|(_, &c)| c > 0)
                    .map(|(i, &c)| {
                        let x0 = h.lo + width * i as f64;
                        Rectangle::new([(x0, 0.0), (x0 + width, c as f64)], BAR.mix(0.75).filled())
                    }),
            )
            .map_err(err)?;
    } else {
        // Every value equal: one bar of a hundredth of the axis.
        let total: u64 = h.bins.iter().sum();
        let w = (hi - lo) / 100.0;
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(h.lo - w, 0.0), (h.lo + w, total as f64)],
                BAR.mix(0.75).filled(),
            )))
            .map_err(err)?;
    }
    for m in &h.markers {
        if !m.x.is_finite() {
            continue;
        }
        let style = if m.strong {
            MARK.stroke_width(2)
        } else {
            RGBColor(120, 120, 120).stroke_width(1)
        };
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(m.x, 0.0), (m.x, top)],
                style,
            )))
            .map_err(err)?;
    }
    Ok(())
}

/// Bars with a label each (episode lengths, drops by reason, rows per split).
pub(crate) fn bars(
    name: &str,
    caption: &str,
    y_desc: &str,
    labels: &[String],
    values: &[f64],
) -> Result<Figure> {
    let n = values.len().max(1);
    let width = (140 + 14 * n as u32).clamp(480, 1100);
    figure(name, caption, (width, 300), |root| {
        root.fill(&WHITE).map_err(err)?;
        let top = values.iter().copied().fold(0.0, f64::max).max(1e-12) * 1.1;
        let mut chart = ChartBuilder::on(root)
            .margin(12)
            .x_label_area_size(34)
            .y_label_area_size(54)
            .build_cartesian_2d(-0.5f64..n as f64 - 0.5, 0f64..top)
            .map_err(err)?;
        // Bar i is centred on x = i: a label wherever plotters puts an integer key point.
        let labels = labels.to_vec();
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(n.min(30))
            .y_labels(5)
            .label_style((FAMILY, 12))
            .y_desc(y_desc)
            .axis_desc_style((FAMILY, 14))
            .x_label_formatter(&move |v| {
                let i = v.round();
                if (v - i).abs() < 1e-6 && i >= 0.0 {
                    labels.get(i as usize).cloned().unwrap_or_default()
                } else {
                    String::new()
                }
            })
            .y_label_formatter(&|v| num(*v))
            .draw()
            .map_err(err)?;
        chart
            .draw_series(values.iter().enumerate().map(|(i, &v)| {
                Rectangle::new(
                    [(i as f64 - 0.38, 0.0), (i as f64 + 0.38, v)],
                    BAR.mix(0.8).filled(),
                )
            }))
            .map_err(err)?;
        Ok(())
    })
}

/// A named series of a line plot.
#[derive(Debug, Clone)]
pub(crate) struct Series {
    /// Legend entry.
    pub name: String,
    /// `(x, y)` in x order.
    pub points: Vec<(f64, f64)>,
    /// Draw markers at the points (sparse series such as validation passes).
    pub dots: bool,
}

/// Lines against a shared x axis, with a legend.
pub(crate) fn lines(
    name: &str,
    caption: &str,
    (x_desc, y_desc): (&str, &str),
    series: &[Series],
) -> Result<Figure> {
    figure(name, caption, (760, 340), |root| {
        root.fill(&WHITE).map_err(err)?;
        let finite = series
            .iter()
            .flat_map(|s| s.points.iter())
            .filter(|(x, y)| x.is_finite() && y.is_finite());
        let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for &(x, y) in finite {
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
        if x0 > x1 {
            (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
        }
        if x1.partial_cmp(&x0) != Some(std::cmp::Ordering::Greater) {
            x1 = x0 + 1.0;
        }
        // Losses and fractions start at 0: so does the axis, unless the values sit far above.
        if y0 >= 0.0 && y0 < (y1 - y0) * 2.0 {
            y0 = 0.0;
        }
        if y1.partial_cmp(&y0) != Some(std::cmp::Ordering::Greater) {
            y1 = y0 + y0.abs().max(1.0) * 0.1;
        }
        let pad = (y1 - y0) * 0.05;
        let mut chart = ChartBuilder::on(root)
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(62)
            .build_cartesian_2d(x0..x1, (y0 - if y0 == 0.0 { 0.0 } else { pad })..(y1 + pad))
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_labels(8)
            .y_labels(6)
            .label_style((FAMILY, 12))
            .x_desc(x_desc)
            .y_desc(y_desc)
            .axis_desc_style((FAMILY, 14))
            .light_line_style(RGBColor(235, 235, 235))
            .x_label_formatter(&|v| num(*v))
            .y_label_formatter(&|v| num(*v))
            .draw()
            .map_err(err)?;
        for (i, s) in series.iter().enumerate() {
            let color = COLORS[i % COLORS.len()];
            let pts: Vec<(f64, f64)> = s
                .points
                .iter()
                .copied()
                .filter(|(x, y)| x.is_finite() && y.is_finite())
                .collect();
            chart
                .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
                .map_err(err)?
                .label(s.name.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
                });
            if s.dots {
                chart
                    .draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled())))
                    .map_err(err)?;
            }
        }
        chart
            .configure_series_labels()
            .label_font((FAMILY, 14))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(180, 180, 180))
            .position(legend_corner(series, (x0, x1), (y0, y1)))
            .draw()
            .map_err(err)?;
        Ok(())
    })
}

/// Where the legend hides least: the upper right corner, unless the lines end high there.
fn legend_corner(
    series: &[Series],
    (x0, x1): (f64, f64),
    (y0, y1): (f64, f64),
) -> SeriesLabelPosition {
    let right = x0 + (x1 - x0) * 0.65;
    let (mut sum, mut n) = (0.0, 0usize);
    for &(x, y) in series.iter().flat_map(|s| s.points.iter()) {
        if x >= right && y.is_finite() && y1 > y0 {
            sum += (y - y0) / (y1 - y0);
            n += 1;
        }
    }
    if n > 0 && sum / n as f64 > 0.5 {
        SeriesLabelPosition::LowerRight
    } else {
        SeriesLabelPosition::UpperRight
    }
}

/// Labels drawn over a picture already in `rgb` (the sample-frame grid): `(x, y, text)`.
pub(crate) fn label_picture(
    rgb: &mut [u8],
    (width, height): (u32, u32),
    labels: &[(i32, i32, String)],
) -> std::result::Result<(), String> {
    if !font_ready() {
        return Err("the embedded font did not load".into());
    }
    let root = BitMapBackend::with_buffer(rgb, (width, height)).into_drawing_area();
    for (x, y, text) in labels {
        root.draw(&Text::new(text.clone(), (*x, *y), (FAMILY, 14).into_font()))
            .map_err(err)?;
    }
    root.present().map_err(err)
}
