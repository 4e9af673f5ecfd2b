//! Checkpoint folders: everything a run needs to continue bit for bit (DESIGN §7).
//!
//! ```text
//! <output>/checkpoints/step-000123/
//!   model.safetensors        the model's named tensors
//!   optimizer.safetensors    AdamW moments m.<name>, v.<name> and the step (crate::adamw)
//!   optimizer.json           {"step": 123}
//!   train.toml               the resolved train config (every default written out)
//!   norm_stats.json          the chunk dataset's norm stats, byte for byte
//!   state.json               format, format_version, step, loader position, RNG states
//!   policy.json              the data shape (cameras, horizon, dims, image side): with it the
//!                            folder samples and serves without the training dataset
//! ```
//!
//! A checkpoint is written into `.step-000123.tmp-<pid>` beside its final place, every file
//! synced, then renamed into place (an existing folder of the same step is replaced), so a
//! crash leaves either the whole checkpoint or none. [`latest`] is the highest step;
//! [`prune`] keeps the newest N. [`Checkpoint::open`] checks every file before anything is
//! loaded and names the missing or bad one.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor, Var};
use quovla_atomic::StagedDir;
use quovla_model::Rng;
use serde::{Deserialize, Serialize};

use crate::adamw::{AdamW, AdamWOptions};
use crate::config::TrainConfig;

use crate::error::{Error, Result};
use crate::loader::{DataShape, LoaderState};

/// The folder under the run's `output` that holds the checkpoints.
pub const CHECKPOINTS_DIR: &str = "checkpoints";
/// `format` of `state.json`.
pub const FORMAT: &str = "quovla-train-checkpoint";
/// `format_version` of `state.json`; other versions are refused.
pub const FORMAT_VERSION: u32 = 1;
/// The model's tensors.
pub const MODEL_FILE: &str = "model.safetensors";
/// The optimizer's moments.
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
/// The optimizer's step.
pub const OPTIMIZER_JSON: &str = "optimizer.json";
/// The train config.
pub const CONFIG_FILE: &str = "train.toml";
/// The norm stats the data was normalized with.
pub const NORM_STATS_FILE: &str = "norm_stats.json";
/// Step, loader position and RNGs.
pub const STATE_FILE: &str = "state.json";
/// The data shape a policy needs (not in checkpoints written before it existed).
pub const POLICY_FILE: &str = "policy.json";
/// Every file a checkpoint folder must hold.
pub const FILES: [&str; 6] = [
    MODEL_FILE,
    OPTIMIZER_FILE,
    OPTIMIZER_JSON,
    CONFIG_FILE,
    NORM_STATS_FILE,
    STATE_FILE,
];

/// `state.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointState {
    /// [`FORMAT`].
    pub format: String,
    /// [`FORMAT_VERSION`].
    pub format_version: u32,
    /// Optimizer steps done.
    pub step: u64,
    /// Where the training loader continues.
    pub loader: LoaderState,
    /// The run's random streams by purpose (e.g. `noise`, `time`), each resuming where it
    /// stopped.
    pub rngs: BTreeMap<String, Rng>,
}

impl CheckpointState {
    /// The state at `step` in the current format.
    pub fn new(step: u64, loader: LoaderState, rngs: BTreeMap<String, Rng>) -> CheckpointState {
        CheckpointState {
            format: FORMAT.into(),
            format_version: FORMAT_VERSION,
            step,
            loader,
            rngs,
        }
    }
}

/// `optimizer.json`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct OptimizerMeta {
    step: u64,
}

/// `step-000123`: at least six digits, so names sort like steps up to a million.
pub fn step_dir_name(step: u64) -> String {
    format!("step-{step:06}")
}

