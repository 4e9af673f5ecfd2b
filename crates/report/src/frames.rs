//! The grid of sample frames: per camera, one picture with a row per sampled episode (the
//! first, middle and last) and a column per position in it (first, middle, last frame),
//! each frame a thumbnail scaled down with its aspect kept.

use std::collections::BTreeMap;

use quovla_image::RgbImage;

use crate::error::{ReportError, Result};
use crate::model::{Block, Missing, Section};
use crate::plot;

/// The box a thumbnail is scaled into (never up).
const THUMB: (u32, u32) = (192, 144);
/// Room above each thumbnail for its label.
const LABEL_H: u32 = 20;
const GAP: u32 = 6;
/// The narrowest cell: its label ("ep 12 · frame 345") must fit.
const LABEL_W: u32 = 130;

/// A stored frame.
#[derive(Debug, Clone)]
pub(crate) enum Frame {
    /// PNG/JPEG bytes (an image feature), or a video frame unit (a chunk dataset's camera).
    Encoded(Vec<u8>),
    /// Packed RGB8 (a decoded video frame).
    Rgb {
        rgb: Vec<u8>,
        width: u32,
        height: u32,
    },
}

/// One episode's frames per camera.
#[derive(Debug, Clone, Default)]
pub(crate) struct EpisodeFrames {
    /// `frame_index` per frame (labels).
    pub frame_index: Vec<i64>,
    /// Camera key → frames.
    pub cameras: BTreeMap<String, Vec<Frame>>,
}

/// What to sample.
#[derive(Debug, Clone)]
pub(crate) struct Pick {
    /// Camera keys.
    pub cameras: Vec<String>,
    /// Episodes, in grid order.
    pub episodes: Vec<u64>,
}

/// First, middle and last of `ids` (fewer when there are fewer).
pub(crate) fn spread(ids: Vec<u64>) -> Vec<u64> {
    let mut out: Vec<u64> = Vec::new();
    if let (Some(&first), Some(&last)) = (ids.first(), ids.last()) {
        for id in [first, ids[ids.len() / 2], last] {
            if !out.contains(&id) {
                out.push(id);
            }
        }
    }
    out
}

/// Positions sampled in an episode of `len` frames.
fn positions(len: usize) -> Vec<usize> {
    let mut out: Vec<usize> = Vec::new();
    if len > 0 {
        for p in [0, len / 2, len - 1] {
            if !out.contains(&p) {
                out.push(p);
            }
        }
    }
    out
}

fn to_rgb(frame: &Frame) -> std::result::Result<RgbImage, String> {
    match frame {
        // PNG, JPEG, or a chunk dataset's video frame unit.
        Frame::Encoded(bytes) => {
            let (rgb, w, h) = quovla_dataset::stats::decode_rgb(bytes)?;
            RgbImage::from_raw(w as u32, h as u32, rgb)
                .ok_or_else(|| format!("a {w}×{h} frame of the wrong size"))
        }
        Frame::Rgb { rgb, width, height } => RgbImage::from_raw(*width, *height, rgb.clone())
            .ok_or_else(|| format!("a {width}×{height} frame with {} bytes", rgb.len())),
    }
}

fn thumbnail(img: &RgbImage) -> std::result::Result<RgbImage, String> {
    let (w, h) = img.dimensions();
    if w <= THUMB.0 && h <= THUMB.1 {
        return Ok(img.clone());
    }
    let (tw, th) = quovla_image::resized_size(w, h, THUMB.0, THUMB.1);
    quovla_image::resize_with_pad(img, tw, th).map_err(|e| e.to_string())
}

/// The section: one figure per camera. `read` gives an episode's frames; an episode that
/// fails to read leaves a grey row and a warning, not a failed report.
pub(crate) fn section(
    pick: &Pick,
    id: &str,
    title: &str,
    flags: &mut Vec<String>,
    mut read: impl FnMut(u64) -> Result<EpisodeFrames>,
) -> Result<Section> {
    let mut s = Section::new(id, title);
    if pick.cameras.is_empty() {
        s.blocks
            .push(Block::Text("The dataset has no camera.".into()));
        return Ok(s);
    }
    if pick.episodes.is_empty() {
        s.blocks.push(Block::Missing(Missing {
            what: "sample frames".into(),
            reason: "the dataset has no episode".into(),
        }));
        return Ok(s);
    }
    let mut warnings = Vec::new();
    let mut read_eps: Vec<(u64, Option<EpisodeFrames>)> = Vec::new();
    for &e in &pick.episodes {
        match read(e) {
            Ok(f) => read_eps.push((e, Some(f))),
            Err(err) => {
                warnings.push(format!("episode {e}: {}", render_error(&err)));
                read_eps.push((e, None));
            }
        }
    }
    s.blocks.push(Block::Text(format!(
        "Episodes {} (first, middle and last); in each, its first, middle and last frame, \
         scaled to fit {}×{}.",
        pick.episodes
            .iter()
            .map(u64::to_string)
            .collect::<Vec<_>>()
            .join(", "),
        THUMB.0,
        THUMB.1
    )));
    for cam in &pick.cameras {
        let (fig, cam_warnings) = camera_grid(cam, id, &read_eps)?;
        warnings.extend(cam_warnings);
        s.blocks.push(Block::Figure(fig));
    }
    for w in &warnings {
        flags.push(format!("sample frames: {w}"));
        s.blocks.push(Block::Warning(w.clone()));
    }
    Ok(s)
}

