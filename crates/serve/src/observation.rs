//! Which observation key feeds which input of the policy, and turning an observation map
//! into a [`quovla_train::policy::Observation`].
//!
//! By default the keys follow openpi's LIBERO example: the first camera whose short name has
//! no `wrist` in it is `observation/image`, the first wrist camera `observation/wrist_image`,
//! any other camera `observation/<short name>`; the state is `observation/state` and the
//! prompt `prompt`. An obs-map TOML file overrides any of them (see [`ObsMapFile`]). A key is
//! looked up as written first, then as a `/`-separated path through nested maps, so ALOHA's
//! `{"images": {"cam_high": …}}` is `images/cam_high`.

use std::collections::BTreeMap;

use quovla_image::RgbImage;
use quovla_train::policy::{CameraImage, Observation};
use serde::Deserialize;

use crate::msgpack::Value;
use crate::numpy::{generic_data, generic_scalar, Dtype, NdArray};

/// Longest image side accepted, in pixels.
pub const MAX_IMAGE_SIDE: usize = 8192;

/// The obs-map file: every field optional, each one overriding a default.
///
/// ```toml
/// prompt = "prompt"                  # the key of the task prompt
/// default_prompt = "pick up the cup" # used when the observation has no prompt
/// state = ["observation/joint_position", "observation/gripper_position"]  # concatenated
/// seed = "seed"                      # an integer key that picks the noise (optional)
/// optional_cameras = ["wrist"]       # cameras that may be left out (masked, as in training)
/// [cameras]                          # by short name or column name
/// main = "observation/exterior_image_1_left"
/// wrist = "observation/wrist_image_left"
/// ```
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObsMapFile {
    /// Camera (short name or column) → key.
    #[serde(default)]
    pub cameras: BTreeMap<String, String>,
    /// The state's key, or several whose values are concatenated in order.
    pub state: Option<OneOrMany>,
    /// The prompt's key.
    pub prompt: Option<String>,
    /// The prompt used when the observation carries none.
    pub default_prompt: Option<String>,
    /// The noise seed's key.
    pub seed: Option<String>,
    /// Cameras whose key may be absent.
    #[serde(default)]
    pub optional_cameras: Vec<String>,
}

/// One key or a list of keys.
#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub enum OneOrMany {
    /// One key.
    One(String),
    /// Several, in order.
    Many(Vec<String>),
}

/// The resolved mapping for one policy.
#[derive(Debug, Clone, PartialEq)]
pub struct ObsMap {
    /// Per policy camera (in the policy's order): its column name, its key, whether it may
    /// be absent.
    pub cameras: Vec<CameraKey>,
    /// The state's keys, concatenated.
    pub state: Vec<String>,
    /// The prompt's key.
    pub prompt: String,
    /// The prompt when the observation has none.
    pub default_prompt: Option<String>,
    /// The seed's key.
    pub seed: String,
}

/// Where one camera's image is.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraKey {
    /// The dataset column (`observation.images.main`).
    pub camera: String,
    /// The observation key.
    pub key: String,
    /// Whether the key may be missing (then the camera is masked out).
    pub optional: bool,
}

/// An obs-map that does not fit the policy.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ObsMapError {
    /// Not valid TOML or not the obs-map's fields.
    #[error("obs-map: {0}")]
    Toml(String),
    /// A camera the policy does not have.
    #[error("obs-map: {0:?} is not a camera of the policy (it has: {1})")]
    UnknownCamera(String, String),
    /// An empty key or key list.
    #[error("obs-map: {0} is empty")]
    Empty(&'static str),
}

impl ObsMap {
    /// openpi's default keys for these cameras (see the module doc).
    pub fn defaults(cameras: &[String]) -> ObsMap {
        let (mut main_taken, mut wrist_taken) = (false, false);
        let cameras = cameras
            .iter()
            .map(|camera| {
                let short = quovla_train::config::short_camera_name(camera);
                let key = if short.contains("wrist") && !wrist_taken {
                    wrist_taken = true;
                    "observation/wrist_image".to_string()
                } else if !short.contains("wrist") && !main_taken {
                    main_taken = true;
                    "observation/image".to_string()
                } else {
                    format!("observation/{short}")
                };
                CameraKey {
                    camera: camera.clone(),
                    key,
                    optional: false,
                }
            })
            .collect();
        ObsMap {
            cameras,
            state: vec!["observation/state".into()],
            prompt: "prompt".into(),
            default_prompt: None,
            seed: "seed".into(),
        }
    }