fn parse_step_dir(name: &str) -> Option<u64> {
    let digits = name.strip_prefix("step-")?;
    if digits.len() < 6 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// The norm stats file of a chunk dataset (what [`save`] copies).
pub fn dataset_norm_stats(dataset: &quovla_dataset::ChunkDataset) -> PathBuf {
    dataset
        .root()
        .join(&dataset.info().normalization.norm_stats_path)
}

/// Writes the checkpoint of `state.step` under `<output>/checkpoints/` and returns its
/// folder. `model` are the named tensors to save (names unique); `norm_stats` is the file to
/// copy (see [`dataset_norm_stats`]); `shape` the data shape the model was built for. The
/// optimizer's step must equal `state.step`.
pub fn save(
    output: &Path,
    model: &[(String, Tensor)],
    optimizer: &AdamW,
    config: &TrainConfig,
    norm_stats: &Path,
    shape: &DataShape,
    state: &CheckpointState,
) -> Result<PathBuf> {
    if optimizer.step_count() != state.step {
        return Err(Error::Options(format!(
            "the optimizer has taken {} steps, the checkpoint is for step {}",
            optimizer.step_count(),
            state.step
        )));
    }
    let root = output.join(CHECKPOINTS_DIR);
    std::fs::create_dir_all(&root).map_err(|e| Error::io(&root, e))?;
    let name = step_dir_name(state.step);
    let dir = root.join(&name);
    // An existing folder of the same step is replaced (a rerun of the same step).
    let staged = StagedDir::create(&dir, true)?;
    let tmp = staged.path().to_path_buf();
    let written = (|| -> Result<()> {
        let mut map: HashMap<&str, Tensor> = HashMap::with_capacity(model.len());
        for (n, t) in model {
            if map.insert(n.as_str(), t.clone()).is_some() {
                return Err(Error::param(n, "two model tensors have this name"));
            }
        }
        let model_path = tmp.join(MODEL_FILE);
        candle_core::safetensors::save(&map, &model_path)
            .map_err(|e| Error::format(&model_path, e.to_string()))?;
        quovla_atomic::sync_file(&model_path)?;
        let opt_path = tmp.join(OPTIMIZER_FILE);
        optimizer.save(&opt_path)?;
        quovla_atomic::sync_file(&opt_path)?;
        let meta = OptimizerMeta { step: state.step };
        quovla_atomic::write_synced(&tmp.join(OPTIMIZER_JSON), &json_bytes(&meta)?)?;
        quovla_atomic::write_synced(&tmp.join(CONFIG_FILE), config.to_toml().as_bytes())?;
        let stats = std::fs::read(norm_stats).map_err(|e| Error::io(norm_stats, e))?;
        quovla_atomic::write_synced(&tmp.join(NORM_STATS_FILE), &stats)?;
        quovla_atomic::write_synced(&tmp.join(STATE_FILE), &json_bytes(state)?)?;
        quovla_atomic::write_synced(&tmp.join(POLICY_FILE), &json_bytes(shape)?)?;
        Ok(())
    })();
    // On an error `staged` is dropped, which removes the folder.
    written?;
    Ok(staged.publish(true)?)
}

fn json_bytes<T: Serialize>(v: &T) -> Result<Vec<u8>> {
    let mut b = serde_json::to_vec_pretty(v)
        .map_err(|e| Error::Options(format!("serializing a checkpoint file: {e}")))?;
    b.push(b'\n');
    Ok(b)
}

/// The checkpoints under `<output>/checkpoints/`, by ascending step (temporary folders of
/// unfinished writes are not checkpoints). No folder: none.
pub fn list(output: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let root = output.join(CHECKPOINTS_DIR);
    let entries = match std::fs::read_dir(&root) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(vec![]),
        Err(e) => return Err(Error::io(&root, e)),
    };
    let mut out = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(&root, e))?;
        let Some(step) = entry.file_name().to_str().and_then(parse_step_dir) else {
            continue;
        };
        if entry.path().is_dir() {
            out.push((step, entry.path()));
        }
    }
    out.sort();
    Ok(out)
}

