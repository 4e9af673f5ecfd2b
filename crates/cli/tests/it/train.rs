//! `quovla train` and `quovla sample` end to end on the fixtures: a run stopped and resumed
//! equals an uninterrupted one bit for bit; sampling prints the chunk with the ground truth;
//! bad configs fail naming the key.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use quovla_testkit::TempDir;

use crate::common::{fixtures_chunked, quovla};

/// Runs `quovla` and asserts it succeeded, showing its stderr otherwise.
fn quovla_ok(args: &[&str]) -> std::process::Output {
    let out = quovla(args);
    assert!(
        out.status.success(),
        "quovla {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

/// The fixtures converted and chunked (no augmentation randomness is involved in building).
fn chunks(root: &Path) -> PathBuf {
    fixtures_chunked(root, "frames", "chunks").1
}

fn config(root: &Path, dataset: &Path, run: &str, extra: &str) -> PathBuf {
    let path = root.join(format!("{run}.toml"));
    let text = format!(
        "dataset = {:?}\noutput = {:?}\npreset = \"tiny\"\nsteps = 4\nbatch_size = 4\nseed = 3\nlog_every = 1\n{extra}\n\
         [optimizer]\nlr = 1e-3\n[schedule]\nwarmup_steps = 2\ndecay_steps = 4\ndecay_lr = 1e-4\n\
         [checkpoint]\nevery = 2\nkeep = 3\n[validation]\nevery = 100\nbatches = 1\n",
        s(dataset),
        s(&root.join(run))
    );
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn a_resumed_run_equals_an_uninterrupted_one_and_sampling_works() {
    let scratch = TempDir::new("train-resume");
    let root = scratch.path();
    let data = chunks(root);
    let straight = config(root, &data, "straight", "");
    let out = quovla_ok(&["train", "--config", &s(&straight), "--quiet", "--json"]);
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(summary["steps"], 4);
    let v = &summary["validation"];
    assert!(
        v["action_mse"].as_f64().unwrap().is_finite() && v["baseline_mse"].as_f64().unwrap() > 0.0
    );

    let split = config(root, &data, "split", "");
    quovla_ok(&["train", "--config", &s(&split), "--quiet", "--stop-at", "2"]);
    assert!(root.join("split/checkpoints/step-000002").is_dir());
    assert!(!root.join("split/checkpoints/step-000004").exists());
    quovla_ok(&["train", "--config", &s(&split), "--quiet", "--resume"]);
    assert_same_checkpoint(root, "straight", "split", "step-000004");
    // The per-step losses agree too (timings aside).
    let losses = |run: &str| step_losses(&root.join(run));
    assert_eq!(losses("straight"), losses("split"));
    assert_eq!(losses("straight").len(), 4);

    let out = quovla_ok(&[
        "sample",
        "--checkpoint",
        &s(&root.join("straight")),
        "--dataset",
        &s(&data),
        "--json",
    ]);
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(doc["checkpoint_step"], 4);
    let actions = doc["actions"].as_array().unwrap();
    assert_eq!(actions.len(), 50);
    assert_eq!(actions[0].as_array().unwrap().len(), 7);
    assert_eq!(doc["ground_truth"].as_array().unwrap().len(), 50);
    assert!(doc["mse"].as_f64().unwrap().is_finite());
    let again = quovla(&[
        "sample",
        "--checkpoint",
        &s(&root.join("straight")),
        "--dataset",
        &s(&data),
        "--json",
    ]);
    assert_eq!(
        out.stdout, again.stdout,
        "sampling with the same seed is deterministic"
    );
    // A checkpoint holding a tensor the model does not have (one of an earlier model) is
    // refused, naming it — not sampled from half-loaded.
    let ck = root.join("straight/checkpoints/step-000004/model.safetensors");
    let mut tensors = candle_core::safetensors::load(&ck, &candle_core::Device::Cpu).unwrap();
    tensors.insert(
        "quovla.expert_prefix.layers.0.k_proj.weight".into(),
        candle_core::Tensor::zeros(
            (64, 256),
            candle_core::DType::F32,
            &candle_core::Device::Cpu,
        )
        .unwrap(),
    );
    candle_core::safetensors::save(&tensors, &ck).unwrap();
    let refused = quovla(&[
        "sample",
        "--checkpoint",
        &s(&root.join("straight")),
        "--dataset",
        &s(&data),
    ]);
    let err = String::from_utf8_lossy(&refused.stderr);
    assert_eq!(refused.status.code(), Some(1), "{err}");
    assert!(
        err.contains("quovla.expert_prefix.layers.0.k_proj.weight") && err.contains("DESIGN §15"),
        "{err}"
    );
}

/// The model weights of checkpoint `step` of the run at `run`.
/// `(step, loss)` of every training step a run logged in its `metrics.jsonl`.
fn step_losses(run: &Path) -> Vec<(u64, f64)> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            Some((v.get("step")?.as_u64()?, v.get("loss")?.as_f64()?))
        })
        .collect()
}