    /// The defaults with an obs-map file's overrides.
    pub fn from_toml(text: &str, cameras: &[String]) -> Result<ObsMap, ObsMapError> {
        let file: ObsMapFile =
            toml::from_str(text).map_err(|e| ObsMapError::Toml(e.to_string()))?;
        ObsMap::from_file(&file, cameras)
    }

    /// The defaults with `file`'s overrides.
    pub fn from_file(file: &ObsMapFile, cameras: &[String]) -> Result<ObsMap, ObsMapError> {
        let mut map = ObsMap::defaults(cameras);
        let find = |name: &str| {
            map.cameras
                .iter()
                .position(|c| {
                    c.camera == name || quovla_train::config::short_camera_name(&c.camera) == name
                })
                .ok_or_else(|| ObsMapError::UnknownCamera(name.to_string(), cameras.join(", ")))
        };
        let mut keys = Vec::new();
        for (name, key) in &file.cameras {
            keys.push((find(name)?, key.clone(), false));
        }
        for name in &file.optional_cameras {
            keys.push((find(name)?, String::new(), true));
        }
        for (at, key, optional) in keys {
            if optional {
                map.cameras[at].optional = true;
            } else if key.is_empty() {
                return Err(ObsMapError::Empty("a camera key"));
            } else {
                map.cameras[at].key = key;
            }
        }
        if let Some(state) = &file.state {
            map.state = match state {
                OneOrMany::One(k) => vec![k.clone()],
                OneOrMany::Many(ks) => ks.clone(),
            };
            if map.state.is_empty() || map.state.iter().any(String::is_empty) {
                return Err(ObsMapError::Empty("state"));
            }
        }
        if let Some(prompt) = &file.prompt {
            map.prompt = prompt.clone();
        }
        if let Some(seed) = &file.seed {
            map.seed = seed.clone();
        }
        map.default_prompt = file.default_prompt.clone();
        Ok(map)
    }
}

/// An observation that does not fit the policy: which key, and what was expected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("observation key {key:?}: {message}")]
pub struct ObsError {
    /// The observation key.
    pub key: String,
    /// What is wrong with it.
    pub message: String,
}

fn obs_error(key: &str, message: impl Into<String>) -> ObsError {
    ObsError {
        key: key.to_string(),
        message: message.into(),
    }
}

/// An observation read for the policy, with the seed it asked for.
#[derive(Debug, Clone)]
pub struct Request {
    /// What the policy samples from.
    pub observation: Observation,
    /// The noise seed, when the observation names one.
    pub seed: Option<u64>,
}

/// Finds `key` in `root`: as written, else as a `/`-separated path through nested maps.
pub fn lookup<'a>(root: &'a Value, key: &str) -> Option<&'a Value> {
    if let Some(v) = root.get(key) {
        return Some(v);
    }
    if !key.contains('/') {
        return None;
    }
    key.split('/').try_fold(root, |node, part| node.get(part))
}