/// The checkpoint with the highest step, if any.
pub fn latest(output: &Path) -> Result<Option<PathBuf>> {
    Ok(list(output)?.pop().map(|(_, p)| p))
}

/// Removes all but the newest `keep` checkpoints (at least one is kept); returns the removed
/// folders.
pub fn prune(output: &Path, keep: usize) -> Result<Vec<PathBuf>> {
    let all = list(output)?;
    let n = all.len().saturating_sub(keep.max(1));
    let mut removed = Vec::new();
    for (_, dir) in all.into_iter().take(n) {
        std::fs::remove_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        removed.push(dir);
    }
    Ok(removed)
}

/// A checked checkpoint folder (see [`Checkpoint::open`]).
#[derive(Debug, Clone)]
pub struct Checkpoint {
    /// The folder.
    pub dir: PathBuf,
    /// `state.json`.
    pub state: CheckpointState,
    /// `train.toml`.
    pub config: TrainConfig,
    /// `norm_stats.json`, as bytes.
    pub norm_stats: Vec<u8>,
    /// `policy.json`, when the checkpoint has one.
    pub shape: Option<DataShape>,
}

impl Checkpoint {
    /// Opens and checks a checkpoint folder: every file present; `state.json` of this format
    /// and version with the folder's step; `optimizer.json` with the same step; `train.toml` a
    /// valid config; `norm_stats.json` openpi's shape; both safetensors files with a readable
    /// header whose tensors fill the file exactly. Errors name the file.
    pub fn open(dir: &Path) -> Result<Checkpoint> {
        if !dir.is_dir() {
            return Err(Error::Missing {
                path: dir.to_path_buf(),
            });
        }
        for f in FILES {
            if !dir.join(f).is_file() {
                return Err(Error::Missing { path: dir.join(f) });
            }
        }
        let state_path = dir.join(STATE_FILE);
        let state: CheckpointState = read_json(&state_path)?;
        if state.format != FORMAT || state.format_version != FORMAT_VERSION {
            return Err(Error::format(
                &state_path,
                format!(
                    "format {:?} version {}: expected {FORMAT:?} version {FORMAT_VERSION}",
                    state.format, state.format_version
                ),
            ));
        }
        if let Some(step) = dir
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(parse_step_dir)
        {
            if step != state.step {
                return Err(Error::format(
                    &state_path,
                    format!("step {} in a folder named for step {step}", state.step),
                ));
            }
        }
        let opt_json = dir.join(OPTIMIZER_JSON);
        let meta: OptimizerMeta = read_json(&opt_json)?;
        if meta.step != state.step {
            return Err(Error::format(
                &opt_json,
                format!("step {}, state.json says {}", meta.step, state.step),
            ));
        }
        let config = TrainConfig::load(&dir.join(CONFIG_FILE))?;
        let ns_path = dir.join(NORM_STATS_FILE);
        let norm_stats = std::fs::read(&ns_path).map_err(|e| Error::io(&ns_path, e))?;
        let ns: serde_json::Value = serde_json::from_slice(&norm_stats)
            .map_err(|e| Error::format(&ns_path, e.to_string()))?;
        if !ns.get("norm_stats").is_some_and(|v| v.is_object()) {
            return Err(Error::format(&ns_path, "no \"norm_stats\" object"));
        }
        check_safetensors(&dir.join(MODEL_FILE))?;
        check_safetensors(&dir.join(OPTIMIZER_FILE))?;
        let policy_path = dir.join(POLICY_FILE);
        let shape = if policy_path.is_file() {
            Some(read_json(&policy_path)?)
        } else {
            None
        };
        Ok(Checkpoint {
            dir: dir.to_path_buf(),
            state,
            config,
            norm_stats,
            shape,
        })
    }

    /// Opens the newest checkpoint of a run, if any.
    pub fn latest(output: &Path) -> Result<Option<Checkpoint>> {
        latest(output)?.map(|d| Checkpoint::open(&d)).transpose()
    }

