"""Helpers of the video peer tests (tests/video/README.md).

* The quovla binary is $QUOVLA_BIN, default target/debug/quovla under the repository root (a
  relative $QUOVLA_BIN is taken relative to the repository root). Missing, the tests that need it
  skip, except under CI (env CI set and not "0"/"false"), where they fail: CI must have built it.
* LeRobot 0.4.4 is the peer: it writes the video datasets quovla must read, and it reads the ones
  quovla writes. PyAV (what LeRobot's "pyav" backend decodes with) is the independent decoder.
* Every measured number (PSNR, frame counts) is collected in MEASURED and printed in pytest's
  terminal summary, so `pytest -q` shows them too.
"""

from __future__ import annotations

import io
import json
import os
import re
import subprocess
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
FIXTURES = REPO / "fixtures"

# What the LeRobot-written datasets hold: 3 episodes of different lengths, 64x64, 10 fps.
H = W = 64
FPS = 10
LENGTHS = (7, 12, 5)
CAM = "observation.images.cam"

MEASURED: list[str] = []


def measured(line: str) -> None:
    print(line)
    MEASURED.append(line)


def ci() -> bool:
    return os.environ.get("CI", "").lower() not in ("", "0", "false", "no")


# ---------------------------------------------------------------- the binary


def _bin_path() -> Path:
    raw = Path(os.environ.get("QUOVLA_BIN", "target/debug/quovla"))
    return raw if raw.is_absolute() else REPO / raw


class Quovla:
    def __init__(self) -> None:
        self.path = _bin_path()

    def require(self) -> None:
        if self.path.is_file() and os.access(self.path, os.X_OK):
            return
        msg = f"quovla binary not found at {self.path} (set QUOVLA_BIN, or build it: cargo test --workspace --no-run)"
        if ci():
            pytest.fail(msg + " -- CI is set, so this is an error, not a skip", pytrace=False)
        pytest.skip(msg)

    def run(self, *args, timeout: float = 600.0, check: bool = True) -> subprocess.CompletedProcess:
        self.require()
        cmd = [str(self.path), *map(str, args)]
        proc = subprocess.run(cmd, capture_output=True, timeout=timeout, check=False)
        if check and proc.returncode != 0:
            pytest.fail(f"`{' '.join(cmd)}` exited {proc.returncode}\nstderr:\n"
                        f"{proc.stderr.decode(errors='replace')[-4000:]}\nstdout (tail):\n"
                        f"{proc.stdout.decode(errors='replace')[-2000:]}", pytrace=False)
        return proc

    def validate(self, dataset: Path) -> tuple[subprocess.CompletedProcess, dict | None]:
        """`validate --deep --json`; the parsed report, or None when stdout is not one JSON object."""
        proc = self.run("validate", "--deep", "--json", dataset, check=False)
        try:
            report = json.loads(proc.stdout.decode())
        except ValueError:
            report = None
        return proc, report


def error_findings(report: dict) -> list[dict]:
    return [f for f in report.get("findings", []) if f.get("severity") == "error"]


def assert_no_panic(proc: subprocess.CompletedProcess, what: str) -> None:
    err = proc.stderr.decode(errors="replace")
    assert proc.returncode >= 0, f"{what}: killed by signal {-proc.returncode}\n{err[-3000:]}"
    assert proc.returncode not in (101, 134), f"{what}: exit {proc.returncode} (a Rust panic/abort)\n{err[-3000:]}"
    assert "panicked" not in err, f"{what}: panicked\n{err[-3000:]}"


def assert_validates(quovla: Quovla, dataset: Path, video_keys: list[str]) -> dict:
    """`validate --deep --json` passes with no error finding, and did decode the videos."""
    proc, report = quovla.validate(dataset)
    assert_no_panic(proc, "validate")
    out = proc.stdout.decode(errors="replace")
    assert report is not None, f"validate --json printed no JSON object:\n{out[:3000]}"
    errs = error_findings(report)
    assert proc.returncode == 0 and not errs and report.get("errors") == 0, (
        f"validate --deep exited {proc.returncode} with errors: {json.dumps(errs, indent=1)[:4000]}\n"
        f"stderr: {proc.stderr.decode(errors='replace')[-2000:]}")
    # --deep must decode the video frames, not pass them over.
    skipped = [f for f in report.get("findings", [])
               if f.get("feature") in video_keys and re.search(r"not (checked|decoded)", f.get("message", ""))]
    assert not skipped, f"validate --deep did not decode the videos: {skipped}"
    return report


