"""`quovla serve` against the real openpi-client (PyPI), run from a venv of its own.

A tiny checkpoint is trained on the fixtures (convert -> chunk -> train, a few steps), served
on a free port, and driven by tests/serve/openpi_driver.py under the openpi venv's Python
($QUOVLA_OPENPI_PYTHON, default .venv-openpi/bin/python; `make openpi-venv` builds it). The
observation is one validation row of the chunk dataset: its camera bytes decoded by Pillow,
its state un-normalized from the frame dataset, so the server does the resizing,
normalization and tokenization itself, and its answer must equal `quovla sample` on the same
row and seed.
"""

from __future__ import annotations

import io
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image

from conftest import REPO
import peerlib

DRIVER = REPO / "tests" / "serve" / "openpi_driver.py"
TRAIN_STEPS = 3
LIMIT_MIB = 1


def openpi_python() -> Path:
    raw = os.environ.get("QUOVLA_OPENPI_PYTHON", ".venv-openpi/bin/python")
    p = Path(raw)
    p = p if p.is_absolute() else REPO / p
    if not p.exists():
        msg = f"the openpi-client venv is missing ({p}; build it with `make openpi-venv`)"
        if peerlib.env_flag("CI"):
            pytest.fail(msg + " -- CI is set, so this is an error, not a skip", pytrace=False)
        pytest.skip(msg)
    return p


TRAIN_TOML = """\
dataset = {chunks!r}
output = {run!r}
preset = "tiny"
steps = {steps}
batch_size = 4
seed = 1
log_every = 1
prompt_format = "plain"
state_cond = true
max_token_len = 32
patch_size = 16
zero_action_padding = true
sample_steps = 4
[optimizer]
lr = 1e-3
[schedule]
warmup_steps = 1
decay_steps = {steps}
decay_lr = 1e-4
[checkpoint]
every = {steps}
keep = 1
[validation]
every = {steps}
batches = 1
"""


@pytest.fixture(scope="module")
def trained(quovla, tmp_path_factory):
    """(frame dataset, chunk dataset, run folder) of a few tiny training steps."""
    root = tmp_path_factory.mktemp("serve")
    dataset, chunks, run = root / "dataset", root / "chunks", root / "run"
    # Both cameras stored as PNG: Pillow and quovla then decode the same pixels (two JPEG
    # decoders may differ by a level here and there, which is a different observation).
    convert = (REPO / "fixtures" / "convert.toml").read_text().replace('format = "jpeg"\nquality = 90', 'format = "png"')
    assert 'format = "jpeg"' not in convert
    (root / "convert.toml").write_text(convert)
    quovla.run("convert", "--config", str(root / "convert.toml"), "--output", str(dataset),
               str(REPO / "fixtures"), timeout=600)
    quovla.run("chunk", str(dataset), "--output", str(chunks), timeout=600)
    config = root / "train.toml"
    config.write_text(TRAIN_TOML.format(chunks=str(chunks), run=str(run), steps=TRAIN_STEPS))
    quovla.run("train", "--config", str(config), timeout=1800)
    return dataset, chunks, run


class Served:
    def __init__(self, proc: subprocess.Popen, url: str, log: Path):
        self.proc, self.url, self.log = proc, url, log


def start_server(quovla, run: Path, *extra: str, stats_every: int = 0) -> Served:
    quovla.require()
    # The log goes to a file: a pipe nobody reads fills up and blocks the server's logging.
    log = Path(tempfile.mkstemp(prefix="quovla-serve-", suffix=".log")[1])
    proc = subprocess.Popen(
        [str(quovla.path), "serve", "--checkpoint", str(run), "--port", "0", "--stats-every", str(stats_every),
         "--max-message-mib", str(LIMIT_MIB), *extra],
        stdout=subprocess.PIPE, stderr=log.open("wb"),
    )
    line = proc.stdout.readline().decode()
    m = re.match(r"listening on (ws://[\d.]+:\d+)", line)
    if not m:
        proc.kill()
        proc.wait()
        err = log.read_text(errors="replace")[-3000:]
        pytest.fail(f"quovla serve did not start: {line!r}\n{err}", pytrace=False)
    return Served(proc, m.group(1), log)


