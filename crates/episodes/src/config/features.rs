//! The output features (`observation.state`, `action`, `observation.images.<name>`), known from
//! the config before any log is read, and their LeRobot `info.json` form.

use serde::Serialize;

use super::load::ConvertConfig;
use super::spec::{ImageFormat, VideoOptions};

/// One output feature, as the dataset writer needs it before any log is read.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FeatureSpec {
    /// `observation.state`, `action`, `observation.images.<name>`.
    pub key: String,
    /// `float32` or `image`.
    pub dtype: String,
    /// `[dim]` for vectors; `[height, width, 3]` for images (empty when the size is only
    /// known from the log, i.e. a camera without `resize`).
    pub shape: Vec<usize>,
    /// Dimension names for vectors; `["height", "width", "channels"]` for images.
    pub names: Vec<String>,
    /// Images: `png` or `jpeg`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub image_format: Option<ImageFormat>,
    /// Video cameras (`dtype = "video"`): the compression.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub video: Option<VideoOptions>,
}

/// Every output feature plus the fps, in a stable order: state, action, cameras.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Features {
    /// Frames per second.
    pub fps: u32,
    /// The features.
    pub features: Vec<FeatureSpec>,
}

impl Features {
    /// The `features` object of LeRobot's `meta/info.json` for these features (the writer adds
    /// `timestamp`, `frame_index` and the other bookkeeping columns). Cameras without a fixed
    /// size have no `shape` here.
    pub fn to_lerobot_json(&self) -> serde_json::Value {
        let mut map = serde_json::Map::new();
        for f in &self.features {
            let mut o = serde_json::Map::new();
            o.insert("dtype".into(), f.dtype.clone().into());
            if !f.shape.is_empty() {
                o.insert("shape".into(), f.shape.clone().into());
            }
            o.insert("names".into(), f.names.clone().into());
            map.insert(f.key.clone(), o.into());
        }
        map.into()
    }
}

impl ConvertConfig {
    /// The output features, known before any log is read.
    pub fn features(&self) -> Features {
        let vector = |key: &str, names: &[String]| FeatureSpec {
            key: key.into(),
            dtype: "float32".into(),
            shape: vec![names.len()],
            names: names.to_vec(),
            image_format: None,
            video: None,
        };
        let mut features = vec![
            vector("observation.state", &self.plan.state_names),
            vector("action", &self.plan.action_names),
        ];
        for c in &self.plan.cameras {
            features.push(FeatureSpec {
                key: c.key.clone(),
                dtype: if c.video.is_some() { "video" } else { "image" }.into(),
                shape: c
                    .resize
                    .map(|(w, h)| vec![h as usize, w as usize, 3])
                    .unwrap_or_default(),
                names: vec!["height".into(), "width".into(), "channels".into()],
                image_format: c.output.format(),
                video: c.video,
            });
        }
        Features {
            fps: self.plan.fps,
            features,
        }
    }
}