fn checkpoint_weights(
    run: &Path,
    step: &str,
) -> std::collections::HashMap<String, candle_core::Tensor> {
    candle_core::safetensors::load(
        run.join("checkpoints").join(step).join("model.safetensors"),
        &candle_core::Device::Cpu,
    )
    .unwrap()
}

/// The checkpoint `step` of runs `a` and `b` under `root` holds the same bytes (weights,
/// optimizer state, run state).
fn assert_same_checkpoint(root: &Path, a: &str, b: &str, step: &str) {
    for file in ["model.safetensors", "optimizer.safetensors", "state.json"] {
        let read = |run: &str| {
            std::fs::read(root.join(run).join("checkpoints").join(step).join(file)).unwrap()
        };
        assert!(read(a) == read(b), "{file} differs between {a} and {b}");
    }
}

/// Whether two tensors hold the same f32 values, bit for bit.
fn same_values(a: &candle_core::Tensor, b: &candle_core::Tensor) -> bool {
    a.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        == b.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

#[test]
fn frozen_parameters_stay_put_and_the_state_conditions_the_expert() {
    let scratch = TempDir::new("train-frozen");
    let root = scratch.path();
    let data = chunks(root);
    let vision = "paligemma_with_expert.paligemma.model.vision_tower.";
    let extra = format!(
        "state_cond = true\nprompt_format = \"plain\"\nmax_token_len = 24\nfreeze = [{vision:?}]\n"
    );
    let cfg = config(root, &data, "frozen", &extra);
    quovla_ok(&["train", "--config", &s(&cfg), "--quiet"]);
    let (a, b) = (
        checkpoint_weights(&root.join("frozen"), "step-000002"),
        checkpoint_weights(&root.join("frozen"), "step-000004"),
    );
    let same = |name: &str| same_values(&a[name], &b[name]);
    let frozen: Vec<&String> = a.keys().filter(|k| k.starts_with(vision)).collect();
    assert!(!frozen.is_empty());
    for name in frozen {
        assert!(same(name), "{name} moved although frozen");
    }
    assert!(
        !same("quovla.state_proj.weight"),
        "the state projection trains"
    );
    assert!(!same("action_in_proj.weight"));

    let cfg = config(root, &data, "nope", "freeze = [\"nope.\"]\n");
    let out = quovla(&["train", "--config", &s(&cfg), "--quiet"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("nope."));
}

#[test]
fn a_frozen_vlm_stays_put_the_rest_trains_and_a_resumed_run_is_the_same() {
    let scratch = TempDir::new("train-frozen-vlm");
    let root = scratch.path();
    let data = chunks(root);
    let extra = "freeze = [\"vlm\"]\n";
    let straight = config(root, &data, "straight", extra);
    quovla_ok(&["train", "--config", &s(&straight), "--quiet"]);
    let (a, b) = (
        checkpoint_weights(&root.join("straight"), "step-000002"),
        checkpoint_weights(&root.join("straight"), "step-000004"),
    );
    let vlm: Vec<&String> = a
        .keys()
        .filter(|k| k.starts_with("paligemma_with_expert.paligemma."))
        .collect();
    assert!(vlm.len() > 10);
    for name in vlm {
        assert!(
            same_values(&a[name], &b[name]),
            "{name} moved although frozen"
        );
    }
    for name in [
        "action_in_proj.weight",
        "paligemma_with_expert.gemma_expert.model.layers.0.self_attn.q_proj.weight",
    ] {
        assert!(!same_values(&a[name], &b[name]), "{name} did not train");
    }
    let split = config(root, &data, "split", extra);
    quovla_ok(&["train", "--config", &s(&split), "--quiet", "--stop-at", "2"]);
    quovla_ok(&["train", "--config", &s(&split), "--quiet", "--resume"]);
    assert_same_checkpoint(root, "straight", "split", "step-000004");
}

#[test]
fn a_run_without_cameras_trains_everything_else_and_the_demo_switches_sample() {
    let scratch = TempDir::new("train-nocam");
    let root = scratch.path();
    let data = chunks(root);
    // No camera: the vision tower has no path to the loss and is left untrained instead of
    // failing AdamW's every-parameter-has-a-gradient check. The demo's switches ride along.
    let extra = "cameras = []\nstate_cond = true\nprompt_format = \"plain\"\nmax_token_len = 24\n\
                 zero_action_padding = true\n[objective]\nstd_eps = 0.1\n";
    let cfg = config(root, &data, "nocam", extra);
    quovla_ok(&["train", "--config", &s(&cfg), "--quiet"]);
    let (a, b) = (
        checkpoint_weights(&root.join("nocam"), "step-000002"),
        checkpoint_weights(&root.join("nocam"), "step-000004"),
    );
    let same = |name: &str| same_values(&a[name], &b[name]);
    assert!(same(
        "paligemma_with_expert.paligemma.model.vision_tower.vision_model.encoder.layers.0.mlp.fc1.weight"
    ));
    assert!(!same("action_in_proj.weight"));
    let out = quovla_ok(&[
        "sample",
        "--checkpoint",
        &s(&root.join("nocam")),
        "--dataset",
        &s(&data),
        "--json",
    ]);
    let doc: serde_json::Value =
        serde_json::from_str(&String::from_utf8_lossy(&out.stdout)).unwrap();
    assert!(doc["mse"].as_f64().unwrap().is_finite());

    let cfg = config(root, &data, "patch", "patch_size = 16\n");
    quovla_ok(&["train", "--config", &s(&cfg), "--quiet"]);
    let cfg = config(root, &data, "badpatch", "patch_size = 24\n");
    let out = quovla(&["train", "--config", &s(&cfg), "--quiet"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("patch_size"));
}

#[test]
fn bad_train_configs_fail_naming_the_key() {
    let scratch = TempDir::new("train-bad");
    let root = scratch.path();
    let data = root.join("missing-dataset");
    let cfg = config(root, &data, "bad", "[quotient]\nbitz = 4\n");
    let out = quovla(&["train", "--config", &s(&cfg)]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bitz"), "{err}");
    let cfg = config(root, &data, "nodata", "");
    let out = quovla(&["train", "--config", &s(&cfg)]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing-dataset"));
    let out = quovla(&["train", "--config", &s(&cfg), "--device", "cuda:0"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("cuda"));
}

/// Starts `quovla serve` on a free port; returns the child and its address.
fn serve(run: &Path) -> (std::process::Child, String) {
    use std::io::BufRead;
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_quovla"))
        .args([
            "serve",
            "--checkpoint",
            &s(run),
            "--port",
            "0",
            "--stats-every",
            "0",
        ])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let addr = line
        .trim()
        .strip_prefix("listening on ws://")
        .unwrap_or_else(|| panic!("quovla serve printed {line:?}"))
        .to_string();
    (child, addr)
}

fn u8_array(img: &image::RgbImage) -> quovla_serve::msgpack::Value {
    use quovla_serve::msgpack::Value;
    let (w, h) = img.dimensions();
    let key = |k: &str| Value::Bin(k.as_bytes().to_vec());
    Value::Map(vec![
        (key("__ndarray__"), Value::Bool(true)),
        (key("data"), Value::Bin(img.as_raw().clone())),
        (key("dtype"), Value::Str("|u1".into())),
        (
            key("shape"),
            Value::Array(vec![
                Value::UInt(h.into()),
                Value::UInt(w.into()),
                Value::UInt(3),
            ]),
        ),
    ])
}

fn max_diff(a: &[Vec<f32>], b: &[Vec<f32>]) -> f32 {
    assert_eq!((a.len(), a[0].len()), (b.len(), b[0].len()));
    a.iter()
        .flatten()
        .zip(b.iter().flatten())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn a_served_policy_answers_as_it_samples_alone_and_in_batches() {
    use quovla_serve::msgpack::{decode, encode, Value};
    use quovla_train::policy::{dataset_frame, CameraImage, Observation, Policy};
    use std::io::{Read, Write};
    use tungstenite::Message;

    let scratch = TempDir::new("train-serve");
    let root = scratch.path();
    let data = chunks(root);
    let cfg = config(root, &data, "run", "sample_steps = 3");
    quovla_ok(&["train", "--config", &s(&cfg), "--quiet"]);
    let run = root.join("run");

    // Three rows of one validation episode, as a robot would send them: decoded pixels and
    // a raw state (here the stored values; any numbers are normalized the same way).
    let policy = Policy::load(&run, &candle_core::Device::Cpu).unwrap();
    let first = dataset_frame(&policy, &data, None, None).unwrap();
    let observations: Vec<Observation> = [0, 3, 7]
        .iter()
        .map(|&f| {
            let frame = dataset_frame(&policy, &data, Some(first.episode), Some(f)).unwrap();
            let images = frame
                .images
                .iter()
                .map(|img| match img {
                    Some(CameraImage::Encoded(b)) => Some(CameraImage::Rgb(
                        image::load_from_memory(b).unwrap().to_rgb8(),
                    )),
                    other => other.clone(),
                })
                .collect();
            Observation {
                images,
                state: frame.state[..policy.shape().state_dim].to_vec(),
                prompt: frame.prompt,
            }
        })
        .collect();
    let alone: Vec<Vec<Vec<f32>>> = observations
        .iter()
        .enumerate()
        .map(|(i, o)| policy.sample(o, 100 + i as u64).unwrap())
        .collect();
    let prepared: Vec<_> = observations
        .iter()
        .map(|o| policy.prepare(o).unwrap())
        .collect();
    let batch: Vec<_> = prepared
        .iter()
        .enumerate()
        .map(|(i, p)| (p, 100 + i as u64))
        .collect();
    let together = policy.sample_batch(&batch).unwrap();
    for (a, b) in alone.iter().zip(&together) {
        assert!(
            max_diff(a, b) <= 1e-5,
            "batched differs by {}",
            max_diff(a, b)
        );
    }
    assert!(
        max_diff(&alone[0], &alone[1]) > 1e-3,
        "different rows, different chunks"
    );

    // The checkpoint carries its data shape (policy.json): it serves without its dataset.
    let moved = root.join("chunks-moved");
    std::fs::rename(&data, &moved).unwrap();
    let (mut child, addr) = serve(&run);
    // Plain HTTP: the health check, garbage, and a request head that never ends.
    let http = |bytes: &[u8]| -> String {
        let mut c = std::net::TcpStream::connect(&addr).unwrap();
        c.set_read_timeout(Some(std::time::Duration::from_secs(30)))
            .unwrap();
        let _ = c.write_all(bytes);
        let mut out = Vec::new();
        let _ = c.read_to_end(&mut out);
        String::from_utf8_lossy(&out).into_owned()
    };
    let health = http(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n");
    assert!(
        health.starts_with("HTTP/1.1 200") && health.ends_with("\r\n\r\nOK\n"),
        "{health}"
    );
    assert!(http(b"\x16\x03\x01garbage\r\n\r\n").starts_with("HTTP/1.1 400"));
    let endless: Vec<u8> = b"GET / HTTP/1.1\r\n"
        .iter()
        .copied()
        .chain(std::iter::repeat_n(b'x', 40_000))
        .collect();
    assert_eq!(http(&endless), "", "an endless head is dropped unanswered");

    // Three clients at once, each with its own row and seed: each gets its row's chunk.
    let answers: Vec<Vec<Vec<f32>>> = std::thread::scope(|scope| {
        let handles: Vec<_> = observations
            .iter()
            .enumerate()
            .map(|(i, obs)| {
                let addr = addr.clone();
                scope.spawn(move || {
                    let (mut ws, _) = tungstenite::connect(format!("ws://{addr}/")).unwrap();
                    let meta = match ws.read().unwrap() {
                        Message::Binary(b) => decode(&b).unwrap(),
                        other => panic!("metadata: {other:?}"),
                    };
                    assert_eq!(meta.get("action_horizon").and_then(Value::as_i64), Some(50));
                    assert_eq!(meta.get("checkpoint_step").and_then(Value::as_i64), Some(4));
                    let state: Vec<Value> = obs.state.iter().map(|&x| Value::F32(x)).collect();
                    let mut entries = vec![
                        ("observation/state", Value::Array(state)),
                        ("prompt", Value::Str(obs.prompt.clone())),
                        ("seed", Value::UInt(100 + i as u64)),
                    ];
                    let keys = ["observation/image", "observation/wrist_image"];
                    for (key, img) in keys.iter().zip(&obs.images) {
                        if let Some(CameraImage::Rgb(rgb)) = img {
                            entries.push((key, u8_array(rgb)));
                        }
                    }
                    let mut frame = Vec::new();
                    encode(&Value::map(entries), &mut frame);
                    ws.send(Message::binary(frame)).unwrap();
                    let reply = match ws.read().unwrap() {
                        Message::Binary(b) => decode(&b).unwrap(),
                        other => panic!("reply: {other:?}"),
                    };
                    let actions =
                        quovla_serve::numpy::NdArray::from_value(reply.get("actions").unwrap())
                            .unwrap();
                    assert_eq!(actions.shape, [50, 7]);
                    let flat = actions.to_f64();
                    ws.close(None).unwrap();
                    flat.chunks(7)
                        .map(|r| r.iter().map(|&x| x as f32).collect())
                        .collect()
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for (a, b) in alone.iter().zip(&answers) {
        assert!(
            max_diff(a, b) <= 1e-5,
            "served differs by {}",
            max_diff(a, b)
        );
    }

    // SIGTERM: an open client is closed with 1001 and the server exits 0.
    let (mut ws, _) = tungstenite::connect(format!("ws://{addr}/")).unwrap();
    ws.read().unwrap();
    let status = std::process::Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let close = loop {
        match ws.read() {
            Ok(Message::Close(frame)) => break frame,
            Ok(_) => continue,
            Err(e) => panic!("no close frame before {e}"),
        }
    };
    assert_eq!(
        close.map(|f| u16::from(f.code)),
        Some(1001),
        "closed as going away"
    );
    let exit = child.wait().unwrap();
    let mut log = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut log)
        .unwrap();
    assert!(exit.success(), "{exit:?}: {log}");
    assert!(log.contains("shut down; 3 requests (0 errors)"), "{log}");
}

#[test]
fn a_run_without_validation_trains_with_one_warning_and_cut_prompts_are_reported_once() {
    let scratch = TempDir::new("train-noval");
    let root = scratch.path();
    let chunked = chunks(root);
    let frames = root.join("frames");
    let all_train = root.join("all-train");
    quovla_ok(&[
        "chunk",
        &s(&frames),
        "--output",
        &s(&all_train),
        "--val-fraction",
        "0",
    ]);
    // No validation split: the run trains on everything and says validation is off.
    let cfg = config(root, &all_train, "nosplit", "");
    let out = quovla_ok(&["train", "--config", &s(&cfg), "--quiet"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.matches("no validation split").count(), 1, "{err}");
    assert!(
        root.join("nosplit/checkpoints/step-000004").is_dir(),
        "{err}"
    );

    // `[validation] every = 0` on a dataset that has a split; prompts cut to 8 tokens are
    // reported once, with the count and the longest prompt's length.
    let cfg = config(
        root,
        &chunked,
        "off",
        "prompt_format = \"plain\"\nmax_token_len = 8\n",
    );
    let text = std::fs::read_to_string(&cfg).unwrap();
    std::fs::write(&cfg, text.replace("every = 100", "every = 0")).unwrap();
    let out = quovla_ok(&["train", "--config", &s(&cfg), "--json"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.matches("validation is off").count(), 1, "{err}");
    assert_eq!(err.matches("prompts were cut").count(), 1, "{err}");
    let summary: serde_json::Value =
        serde_json::from_str(&String::from_utf8_lossy(&out.stdout)).unwrap();
    assert!(summary["validation"].is_null());
    assert_eq!(summary["validation_off"], "disabled");
    // 4 steps of batch 4, every fixture prompt is longer than 8 tokens.
    assert_eq!(summary["prompts_cut"], 16);
    let longest = summary["longest_prompt_tokens"].as_u64().unwrap();
    assert!(longest > 8);
    assert!(err.contains(&format!("the longest has {longest}")), "{err}");
}

/// The plan's CPU total from the summary JSON: weights + gradients + optimizer state of every
/// part, the activations at the batch, the loader and the baseline.
fn planned_total(plan: &serde_json::Value) -> f64 {
    let n = |v: &serde_json::Value| v.as_f64().unwrap();
    let parts: f64 = plan["parts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| n(&p["weight_bytes"]) + n(&p["grad_bytes"]) + n(&p["optimizer_bytes"]))
        .sum();
    let a = &plan["activations"];
    let b = n(&plan["batch_size"]);
    parts
        + n(&a["fixed_bytes"])
        + b * n(&a["per_sample_bytes"])
        + n(&plan["loader_bytes"])
        + n(&plan["baseline_bytes"])
}

#[test]
fn the_memory_plan_is_within_15_percent_of_the_measured_peak() {
    let scratch = TempDir::new("train-plan");
    let root = scratch.path();
    let data = chunks(root);
    // tiny at batch 4, and a mid-size footprint: batch 16 with 4-pixel patches (256 image
    // tokens per camera instead of 64), about 30× the activations; that one again with
    // activation checkpointing and with bf16 matrix products.
    let mut peaks = std::collections::BTreeMap::new();
    for (run, extra, batch) in [
        ("tiny", "", 4),
        ("mid", "patch_size = 4\n", 16),
        (
            "mid-checkpointed",
            "patch_size = 4\nactivation_checkpointing = true\n",
            16,
        ),
        ("mid-bf16", "patch_size = 4\nprecision = \"bf16\"\n", 16),
    ] {
        let cfg = config(root, &data, run, extra);
        let text = std::fs::read_to_string(&cfg).unwrap();
        std::fs::write(
            &cfg,
            text.replace("batch_size = 4", &format!("batch_size = {batch}")),
        )
        .unwrap();
        let out = quovla_ok(&["train", "--config", &s(&cfg), "--json", "--stop-at", "2"]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("memory plan: preset tiny"), "{err}");
        let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let planned = planned_total(&summary["plan"]);
        let measured = summary["peak_heap_bytes"].as_f64().unwrap();
        let off = (planned - measured).abs() / measured;
        eprintln!(
            "{run}: planned {planned:.0} B, measured peak {measured:.0} B ({:.1} %)",
            off * 100.0
        );
        assert!(
            off <= 0.15,
            "{run}: planned {planned} vs measured {measured}"
        );
        peaks.insert(run, measured);
        // `--plan` alone prints the same plan and trains nothing.
        let out = quovla_ok(&[
            "train",
            "--config",
            &s(&cfg),
            "--plan",
            "--gpu-memory",
            "80GiB",
        ]);
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(text.contains("fits 80.0 GiB: batch up to"), "{text}");
    }
    // Checkpointing: the same steps (losses bit for bit), a lower peak (observed 1823 → 967
    // MiB).
    let mid = step_losses(&root.join("mid"));
    assert_eq!(mid, step_losses(&root.join("mid-checkpointed")));
    assert_eq!(mid.len(), 2);
    let (plain, checkpointed) = (peaks["mid"], peaks["mid-checkpointed"]);
    eprintln!(
        "checkpointing: peak {:.1} → {:.1} MiB",
        plain / 1048576.0,
        checkpointed / 1048576.0
    );
    assert!(checkpointed < 0.6 * plain, "{checkpointed} vs {plain}");
    let cfg = config(root, &data, "bad", "");
    let out = quovla(&[
        "train",
        "--config",
        &s(&cfg),
        "--plan",
        "--gpu-memory",
        "lots",
    ]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--gpu-memory"));
}

#[test]
fn lora_trains_only_the_adapters_of_the_vlm_resumes_and_samples_merged() {
    let scratch = TempDir::new("train-lora");
    let root = scratch.path();
    let data = chunks(root);
    let extra = "[lora]\nrank = 4\n";
    // `config` writes its own tables after `extra`: put [lora] last.
    let with_lora = |run: &str| {
        let cfg = config(root, &data, run, "");
        let text = std::fs::read_to_string(&cfg).unwrap();
        std::fs::write(&cfg, format!("{text}{extra}")).unwrap();
        cfg
    };
    let straight = with_lora("straight");
    quovla_ok(&["train", "--config", &s(&straight), "--quiet"]);
    let (a, b) = (
        checkpoint_weights(&root.join("straight"), "step-000002"),
        checkpoint_weights(&root.join("straight"), "step-000004"),
    );
    let lm = "paligemma_with_expert.paligemma.model.language_model.layers.0";
    // tiny has 2 layers; the last one's q, o and MLP adapters feed nothing the actions see.
    let unreached = |name: &str| {
        name.contains(".language_model.layers.1.")
            && !name.contains(".k_proj.")
            && !name.contains(".v_proj.")
    };
    for name in a
        .keys()
        .filter(|k| k.starts_with("paligemma_with_expert.paligemma."))
    {
        let moved = !same_values(&a[name], &b[name]);
        let trains = name.contains(".lora_") && !unreached(name);
        assert_eq!(moved, trains, "{name}");
    }
    assert!(a.contains_key(&format!("{lm}.self_attn.q_proj.lora_B.weight")));
    assert!(!same_values(
        &a["action_in_proj.weight"],
        &b["action_in_proj.weight"]
    ));
    let split = with_lora("split");
    quovla_ok(&["train", "--config", &s(&split), "--quiet", "--stop-at", "2"]);
    quovla_ok(&["train", "--config", &s(&split), "--quiet", "--resume"]);
    assert_same_checkpoint(root, "straight", "split", "step-000004");
    // The optimizer keeps no moments for the frozen base.
    let opt = candle_core::safetensors::load(
        root.join("straight/checkpoints/step-000004/optimizer.safetensors"),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    assert!(opt.contains_key(&format!("m.{lm}.self_attn.q_proj.lora_A.weight")));
    assert!(!opt.contains_key(&format!("m.{lm}.self_attn.q_proj.weight")));
    // Sampling loads the checkpoint with the adapters merged into the weights.
    let out = quovla_ok(&[
        "sample",
        "--checkpoint",
        &s(&root.join("straight")),
        "--dataset",
        &s(&data),
        "--json",
    ]);
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(doc["mse"].as_f64().unwrap().is_finite());
}

/// bf16 matrix products track the f32 run of the same config (same batches, same noise)
/// over 200 steps.
#[test]
fn a_bf16_run_tracks_the_f32_run_over_200_steps() {
    let scratch = TempDir::new("train-bf16");
    let root = scratch.path();
    let data = chunks(root);
    let long = |run: &str, extra: &str| {
        let cfg = config(root, &data, run, extra);
        let text = std::fs::read_to_string(&cfg).unwrap();
        let text = text
            .replace("steps = 4\n", "steps = 200\n")
            .replace("decay_steps = 4", "decay_steps = 200")
            .replace("[checkpoint]\nevery = 2", "[checkpoint]\nevery = 200")
            .replace("[validation]\nevery = 100", "[validation]\nevery = 0");
        std::fs::write(&cfg, text).unwrap();
        quovla_ok(&["train", "--config", &s(&cfg), "--quiet"]);
        step_losses(&root.join(run))
            .into_iter()
            .map(|(_, loss)| loss)
            .collect::<Vec<f64>>()
    };
    let f32_losses = long("f32", "");
    let bf16_losses = long("bf16", "precision = \"bf16\"\n");
    assert_eq!(f32_losses.len(), 200);
    assert_eq!(bf16_losses.len(), 200);
    assert_ne!(f32_losses, bf16_losses, "bf16 changed nothing");
    // Over windows of 20 steps: one batch of 4 is noisy, and two runs whose weights drift
    // apart by rounding see different losses on the same batch (observed: a single step up
    // to 74 % apart, printed, not bounded).
    let step_off = f32_losses
        .iter()
        .zip(&bf16_losses)
        .map(|(a, b)| (a - b).abs() / a.abs())
        .fold(0f64, f64::max);
    let windows: Vec<f64> = f32_losses
        .chunks(20)
        .zip(bf16_losses.chunks(20))
        .map(|(a, b)| {
            let (a, b): (f64, f64) = (a.iter().sum(), b.iter().sum());
            (a - b).abs() / a.abs()
        })
        .collect();
    let worst_window = windows.iter().copied().fold(0f64, f64::max);
    let last_window = windows[windows.len() - 1];
    let learned = |l: &[f64]| l[..20].iter().sum::<f64>() / l[180..].iter().sum::<f64>();
    eprintln!(
        "bf16 vs f32 over 200 steps: 20-step means {:.2} % apart at worst, {:.2} % over the last 20; worst single step {:.2} %; loss fell {:.2}× (f32) and {:.2}× (bf16)",
        worst_window * 100.0,
        last_window * 100.0,
        step_off * 100.0,
        learned(&f32_losses),
        learned(&bf16_losses)
    );
    // Observed: 7.4 % at worst (steps 61–80), ≈ 3 % over the last 20; 5.2× and 5.0×.
    assert!(
        worst_window <= 0.10,
        "20-step means differ by {worst_window}"
    );
    assert!(
        last_window <= 0.05,
        "the last 20 steps differ by {last_window}"
    );
    assert!(learned(&f32_losses) > 3.0, "the f32 run did not learn");
    assert!(learned(&bf16_losses) > 3.0, "the bf16 run did not learn");
}