def stop_server(served: Served) -> tuple[int, str]:
    served.proc.send_signal(signal.SIGTERM)
    try:
        code = served.proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        served.proc.kill()
        served.proc.wait()
        pytest.fail("quovla serve did not exit within 60 s of SIGTERM:\n"
                    + served.log.read_text(errors="replace")[-3000:], pytrace=False)
    text = served.log.read_text(errors="replace")
    served.log.unlink()
    return code, text


@pytest.fixture(scope="module")
def server(quovla, trained):
    served = start_server(quovla, trained[2])
    yield served
    if served.proc.poll() is None:
        code, log = stop_server(served)
        assert code == 0, log[-3000:]


def validation_row(dataset: Path, chunks: Path) -> dict:
    """The first validation row: decoded camera images, the raw state, prompt, episode, frame."""
    table = pq.read_table(sorted((chunks / "data" / "validation").glob("*.parquet"))[0])
    row = table.slice(0, 1).to_pylist()[0]
    cams = {k.removeprefix("observation.images."): v for k, v in row.items() if k.startswith("observation.images.")}
    ep, fr = int(row["episode_index"]), int(row["frame_index"])
    frames = pq.read_table(sorted((dataset / "data").rglob("*.parquet"))[0]).to_pylist()
    hit = [r for r in frames if int(r["episode_index"]) == ep and int(r["frame_index"]) == fr]
    assert len(hit) == 1, (ep, fr)
    images = {name: np.asarray(Image.open(io.BytesIO(cell["bytes"])).convert("RGB")) for name, cell in cams.items()}
    return {"images": images, "state": np.asarray(hit[0]["observation.state"], np.float32),
            "episode": ep, "frame": fr, "prompt": row["prompt"]}


def write_spec(tmp_path: Path, row: dict, prompt: str, seed: int) -> Path:
    arrays = {"observation/state": row["state"]}
    for name, img in row["images"].items():
        key = "observation/wrist_image" if "wrist" in name else "observation/image"
        arrays[key] = img
    np.savez(tmp_path / "obs.npz", **arrays)
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"arrays": str(tmp_path / "obs.npz"), "prompt": prompt, "seed": seed}))
    return spec


def drive(scenario: str, url: str, spec: Path, out: Path, *extra: str, timeout: float = 900) -> dict:
    proc = subprocess.run([str(openpi_python()), str(DRIVER), scenario, "--url", url, "--spec", str(spec),
                           "--out", str(out), *extra], capture_output=True, timeout=timeout, check=False)
    if proc.returncode != 0:
        pytest.fail(f"openpi driver {scenario} exited {proc.returncode}:\n{proc.stderr.decode()[-4000:]}",
                    pytrace=False)
    return json.loads(out.read_text())


@pytest.fixture(scope="module")
def spec_and_sample(quovla, trained, tmp_path_factory):
    dataset, chunks, run = trained
    row = validation_row(dataset, chunks)
    seed = 11
    sample = json.loads(quovla.run("sample", "--checkpoint", str(run), "--dataset", str(chunks), "--episode",
                                   str(row["episode"]), "--frame", str(row["frame"]), "--seed", str(seed),
                                   "--json", timeout=600).stdout)
    spec = write_spec(tmp_path_factory.mktemp("spec"), row, sample["prompt"], seed)
    return spec, sample


def test_openpi_client_gets_what_quovla_sample_gives(server, spec_and_sample, tmp_path):
    spec, sample = spec_and_sample
    out = drive("infer", server.url, spec, tmp_path / "infer.json")
    meta = out["metadata"]
    expected = np.asarray(sample["actions"], np.float32)
    horizon, dim = expected.shape
    assert meta["action_horizon"] == horizon and meta["action_dim"] == dim, meta
    assert meta["checkpoint_step"] == TRAIN_STEPS
    assert meta["observation_keys"]["images"] == {"main": "observation/image", "wrist": "observation/wrist_image"}
    assert out["actions_shape"] == [horizon, dim] and out["actions_dtype"] == "float32"
    got = np.asarray(out["actions"], np.float32)
    assert np.max(np.abs(got - expected)) <= 1e-5, np.max(np.abs(got - expected))
    for name, actions in out["variants"].items():
        diff = np.max(np.abs(np.asarray(actions, np.float32) - expected))
        assert diff <= 1e-5, (name, diff)
    assert out["policy_timing"]["infer_ms"] > 0
    assert "prev_total_ms" not in out["server_timing_first"]
    second = out["server_timing_second"]
    assert second["prev_total_ms"] >= second["infer_ms"] * 0 and second["infer_ms"] > 0
    steps = np.asarray(out["broker_steps"], np.float32)
    assert steps.shape == (horizon + 1, dim)
    assert np.max(np.abs(steps[:horizon] - expected)) <= 1e-5
    # After the horizon the broker asks again: same observation and seed, the same chunk.
    assert np.max(np.abs(steps[horizon] - expected[0])) <= 1e-5