# ---------------------------------------------------------------- images and video


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR in dB of two uint8 images (capped at 99 dB for identical ones)."""
    assert a.shape == b.shape, f"shapes {a.shape} vs {b.shape}"
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return 99.0 if mse == 0 else min(99.0, 10.0 * np.log10(255.0 ** 2 / mse))


def png_rgb(data: bytes) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("RGB"))


def unit_rgb(data: bytes) -> np.ndarray:
    """A quovla chunk dataset's video frame unit (crates/video/src/frame_unit.rs: `QVF1`, codec,
    width, height, target rank, codec configuration, samples) decoded by FFmpeg through PyAV
    (h264 / libdav1d with the avcC / av1C record as extradata), not by quovla: the frame at the
    unit's target rank, RGB uint8 HxWx3 (PyAV's to_rgb conversion, as LeRobot's pyav backend)."""
    import struct

    import av

    assert data[:4] == b"QVF1", f"not a frame unit: {data[:8]!r}"
    codec, width, height, rank, config_len = struct.unpack(">BHHHI", data[4:15])
    pos = 15
    config = data[pos:pos + config_len]
    pos += config_len
    (n,) = struct.unpack(">H", data[pos:pos + 2])
    pos += 2
    samples = []
    for _ in range(n):
        (size,) = struct.unpack(">I", data[pos:pos + 4])
        samples.append(data[pos + 4:pos + 4 + size])
        pos += 4 + size
    assert pos == len(data), "bytes after the unit's last sample"
    ctx = av.CodecContext.create({0: "libdav1d", 1: "h264"}[codec], "r")
    ctx.extradata = config
    frames = []
    for sample in samples:
        frames.extend(ctx.decode(av.Packet(sample)))
    frames.extend(ctx.decode(None))
    assert len(frames) == n, f"{n} samples gave {len(frames)} frames"
    rgb = frames[rank].to_ndarray(format="rgb24")
    assert rgb.shape == (height, width, 3), f"{rgb.shape} vs {width}x{height}"
    return rgb


def tensor_rgb(t) -> np.ndarray:
    """A LeRobot camera tensor (float32 CxHxW in [0,1]) as uint8 HxWxC."""
    return np.clip(np.rint(t.permute(1, 2, 0).numpy().astype(np.float64) * 255.0), 0, 255).astype(np.uint8)


def decode_mp4(path: Path) -> tuple[list[float], list[np.ndarray], str]:
    """Every frame of the file's video stream with PyAV, as LeRobot's pyav backend converts
    them (frame.to_rgb()): presentation times in s, RGB uint8 HxWx3, the codec's name."""
    import av

    times, frames = [], []
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        name = stream.codec_context.codec.canonical_name  # "av1" (decoded by libdav1d) or "h264"
        for frame in container.decode(stream):
            times.append(float(frame.pts * frame.time_base))
            frames.append(frame.to_rgb().to_ndarray())
    order = np.argsort(times, kind="stable")
    return [times[i] for i in order], [frames[i] for i in order], name


def nearest(times: list[float], t: float) -> tuple[int, float]:
    d = np.abs(np.asarray(times) - t)
    k = int(np.argmin(d))
    return k, float(d[k])


# ---------------------------------------------------------------- LeRobot-written datasets


def source_frame(ep: int, i: int) -> np.ndarray:
    """A smooth synthetic 64x64 RGB frame: colour gradients and a soft moving blob."""
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    cx = 14 + 3.0 * i + 2 * ep
    cy = 20 + 2.0 * i + 4 * ep
    blob = 90.0 * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * 7.0 ** 2))
    r = 40 + 150 * x / (W - 1) + 15 * ep + blob
    g = 30 + 160 * y / (H - 1) + 0.6 * blob
    b = 80 + 8 * i + 60 * np.sin(np.pi * (x + y) / (W + H - 2)) - 0.5 * blob
    return np.clip(np.rint(np.stack([r, g, b], -1)), 0, 255).astype(np.uint8)


def make_lerobot_video_dataset(root: Path, vcodec: str | None) -> Path:
    """LeRobot 0.4.4 writes it: create(use_videos=True), add_frame, save_episode, finalize."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        CAM: {"dtype": "video", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
        # Numeric shapes must be tuples: add_frame compares value.shape to them directly.
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["s0", "s1"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["a0", "a1"]},
    }
    kwargs = {} if vcodec is None else {"vcodec": vcodec}
    ds = LeRobotDataset.create(repo_id="local/vid", root=root, fps=FPS, features=features, use_videos=True, **kwargs)
    for ep, n in enumerate(LENGTHS):
        for i in range(n):
            ds.add_frame({
                CAM: source_frame(ep, i),
                "observation.state": np.array([ep, i + 0.5 * np.sin(i)], dtype=np.float32),
                "action": np.array([0.1 * i, -0.1 * i + 0.05 * ep], dtype=np.float32),
                "task": f"task {ep % 2}",
            })
        ds.save_episode()
    ds.finalize()
    return root


def read_episodes(root: Path):
    import pandas as pd

    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    assert files, f"no episodes parquet under {root}/meta/episodes"
    return pd.concat([pd.read_parquet(f) for f in files]).sort_values("episode_index").reset_index(drop=True)


def read_data(root: Path, columns=None):
    import pandas as pd

    files = sorted((root / "data").glob("**/*.parquet"))
    assert files, f"no data parquet under {root}/data"
    return pd.concat([pd.read_parquet(f, columns=columns) for f in files]).reset_index(drop=True)


def video_file(root: Path, info: dict, key: str, chunk: int, file: int) -> Path:
    return root / info["video_path"].format(video_key=key, chunk_index=int(chunk), file_index=int(file))