fn render_error(e: &ReportError) -> String {
    let mut out = e.to_string();
    let mut cause = std::error::Error::source(e);
    while let Some(c) = cause {
        out.push_str(": ");
        out.push_str(&c.to_string());
        cause = c.source();
    }
    out
}

type Cellimg = (String, Option<RgbImage>);

fn camera_grid(
    cam: &str,
    id: &str,
    eps: &[(u64, Option<EpisodeFrames>)],
) -> Result<(crate::model::Figure, Vec<String>)> {
    let mut warnings = Vec::new();
    let mut rows: Vec<Vec<Cellimg>> = Vec::new();
    for (e, frames) in eps {
        let mut row = Vec::new();
        match frames
            .as_ref()
            .and_then(|f| f.cameras.get(cam).map(|c| (f, c)))
        {
            None => row.push((format!("ep {e}: not read"), None)),
            Some((f, list)) => {
                for p in positions(list.len()) {
                    let fi = f.frame_index.get(p).copied().unwrap_or(p as i64);
                    let label = format!("ep {e} · frame {fi}");
                    match to_rgb(&list[p]).and_then(|img| thumbnail(&img)) {
                        Ok(t) => row.push((label, Some(t))),
                        Err(err) => {
                            warnings.push(format!("{cam} episode {e} frame {fi}: {err}"));
                            row.push((label, None));
                        }
                    }
                }
                if list.is_empty() {
                    row.push((format!("ep {e}: no frame"), None));
                }
            }
        }
        rows.push(row);
    }
    let cols = rows.iter().map(Vec::len).max().unwrap_or(1).max(1) as u32;
    // Cells as large as the largest thumbnail (small cameras stay small), wide enough for the
    // label; a camera none of whose frames decoded gets the full box.
    let thumbs = || rows.iter().flatten().filter_map(|(_, img)| img.as_ref());
    let box_w = thumbs().map(|i| i.width()).max().unwrap_or(THUMB.0);
    let box_h = thumbs().map(|i| i.height()).max().unwrap_or(THUMB.1);
    let cell_w = box_w.max(LABEL_W) + GAP;
    let cell_h = box_h + LABEL_H + GAP;
    let (width, height) = (cols * cell_w + GAP, rows.len() as u32 * cell_h + GAP);
    let mut rgb = vec![255u8; (width * height * 3) as usize];
    let mut labels = Vec::new();
    for (r, row) in rows.iter().enumerate() {
        for (c, (label, img)) in row.iter().enumerate() {
            let x0 = GAP + c as u32 * cell_w;
            let y0 = GAP + r as u32 * cell_h;
            labels.push((x0 as i32, y0 as i32 + 3, label.clone()));
            let top = y0 + LABEL_H;
            match img {
                Some(img) => blit(&mut rgb, width, img, x0, top),
                None => fill(&mut rgb, width, (x0, top), (box_w, box_h), [200, 200, 200]),
            }
        }
    }
    plot::label_picture(&mut rgb, (width, height), &labels).map_err(|message| {
        ReportError::Plot {
            name: format!("frames of {cam}"),
            message,
        }
    })?;
    let name = format!("{id}_{}", crate::frame::section_id(cam));
    let fig = plot::encode(
        &name,
        format!("Sample frames of {cam}: a row per episode."),
        width,
        height,
        rgb,
    )?;
    Ok((fig, warnings))
}

fn blit(dst: &mut [u8], dst_w: u32, img: &RgbImage, x0: u32, y0: u32) {
    let (w, h) = img.dimensions();
    let src = img.as_raw();
    for y in 0..h {
        let from = (y * w * 3) as usize;
        let to = (((y0 + y) * dst_w + x0) * 3) as usize;
        let n = (w * 3) as usize;
        if let (Some(d), Some(s)) = (dst.get_mut(to..to + n), src.get(from..from + n)) {
            d.copy_from_slice(s);
        }
    }
}

fn fill(dst: &mut [u8], dst_w: u32, (x0, y0): (u32, u32), (w, h): (u32, u32), c: [u8; 3]) {
    for y in y0..y0 + h {
        for x in x0..x0 + w {
            let at = ((y * dst_w + x) * 3) as usize;
            if let Some(p) = dst.get_mut(at..at + 3) {
                p.copy_from_slice(&c);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spread_takes_first_middle_last_once() {
        assert_eq!(spread(vec![]), Vec::<u64>::new());
        assert_eq!(spread(vec![7]), vec![7]);
        assert_eq!(spread(vec![1, 2]), vec![1, 2]);
        assert_eq!(spread((0..20).collect()), vec![0, 10, 19]);
        assert_eq!(positions(1), vec![0]);
        assert_eq!(positions(40), vec![0, 20, 39]);
    }
}