/// Reads one observation map for a policy with `state_dim` state values.
pub fn read_observation(root: &Value, map: &ObsMap, state_dim: usize) -> Result<Request, ObsError> {
    if !matches!(root, Value::Map(_)) {
        return Err(obs_error(
            "",
            format!(
                "the observation must be a map of keys to values, got {}",
                root.kind()
            ),
        ));
    }
    let mut images = Vec::with_capacity(map.cameras.len());
    for camera in &map.cameras {
        match lookup(root, &camera.key) {
            Some(v) => images.push(Some(CameraImage::Rgb(read_image(v, &camera.key)?))),
            None if camera.optional => images.push(None),
            None => {
                return Err(obs_error(
                    &camera.key,
                    format!(
                        "missing: expected the image of camera {:?} (uint8 or float array, HxWx3 or 3xHxW)",
                        quovla_train::config::short_camera_name(&camera.camera)
                    ),
                ))
            }
        }
    }
    let mut state = Vec::with_capacity(state_dim);
    for key in &map.state {
        let v = lookup(root, key).ok_or_else(|| {
            obs_error(
                key,
                format!("missing: expected the state ({state_dim} values in all)"),
            )
        })?;
        read_numbers(v, key, &mut state, state_dim)?;
    }
    if state.len() != state_dim {
        return Err(obs_error(
            &map.state.join(" + "),
            format!("{} state values, the policy takes {state_dim}", state.len()),
        ));
    }
    let prompt = match lookup(root, &map.prompt) {
        Some(Value::Str(s)) => s.clone(),
        Some(Value::Bin(b)) => String::from_utf8(b.clone())
            .map_err(|_| obs_error(&map.prompt, "the prompt bytes are not UTF-8"))?,
        Some(other) => {
            return Err(obs_error(
                &map.prompt,
                format!("expected a string, got {}", other.kind()),
            ))
        }
        None => map.default_prompt.clone().ok_or_else(|| {
            obs_error(&map.prompt, "missing: expected the task prompt (a string)")
        })?,
    };
    let seed = match lookup(root, &map.seed) {
        None => None,
        Some(v) => {
            let seed = match generic_data(v).unwrap_or(v) {
                Value::UInt(n) => Some(*n),
                Value::Int(n) => u64::try_from(*n).ok(),
                _ => None,
            };
            Some(seed.ok_or_else(|| {
                obs_error(
                    &map.seed,
                    "expected a non-negative integer seed (at most 2^64 - 1)",
                )
            })?)
        }
    };
    Ok(Request {
        observation: Observation {
            images,
            state,
            prompt,
        },
        seed,
    })
}

/// Appends a numeric array, numeric list or scalar to `out`; every value must be finite, and
/// `out` may not grow past `limit` (checked before an array is converted).
fn read_numbers(v: &Value, key: &str, out: &mut Vec<f32>, limit: usize) -> Result<(), ObsError> {
    let start = out.len();
    let too_many = |n: usize| {
        obs_error(
            key,
            format!("{n} or more state values, the policy takes {limit}"),
        )
    };
    if let Value::Array(items) = v {
        if start + items.len() > limit {
            return Err(too_many(start + items.len()));
        }
    }
    match v {
        Value::Array(items) => {
            for (i, item) in items.iter().enumerate() {
                let x = number(item).ok_or_else(|| {
                    obs_error(key, format!("element {i} is {}, not a number", item.kind()))
                })?;
                out.push(x as f32);
            }
        }
        _ => {
            if let Some(x) = number(v).or_else(|| generic_scalar(v)) {
                out.push(x as f32);
            } else {
                let a = NdArray::from_value(v).map_err(|e| obs_error(key, e.to_string()))?;
                if start + a.len() > limit {
                    return Err(too_many(start + a.len()));
                }
                if a.dtype == Dtype::Bool {
                    return Err(obs_error(key, "expected numbers, got a bool array"));
                }
                out.extend(a.to_f64().into_iter().map(|x| x as f32));
            }
        }
    }
    if let Some(i) = out[start..].iter().position(|x| !x.is_finite()) {
        return Err(obs_error(
            key,
            format!("value {i} is not finite ({})", out[start + i]),
        ));
    }
    Ok(())
}

fn number(v: &Value) -> Option<f64> {
    match *v {
        Value::Int(n) => Some(n as f64),
        Value::UInt(n) => Some(n as f64),
        Value::F32(x) => Some(f64::from(x)),
        Value::F64(x) => Some(x),
        _ => None,
    }
}