    /// The step.
    pub fn step(&self) -> u64 {
        self.state.step
    }

    /// The model's tensors by name.
    pub fn load_model(&self, device: &Device) -> Result<HashMap<String, Tensor>> {
        let path = self.dir.join(MODEL_FILE);
        candle_core::safetensors::load(&path, device)
            .map_err(|e| Error::format(&path, e.to_string()))
    }

    /// Sets every parameter of `model` from the checkpoint: a parameter the file lacks, or a
    /// tensor in it the model does not have (another config, or a checkpoint of an earlier
    /// model), is an error naming it — never a silent partial load.
    pub fn restore_model(&self, model: &quovla_model::QuoVla, device: &Device) -> Result<()> {
        let tensors = self.load_model(device)?;
        let source = self.dir.display().to_string();
        if let Some(extra) = tensors.keys().filter(|n| !model.params().contains(n)).min() {
            let hint = if extra.starts_with("quovla.expert_prefix.") {
                " (a checkpoint from before quovla's expert read each VLM layer's keys/values as π0.5's does, DESIGN §15: retrain it)"
            } else {
                " (a different model config?)"
            };
            return Err(Error::param(
                extra.as_str(),
                format!("in the checkpoint {source} but not a parameter of this model{hint}"),
            ));
        }
        for name in model
            .params()
            .names()
            .map(str::to_string)
            .collect::<Vec<_>>()
        {
            let t = tensors
                .get(&name)
                .ok_or_else(|| Error::param(&name, "missing from the checkpoint"))?;
            model.params().set(&name, t, &source)?;
        }
        Ok(())
    }

    /// The optimizer state for `params` (sorted by name), checked against them and the step.
    pub fn load_optimizer(&self, params: &[(String, Var)], options: AdamWOptions) -> Result<AdamW> {
        let path = self.dir.join(OPTIMIZER_FILE);
        let opt = AdamW::load(&path, params, options)?;
        if opt.step_count() != self.state.step {
            return Err(Error::format(
                &path,
                format!(
                    "step {}, state.json says {}",
                    opt.step_count(),
                    self.state.step
                ),
            ));
        }
        Ok(opt)
    }
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_slice(&bytes).map_err(|e| Error::format(path, e.to_string()))
}