def test_action_horizon_flag_cuts_the_chunk(quovla, trained, spec_and_sample, tmp_path):
    spec, sample = spec_and_sample
    served = start_server(quovla, trained[2], "--action-horizon", "5")
    try:
        out = drive("infer", served.url, spec, tmp_path / "infer.json")
    finally:
        code, log = stop_server(served)
    assert code == 0, log
    assert out["metadata"]["action_horizon"] == 5
    got = np.asarray(out["actions"], np.float32)
    assert got.shape == (5, len(sample["actions"][0]))
    assert np.max(np.abs(got - np.asarray(sample["actions"][:5], np.float32))) <= 1e-5
    assert len(out["broker_steps"]) == 6


def test_bad_input_gets_a_clear_error_and_the_others_keep_going(server, spec_and_sample, tmp_path):
    spec, _ = spec_and_sample
    out = drive("hostile", server.url, spec, tmp_path / "hostile.json", "--limit-bytes", str(LIMIT_MIB << 20))
    cases = out["cases"]
    expect = {
        "missing_key": "observation key \"observation/state\": missing",
        "wrong_dtype": "expected a uint8 or float image, got dtype <i4",
        "wrong_image_shape": "expected an image of shape HxWx3 or 3xHxW, got shape [64, 64, 2]",
        "nan_state": "value 0 is not finite",
        "wrong_state_length": "3 state values, the policy takes 7",
        "prompt_not_a_string": "observation key \"prompt\": expected a string, got an integer",
        "not_a_map": "the observation must be a map",
        "garbage_bytes": "msgpack:",
        "truncated_msgpack": "msgpack: the frame ends inside a value",
        "text_frame": "expected a binary frame",
        "over_the_size_limit": "over the server's limit",
    }
    for name, needle in expect.items():
        case = cases[name]
        assert case["text"] is not None and needle in case["text"], (name, case)
        assert case["close_code"] == 1011, (name, case)
    assert all(out["witness_ok"]), out["witness_ok"]
    assert out["witness_after_mid_request_closes"]
    assert out["storm_opened"] == 50 and not out["storm_errors"], out["storm_errors"][:3]
    assert out["witness_after_storm"] and out["late_client_ok"]
    assert server.proc.poll() is None, "the server died"


def test_healthz_stats_and_plain_http(server):
    import urllib.request
    import urllib.error

    base = server.url.replace("ws://", "http://")
    with urllib.request.urlopen(base + "/healthz", timeout=10) as r:
        assert r.status == 200 and r.read() == b"OK\n"
    with urllib.request.urlopen(base + "/stats", timeout=10) as r:
        stats = json.loads(r.read())
    assert stats["requests"] >= 0 and "server_ms" in stats
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(base + "/", timeout=10)
    assert e.value.code == 426


def test_memory_stays_flat_and_shutdown_is_clean(quovla, trained, spec_and_sample, tmp_path):
    spec, _ = spec_and_sample
    # `make test` runs 2,000 on the debug binary (about 5 minutes); 10,000 by hand.
    requests = int(os.environ.get("QUOVLA_SERVE_SOAK", "10000"))
    served = start_server(quovla, trained[2], stats_every=1)
    try:
        out = drive("soak", served.url, spec, tmp_path / "soak.json", "--requests", str(requests),
                    "--rss-pid", str(served.proc.pid), timeout=3600)
    finally:
        code, log = stop_server(served)
    assert code == 0, log[-3000:]
    assert "shut down;" in log and f"{requests} requests" in log, log[-2000:]
    assert "panicked" not in log
    rss = out["rss"]
    print(f"serve soak: {requests} requests, RSS {rss}", file=sys.stderr)
    # From a tenth of the run (allocator and caches warm) to the end. A leak grows with the
    # requests; glibc may add an arena once (one working set, about 8 MiB), which is bounded.
    warm = next(r for r in rss if r["request"] > requests // 10)["rss_kib"]
    growth_mib = (rss[-1]["rss_kib"] - warm) / 1024
    assert growth_mib < 16, rss