/// An HWC or CHW image array as 8-bit RGB: uint8 as is; floats in `[0, 1]` scaled by 255,
/// or, when any value is below -0.05, read as `[-1, 1]` (values up to 0.05 past either
/// end are clamped); both rounded to the nearest level, so
/// `p / 255` gives back `p` (openpi_client's `convert_to_uint8` truncates, which turns some
/// float32 `255 · (p / 255)` into `p − 1`).
pub fn read_image(v: &Value, key: &str) -> Result<RgbImage, ObsError> {
    let a = NdArray::from_value(v).map_err(|e| obs_error(key, e.to_string()))?;
    let expected = "expected an image of shape HxWx3 or 3xHxW";
    let (h, w, chw) = match a.shape.as_slice() {
        [h, w, 3] => (*h, *w, false),
        [3, h, w] => (*h, *w, true),
        other => return Err(obs_error(key, format!("{expected}, got shape {other:?}"))),
    };
    if h == 0 || w == 0 || h > MAX_IMAGE_SIDE || w > MAX_IMAGE_SIDE {
        return Err(obs_error(
            key,
            format!("{expected} with sides of 1 to {MAX_IMAGE_SIDE} pixels, got {h}x{w}"),
        ));
    }
    let hwc: Vec<u8> = if let Some(bytes) = a.as_u8() {
        bytes.to_vec()
    } else if a.dtype.is_float() {
        float_pixels(&a.to_f64(), key)?
    } else {
        return Err(obs_error(
            key,
            format!(
                "expected a uint8 or float image, got dtype {}",
                a.dtype_name
            ),
        ));
    };
    let hwc = if chw {
        let n = h * w;
        let mut out = vec![0u8; 3 * n];
        for c in 0..3 {
            for (i, &p) in hwc[c * n..(c + 1) * n].iter().enumerate() {
                out[i * 3 + c] = p;
            }
        }
        out
    } else {
        hwc
    };
    // Both sides are at most MAX_IMAGE_SIDE, so they fit u32.
    RgbImage::from_raw(w as u32, h as u32, hwc)
        .ok_or_else(|| obs_error(key, "the image's bytes do not fill its shape"))
}

fn float_pixels(values: &[f64], key: &str) -> Result<Vec<u8>, ObsError> {
    // A value just past the range (rounding, a resampler's overshoot) is still the range's
    // end; only a clearly negative value means [-1, 1].
    const SLACK: f64 = 0.05;
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for (i, &x) in values.iter().enumerate() {
        if !x.is_finite() {
            return Err(obs_error(
                key,
                format!("pixel value {i} is not finite ({x})"),
            ));
        }
        lo = lo.min(x);
        hi = hi.max(x);
    }
    let signed = lo < -SLACK;
    if hi > 1.0 + SLACK || lo < -1.0 - SLACK {
        return Err(obs_error(
            key,
            format!("a float image must lie in [0, 1] or [-1, 1]; its values span [{lo}, {hi}]"),
        ));
    }
    Ok(values
        .iter()
        .map(|&x| {
            let scaled = if signed { (x + 1.0) * 127.5 } else { x * 255.0 };
            // Within the slack the value may pass 255 or 0: `as` saturates.
            scaled.round() as u8
        })
        .collect())
}

/// The policy metadata sent on connect.
#[derive(Debug, Clone)]
pub struct Metadata {
    /// Actions per returned chunk.
    pub action_horizon: usize,
    /// The model's chunk length.
    pub model_horizon: usize,
    /// Real action dimensions per step.
    pub action_dim: usize,
    /// Real state dimensions.
    pub state_dim: usize,
    /// Square side the images are resized to.
    pub image_size: u32,
    /// Training steps of the checkpoint.
    pub checkpoint_step: u64,
    /// The checkpoint folder.
    pub checkpoint: String,
    /// Euler steps per chunk.
    pub sample_steps: usize,
}