/// Reads a safetensors header (8-byte little-endian length, JSON) and checks that the tensors'
/// data offsets are in order, inside the file and cover it exactly.
fn check_safetensors(path: &Path) -> Result<()> {
    let bad = |m: String| Error::format(path, m);
    let mut f = File::open(path).map_err(|e| Error::io(path, e))?;
    let len = f.metadata().map_err(|e| Error::io(path, e))?.len();
    let mut n = [0u8; 8];
    f.read_exact(&mut n)
        .map_err(|_| bad("shorter than a safetensors header".into()))?;
    let n = u64::from_le_bytes(n);
    if n > 100 << 20 || 8 + n > len {
        return Err(bad(format!(
            "header length {n} does not fit the file ({len} bytes)"
        )));
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header)
        .map_err(|e| bad(format!("reading the header: {e}")))?;
    let header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(&header).map_err(|e| bad(format!("header: {e}")))?;
    let mut spans = Vec::new();
    for (name, v) in &header {
        if name == "__metadata__" {
            continue;
        }
        let offs = v
            .get("data_offsets")
            .and_then(|o| o.as_array())
            .and_then(|o| Some((o.first()?.as_u64()?, o.get(1)?.as_u64()?)))
            .ok_or_else(|| bad(format!("tensor {name:?} has no data_offsets")))?;
        if offs.0 > offs.1 {
            return Err(bad(format!("tensor {name:?} has bad data_offsets")));
        }
        spans.push(offs);
    }
    spans.sort_unstable();
    let mut end = 0;
    for (a, b) in spans {
        if a != end {
            return Err(bad("tensor data overlaps or has gaps".into()));
        }
        end = b;
    }
    if 8 + n + end != len {
        return Err(bad(format!(
            "the tensors need {} bytes, the file has {len} (truncated?)",
            8 + n + end
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use candle_core::DType;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("quovla-ckpt-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    struct Run {
        out: PathBuf,
        params: Vec<(String, Var)>,
        opt: AdamW,
        config: TrainConfig,
        norm: PathBuf,
    }

    fn run(name: &str) -> Run {
        let out = tmp(name);
        let dev = Device::Cpu;
        let params = vec![
            (
                "a.weight".to_string(),
                Var::new(&[[1f32, 2.0], [3.0, 4.0]], &dev).unwrap(),
            ),
            ("b.bias".to_string(), Var::new(&[0.5f32], &dev).unwrap()),
        ];
        let opt = AdamW::new(&params, AdamWOptions::default()).unwrap();
        let config = TrainConfig::from_toml_str("dataset = \"d\"\nsteps = 5\n", "t").unwrap();
        let norm = out.join("norm_stats.json");
        std::fs::write(&norm, b"{\"norm_stats\": {}}\n").unwrap();
        Run {
            out,
            params,
            opt,
            config,
            norm,
        }
    }

    fn step(r: &mut Run) {
        let loss = r
            .params
            .iter()
            .map(|(_, p)| p.as_tensor().sqr().unwrap().sum_all().unwrap())
            .reduce(|a, b| (a + b).unwrap())
            .unwrap();
        r.opt
            .step(&r.params, &loss.backward().unwrap(), 0.1)
            .unwrap();
    }

    fn save_at(r: &Run) -> PathBuf {
        let model: Vec<(String, Tensor)> = r
            .params
            .iter()
            .map(|(n, p)| (n.clone(), p.as_tensor().clone()))
            .collect();
        let mut rngs = BTreeMap::new();
        let mut noise = Rng::new(3);
        noise.next_u64();
        rngs.insert("noise".to_string(), noise);
        let state = CheckpointState::new(
            r.opt.step_count(),
            LoaderState {
                epoch: 1,
                cursor: r.opt.step_count(),
            },
            rngs,
        );
        let shape = DataShape {
            horizon: 4,
            max_dim: 8,
            state_dim: 2,
            action_dim: 3,
            cameras: vec!["observation.images.main".into()],
            image_size: 32,
        };
        save(&r.out, &model, &r.opt, &r.config, &r.norm, &shape, &state).unwrap()
    }

    #[test]
    fn save_open_load_round_trip() {
        let mut r = run("roundtrip");
        step(&mut r);
        step(&mut r);
        let dir = save_at(&r);
        assert_eq!(dir, r.out.join("checkpoints/step-000002"));
        let names: Vec<String> = std::fs::read_dir(r.out.join("checkpoints"))
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        assert_eq!(
            names,
            vec!["step-000002".to_string()],
            "no temporary folder left"
        );

        let ck = Checkpoint::open(&dir).unwrap();
        assert_eq!(ck.step(), 2);
        assert_eq!(
            ck.state.loader,
            LoaderState {
                epoch: 1,
                cursor: 2
            }
        );
        let mut want = Rng::new(3);
        want.next_u64();
        assert_eq!(ck.state.rngs["noise"], want);
        assert_eq!(ck.config, r.config);
        assert_eq!(ck.norm_stats, std::fs::read(&r.norm).unwrap());
        let model = ck.load_model(&Device::Cpu).unwrap();
        for (n, p) in &r.params {
            let a = model[n].flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let b = p
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            assert_eq!(a, b, "{n}");
        }
        let opt = ck
            .load_optimizer(&r.params, AdamWOptions::default())
            .unwrap();
        assert_eq!(opt.step_count(), 2);

        // Saving the same step again replaces it.
        let again = save_at(&r);
        assert_eq!(again, dir);
        Checkpoint::open(&dir).unwrap();
        std::fs::remove_dir_all(&r.out).unwrap();
    }

    #[test]
    fn latest_and_prune() {
        let mut r = run("prune");
        assert_eq!(latest(&r.out).unwrap(), None);
        for _ in 0..4 {
            step(&mut r);
            save_at(&r);
        }
        // Not checkpoints: a temporary folder, a short name, a file.
        std::fs::create_dir_all(r.out.join("checkpoints/.step-000009.tmp-1")).unwrap();
        std::fs::create_dir_all(r.out.join("checkpoints/step-9")).unwrap();
        std::fs::write(r.out.join("checkpoints/step-000010"), b"").unwrap();
        let steps: Vec<u64> = list(&r.out).unwrap().into_iter().map(|(s, _)| s).collect();
        assert_eq!(steps, vec![1, 2, 3, 4]);
        assert_eq!(
            latest(&r.out).unwrap(),
            Some(r.out.join("checkpoints/step-000004"))
        );
        let removed = prune(&r.out, 2).unwrap();
        assert_eq!(removed.len(), 2);
        let steps: Vec<u64> = list(&r.out).unwrap().into_iter().map(|(s, _)| s).collect();
        assert_eq!(steps, vec![3, 4]);
        assert_eq!(Checkpoint::latest(&r.out).unwrap().unwrap().step(), 4);
        std::fs::remove_dir_all(&r.out).unwrap();
    }

    #[test]
    fn damage_is_named() {
        let mut r = run("damage");
        step(&mut r);
        let dir = save_at(&r);
        let copy = |name: &str| {
            let d = r.out.join("damaged").join(name);
            let _ = std::fs::remove_dir_all(&d);
            std::fs::create_dir_all(&d).unwrap();
            for e in std::fs::read_dir(&dir).unwrap() {
                let e = e.unwrap();
                std::fs::copy(e.path(), d.join(e.file_name())).unwrap();
            }
            d
        };
        let expect = |d: &Path, file: &str| {
            let e = Checkpoint::open(d).unwrap_err().to_string();
            assert!(e.contains(file), "{file}: {e}");
        };
        for f in FILES {
            let d = copy("step-000001");
            std::fs::remove_file(d.join(f)).unwrap();
            expect(&d, f);
        }
        // A truncated model file.
        let d = copy("step-000001");
        let bytes = std::fs::read(d.join(MODEL_FILE)).unwrap();
        std::fs::write(d.join(MODEL_FILE), &bytes[..bytes.len() - 3]).unwrap();
        expect(&d, MODEL_FILE);
        // Steps that disagree.
        let d = copy("step-000001");
        std::fs::write(d.join(OPTIMIZER_JSON), b"{\"step\": 7}").unwrap();
        expect(&d, OPTIMIZER_JSON);
        let d = copy("step-000005");
        expect(&d, STATE_FILE);
        // A bad config and bad norm stats.
        let d = copy("step-000001");
        std::fs::write(d.join(CONFIG_FILE), b"dataset = \"d\"\nsteps = 0\n").unwrap();
        expect(&d, CONFIG_FILE);
        let d = copy("step-000001");
        std::fs::write(d.join(NORM_STATS_FILE), b"[]").unwrap();
        expect(&d, NORM_STATS_FILE);
        // An optimizer state for other parameters.
        let d = copy("step-000001");
        let ck = Checkpoint::open(&d).unwrap();
        let other = vec![(
            "c".to_string(),
            Var::zeros(1, DType::F32, &Device::Cpu).unwrap(),
        )];
        let e = ck
            .load_optimizer(&other, AdamWOptions::default())
            .unwrap_err()
            .to_string();
        // `c` has no moments (as a parameter frozen when the state was saved would not);
        // the file's tensors for parameters the model lacks are the error.
        assert!(
            e.contains(OPTIMIZER_FILE) && e.contains("belongs to no parameter"),
            "{e}"
        );
        std::fs::remove_dir_all(&r.out).unwrap();
    }
}
