//! From the convert config's features to the dataset writer's spec, and from an extracted
//! episode to the writer's episode (with the provenance LeRobot ignores and quovla reads).

use quovla_dataset::{CameraFeature, DatasetSpec, ImageFormat, VectorFeature};
use quovla_episodes::ConvertConfig;

use crate::ConvertError;

/// The writer spec of the dataset `config` produces: state, action, other float vectors and
/// cameras, in the config's feature order. A camera needs a fixed size (`resize`).
pub fn spec_from_config(config: &ConvertConfig) -> Result<DatasetSpec, ConvertError> {
    let features = config.features();
    let mut spec = DatasetSpec {
        fps: features.fps,
        robot_type: None,
        state: None,
        action: None,
        extra: Vec::new(),
        cameras: Vec::new(),
    };
    for f in &features.features {
        match f.dtype.as_str() {
            "float32" if f.key == quovla_dataset::STATE_KEY => {
                spec.state = Some(VectorFeature::state(f.names.clone()))
            }
            "float32" if f.key == quovla_dataset::ACTION_KEY => {
                spec.action = Some(VectorFeature::action(f.names.clone()))
            }
            "float32" => spec
                .extra
                .push(VectorFeature::new(f.key.clone(), f.names.clone())),
            "video" => {
                let Some(v) = f.video else {
                    return Err(ConvertError::Features(format!(
                        "video camera {}: no video settings",
                        f.key
                    )));
                };
                // Without `resize` the size is the first frame's (0 × 0 until then).
                let (height, width) = match f.shape[..] {
                    [height, width, _] => (height, width),
                    _ => (0, 0),
                };
                let codec = match v.codec {
                    quovla_episodes::VideoCodecSpec::Av1 => quovla_video::VideoCodec::Av1,
                    quovla_episodes::VideoCodecSpec::H264 => quovla_video::VideoCodec::H264,
                };
                let name = f
                    .key
                    .strip_prefix(quovla_dataset::IMAGE_KEY_PREFIX)
                    .unwrap_or(&f.key);
                spec.cameras.push(CameraFeature::video(
                    name,
                    height as u32,
                    width as u32,
                    quovla_video::EncodeSettings {
                        codec,
                        crf: v.crf,
                        gop: v.gop,
                        ..Default::default()
                    },
                ));
            }
            "image" => {
                // Without `resize` the size is the first frame's (0 × 0 until then).
                let (height, width, channels) = match f.shape[..] {
                    [height, width, channels] => (height, width, channels),
                    _ => (0, 0, 3),
                };
                spec.cameras.push(CameraFeature {
                    key: f.key.clone(),
                    height: height as u32,
                    width: width as u32,
                    channels: channels as u32,
                    image_format: f.image_format.unwrap_or(ImageFormat::Png),
                    video: None,
                });
            }
            other => {
                return Err(ConvertError::Features(format!(
                    "feature {}: dtype {other} cannot be written",
                    f.key
                )))
            }
        }
    }
    Ok(spec)
}

/// The writer's episode for an extracted one; its metadata records the source log, the
/// episode's place in it and its time span (`source`, `index_in_source`, `start_ns`,
/// `end_ns`, `first_frame_ns`).
pub fn dataset_episode(episode: quovla_episodes::Episode) -> quovla_dataset::Episode {
    let mut metadata = std::collections::BTreeMap::new();
    metadata.insert(
        "source".to_string(),
        serde_json::Value::from(episode.source.display().to_string()),
    );
    metadata.insert(
        "index_in_source".to_string(),
        serde_json::Value::from(episode.index_in_source as u64),
    );
    metadata.insert(
        "start_ns".to_string(),
        serde_json::Value::from(episode.start_ns),
    );
    metadata.insert(
        "end_ns".to_string(),
        serde_json::Value::from(episode.end_ns),
    );
    metadata.insert(
        "first_frame_ns".to_string(),
        serde_json::Value::from(episode.frame_times_ns.first().copied().unwrap_or(0)),
    );
    quovla_dataset::Episode {
        task: episode.task,
        timestamps: episode.timestamps,
        state: episode.state,
        action: episode.action,
        extra: Vec::new(),
        images: episode
            .images
            .into_iter()
            .map(|frames| frames.into_iter().map(bytes::Bytes::from).collect())
            .collect(),
        videos: Vec::new(),
        metadata,
    }
}