impl Metadata {
    /// As a msgpack map: the numbers, and under `observation_keys` where each input is read.
    pub fn to_value(&self, map: &ObsMap) -> Value {
        let cameras = Value::Map(
            map.cameras
                .iter()
                .map(|c| {
                    (
                        Value::Str(quovla_train::config::short_camera_name(&c.camera).to_string()),
                        Value::Str(c.key.clone()),
                    )
                })
                .collect(),
        );
        let keys = Value::map([
            ("images", cameras),
            (
                "optional_images",
                Value::Array(
                    map.cameras
                        .iter()
                        .filter(|c| c.optional)
                        .map(|c| Value::Str(c.key.clone()))
                        .collect(),
                ),
            ),
            (
                "state",
                Value::Array(map.state.iter().cloned().map(Value::Str).collect()),
            ),
            ("prompt", Value::Str(map.prompt.clone())),
            ("seed", Value::Str(map.seed.clone())),
        ]);
        Value::map([
            ("policy", Value::Str("quovla".into())),
            ("action_horizon", Value::UInt(self.action_horizon as u64)),
            (
                "model_action_horizon",
                Value::UInt(self.model_horizon as u64),
            ),
            ("action_dim", Value::UInt(self.action_dim as u64)),
            ("state_dim", Value::UInt(self.state_dim as u64)),
            ("image_size", Value::UInt(u64::from(self.image_size))),
            ("sample_steps", Value::UInt(self.sample_steps as u64)),
            ("checkpoint_step", Value::UInt(self.checkpoint_step)),
            ("checkpoint", Value::Str(self.checkpoint.clone())),
            ("observation_keys", keys),
        ])
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test
    use super::*;
    use crate::numpy::encode_f32;

    fn u8_image(shape: &[u64], data: Vec<u8>) -> Value {
        Value::Map(vec![
            (Value::Bin(b"__ndarray__".to_vec()), Value::Bool(true)),
            (Value::Bin(b"data".to_vec()), Value::Bin(data)),
            (Value::Bin(b"dtype".to_vec()), Value::Str("|u1".into())),
            (
                Value::Bin(b"shape".to_vec()),
                Value::Array(shape.iter().map(|&d| Value::UInt(d)).collect()),
            ),
        ])
    }

    fn cameras() -> Vec<String> {
        vec![
            "observation.images.main".into(),
            "observation.images.wrist".into(),
        ]
    }

    #[test]
    fn default_keys_follow_openpi_and_a_file_overrides_them() {
        let map = ObsMap::defaults(&cameras());
        let keys: Vec<&str> = map.cameras.iter().map(|c| c.key.as_str()).collect();
        assert_eq!(keys, ["observation/image", "observation/wrist_image"]);
        let map = ObsMap::from_toml(
            "state = [\"a\", \"b\"]\noptional_cameras = [\"wrist\"]\n[cameras]\nmain = \"images/cam_high\"\n",
            &cameras(),
        )
        .unwrap();
        assert_eq!(map.cameras[0].key, "images/cam_high");
        assert!(map.cameras[1].optional && !map.cameras[0].optional);
        assert_eq!(map.state, ["a", "b"]);
        let bad = ObsMap::from_toml("[cameras]\nleft = \"x\"\n", &cameras());
        assert!(
            matches!(bad, Err(ObsMapError::UnknownCamera(..))),
            "{bad:?}"
        );
        assert!(matches!(
            ObsMap::from_toml("bogus = 1", &cameras()),
            Err(ObsMapError::Toml(_))
        ));
    }

    #[test]
    fn chw_hwc_and_float_images_give_the_same_pixels() {
        // 1x2 image: pixels (10, 20, 30) and (40, 50, 60).
        let hwc = read_image(&u8_image(&[1, 2, 3], vec![10, 20, 30, 40, 50, 60]), "k").unwrap();
        let chw = read_image(&u8_image(&[3, 1, 2], vec![10, 40, 20, 50, 30, 60]), "k").unwrap();
        assert_eq!(hwc, chw);
        let unit: Vec<f32> = [10u8, 20, 30, 40, 50, 60]
            .iter()
            .map(|&p| f32::from(p) / 255.0)
            .collect();
        let from_unit = read_image(&encode_f32(&unit, &[1, 2, 3]), "k").unwrap();
        assert_eq!(from_unit, hwc);
        // Every level survives p / 255 and p / 127.5 - 1 in float32.
        let all: Vec<f32> = (0..=255u8)
            .flat_map(|p| [f32::from(p) / 255.0; 3])
            .collect();
        let levels = read_image(&encode_f32(&all, &[1, 256, 3]), "k").unwrap();
        assert!(levels
            .as_raw()
            .chunks(3)
            .enumerate()
            .all(|(p, px)| px[0] as usize == p));
        let signed: Vec<f32> = [0u8, 255, 128, 1, 2, 3]
            .iter()
            .map(|&p| f32::from(p) / 127.5 - 1.0)
            .collect();
        let from_signed = read_image(&encode_f32(&signed, &[1, 2, 3]), "k").unwrap();
        assert_eq!(from_signed.as_raw(), &[0, 255, 128, 1, 2, 3]);
    }

    #[test]
    fn bad_images_name_the_key_and_what_was_expected() {
        let e = read_image(&u8_image(&[4, 4], vec![0; 16]), "observation/image").unwrap_err();
        assert_eq!(e.key, "observation/image");
        assert!(e.message.contains("HxWx3"), "{e}");
        let e = read_image(&encode_f32(&[0.0, 2.0, 0.5], &[1, 1, 3]), "k").unwrap_err();
        assert!(e.message.contains("[0, 1] or [-1, 1]"), "{e}");
        // A resampler's small undershoot keeps a [0, 1] image in [0, 1].
        let overshoot = read_image(&encode_f32(&[-0.0004, 0.5, 1.02], &[1, 1, 3]), "k").unwrap();
        assert_eq!(overshoot.as_raw(), &[0, 128, 255]);
        let e = read_image(&encode_f32(&[0.0, 1.2, 0.5], &[1, 1, 3]), "k").unwrap_err();
        assert!(e.message.contains("[0, 1] or [-1, 1]"), "{e}");
        let e = read_image(&encode_f32(&[0.0, f32::NAN, 0.5], &[1, 1, 3]), "k").unwrap_err();
        assert!(e.message.contains("not finite"), "{e}");
        let e = read_image(&Value::Str("x".into()), "k").unwrap_err();
        assert!(e.message.contains("numpy array"), "{e}");
    }

    #[test]
    fn observations_are_read_through_nested_maps_and_checked() {
        let image = u8_image(&[2, 2, 3], vec![7; 12]);
        let map = ObsMap::from_toml("[cameras]\nmain = \"images/cam_high\"\n", &cameras()).unwrap();
        let obs = Value::map([
            ("images", Value::map([("cam_high", image.clone())])),
            ("observation/wrist_image", image),
            ("observation/state", encode_f32(&[1.0, 2.0], &[2])),
            ("prompt", Value::Str("go".into())),
            ("seed", Value::UInt(9)),
        ]);
        let req = read_observation(&obs, &map, 2).unwrap();
        assert_eq!(
            (req.observation.state.clone(), req.seed),
            (vec![1.0, 2.0], Some(9))
        );
        assert_eq!(req.observation.prompt, "go");
        let e = read_observation(&obs, &map, 3).unwrap_err();
        assert!(
            e.message.contains("2 state values, the policy takes 3"),
            "{e}"
        );
        let nan = Value::map([("observation/state", encode_f32(&[f32::NAN], &[1]))]);
        let e = read_numbers(
            nan.get("observation/state").unwrap(),
            "s",
            &mut Vec::new(),
            1,
        )
        .unwrap_err();
        assert!(e.message.contains("not finite"), "{e}");
        let big = Value::map([("observation/state", encode_f32(&vec![0.0; 1000], &[1000]))]);
        let e = read_numbers(
            big.get("observation/state").unwrap(),
            "s",
            &mut Vec::new(),
            7,
        )
        .unwrap_err();
        assert!(
            e.message
                .contains("1000 or more state values, the policy takes 7"),
            "{e}"
        );
        let seeded = |seed: Value| Value::map([("seed", seed)]);
        let obs_seed = |v: Value| {
            let mut o = obs.clone();
            if let (Value::Map(entries), Value::Map(extra)) = (&mut o, seeded(v)) {
                entries.retain(|(k, _)| k.as_str() != Some("seed"));
                entries.extend(extra);
            }
            read_observation(&o, &map, 2).map(|r| r.seed)
        };
        assert_eq!(obs_seed(Value::UInt(u64::MAX)), Ok(Some(u64::MAX)));
        assert_eq!(
            obs_seed(Value::UInt((1 << 53) + 1)),
            Ok(Some((1 << 53) + 1))
        );
        assert!(obs_seed(Value::Int(-1)).is_err() && obs_seed(Value::F64(1.5)).is_err());
        let e = read_observation(&Value::UInt(1), &map, 2).unwrap_err();
        assert!(e.message.contains("must be a map"), "{e}");
    }
}
