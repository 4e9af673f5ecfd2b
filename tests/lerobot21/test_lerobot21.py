"""quovla's LeRobot v2.1 output (`export --lerobot-version 2.1`, `convert --lerobot-version 2.1`)
read by LeRobot 0.3.3, the last release that reads v2.1 (what openpi's training code pins)."""

from __future__ import annotations

import io
import json
import os
import subprocess
from pathlib import Path

import av
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from PIL import Image

from conftest import REPO, require, run, video_config


def v30_table(root: Path):
    import pyarrow as pa

    return pa.concat_tables([pq.read_table(p) for p in sorted((root / "data").rglob("*.parquet"))])


def lerobot(root: Path, **kw):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    os.environ.setdefault("HF_DATASETS_CACHE", str(root.parent / "hf-cache"))
    return LeRobotDataset("local/quovla", root=root, video_backend="pyav", **kw)


def decode_all(path: Path) -> list[np.ndarray]:
    with av.open(str(path)) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]


@pytest.mark.parametrize("name", ["images", "video"])
def test_lerobot_033_loads_every_item(datasets_, name):
    v30, v21 = datasets_[name]
    ds = lerobot(v21)
    src = v30_table(v30).to_pydict()
    info = json.loads((v21 / "meta" / "info.json").read_text())
    assert len(ds) == info["total_frames"] == len(src["index"])
    assert ds.num_episodes == info["total_episodes"]
    cams = [k for k, f in info["features"].items() if f["dtype"] in ("image", "video")]
    videos = {}
    for i in range(len(ds)):
        item = ds[i]
        for key in ("index", "episode_index", "frame_index", "task_index"):
            assert int(item[key]) == src[key][i], (i, key)
        assert float(item["timestamp"]) == pytest.approx(src["timestamp"][i], abs=1e-6)
        for key in ("observation.state", "action"):
            assert np.array_equal(item[key].numpy(), np.asarray(src[key][i], np.float32)), (i, key)
        tasks = [json.loads(line) for line in (v21 / "meta" / "tasks.jsonl").read_text().splitlines()]
        assert item["task"] == tasks[src["task_index"][i]]["task"]
        for cam in cams:
            img = item[cam]
            assert img.dtype == torch.float32 and img.shape == (3, 64, 64), (cam, img.shape)
            if info["features"][cam]["dtype"] == "image":
                want = np.asarray(Image.open(io.BytesIO(src[cam][i]["bytes"])).convert("RGB"))
            else:
                # The v3.0 file's frames decoded by PyAV: the v2.1 file holds the same samples.
                ep = src["episode_index"][i]
                if ep not in videos:
                    meta = pq.read_table(next((v30 / "meta" / "episodes").rglob("*.parquet"))).to_pydict()
                    row = meta["episode_index"].index(ep)
                    path = v30 / "videos" / cam / f"chunk-{meta[f'videos/{cam}/chunk_index'][row]:03d}" / f"file-{meta[f'videos/{cam}/file_index'][row]:03d}.mp4"
                    first = round(meta[f"videos/{cam}/from_timestamp"][row] * info["fps"])
                    videos[ep] = decode_all(path)[first : first + meta["length"][row]]
                want = videos[ep][src["frame_index"][i]]
            got = (img.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
            assert np.array_equal(got, want), (i, cam)
    # Stats: LeRobot aggregates episodes_stats.jsonl itself; image stats are (3, 1, 1).
    for cam in cams:
        for stat in ("min", "max", "mean", "std"):
            assert ds.meta.stats[cam][stat].shape == (3, 1, 1)
    for key in ("observation.state", "action"):
        vals = np.asarray(src[key], np.float64)
        assert np.allclose(ds.meta.stats[key]["mean"], vals.mean(0), atol=1e-6)
        assert np.allclose(ds.meta.stats[key]["std"], vals.std(0), atol=1e-6)
        assert np.array_equal(ds.meta.stats[key]["min"], vals.min(0))
    assert int(ds.meta.stats["index"]["count"][0]) == len(ds)
    # An episode subset (per-episode files and their stats).
    sub = lerobot(v21, episodes=[1, 3])
    assert len(sub) == sum(json.loads(l)["length"] for l in (v21 / "meta" / "episodes.jsonl").read_text().splitlines()[1:4:2])


def test_layout_and_info_keys_match_lerobot_033(datasets_):
    _, v21 = datasets_["video"]
    info = json.loads((v21 / "meta" / "info.json").read_text())
    assert list(info) == ["codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks",
                          "total_videos", "total_chunks", "chunks_size", "fps", "splits", "data_path",
                          "video_path", "features"]
    from lerobot.datasets.utils import DEFAULT_PARQUET_PATH, DEFAULT_VIDEO_PATH

    assert info["data_path"] == DEFAULT_PARQUET_PATH and info["video_path"] == DEFAULT_VIDEO_PATH
    assert info["total_videos"] == info["total_episodes"] and info["total_chunks"] == 1
    n = info["total_episodes"]
    assert sorted(p.name for p in (v21 / "data" / "chunk-000").iterdir()) == [f"episode_{i:06d}.parquet" for i in range(n)]
    vids = v21 / "videos" / "chunk-000" / "observation.images.main"
    assert sorted(p.name for p in vids.iterdir()) == [f"episode_{i:06d}.mp4" for i in range(n)]
    # Each episode's MP4 starts at t = 0 with one frame per row.
    eps = [json.loads(l) for l in (v21 / "meta" / "episodes.jsonl").read_text().splitlines()]
    with av.open(str(vids / "episode_000002.mp4")) as c:
        pts = [float(f.time) for f in c.decode(video=0)]
    assert pts[0] == 0.0 and len(pts) == eps[2]["length"]
    # The data files carry datasets 3.x's feature metadata (Sequence, Image).
    meta = json.loads(pq.read_schema(v21 / "data" / "chunk-000" / "episode_000000.parquet").metadata[b"huggingface"])
    assert meta["info"]["features"]["action"]["_type"] == "Sequence"
    stats = [json.loads(l) for l in (v21 / "meta" / "episodes_stats.jsonl").read_text().splitlines()]
    assert [s["episode_index"] for s in stats] == list(range(n))
    assert list(stats[0]["stats"]["action"]) == ["min", "max", "mean", "std", "count"]
    assert list(stats[0]["stats"]) == [k for k in info["features"] if info["features"][k]["dtype"] != "string"]


def test_convert_lerobot_version_21_equals_export(datasets_, tmp_path):
    v30, v21 = datasets_["images"]
    out = tmp_path / "direct"
    r = run("convert", "--config", REPO / "fixtures" / "convert.toml", "--output", out, "--lerobot-version", "2.1", "--quiet", REPO / "fixtures")
    assert r.returncode == 0, r.stderr
    files = lambda root: {p.relative_to(root): p.read_bytes() for p in root.rglob("*") if p.is_file()}
    assert files(out) == files(v21)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "staging folder left behind"
    r = run("convert", "--config", REPO / "fixtures" / "convert.toml", "--output", tmp_path / "x", "--lerobot-version", "2.0", REPO / "fixtures")
    assert r.returncode == 2 and "2.1" in r.stderr


def test_validate_accepts_and_finds_damage(datasets_, copy_of):
    _, v21 = datasets_["video"]
    r = run("validate", v21, "--json")
    assert r.returncode == 0, r.stdout
    bad = copy_of(v21)
    (bad / "data" / "chunk-000" / "episode_000003.parquet").unlink()
    data = bad / "data" / "chunk-000" / "episode_000004.parquet"
    data.write_bytes(data.read_bytes()[:200])
    (bad / "videos" / "chunk-000" / "observation.images.main" / "episode_000005.mp4").unlink()
    r = run("validate", bad, "--json")
    assert r.returncode == 1
    msgs = [f["message"] for f in json.loads(r.stdout)["findings"]]
    assert any("episode_000003.parquet" in m and "missing" in m for m in msgs), msgs
    assert any("episode_000004.parquet" in m for m in msgs), msgs
    assert any("episode_000005.mp4" in m for m in msgs), msgs


def test_lerobot_044_converts_it_back_to_our_v30(datasets_, copy_of, tmp_path):
    """LeRobot 0.4.4's own v2.1 -> v3.0 converter (offline, local root) on our v2.1 output gives
    the rows, episodes and tasks of our v3.0 dataset."""
    py = REPO / ".venv-pi05" / "bin" / "python"
    require(py.is_file(), f"no PI05 venv at {py} (make pi05-venv)")
    for name in ("images", "video"):
        v30, v21 = datasets_[name]
        parent = tmp_path / name
        parent.mkdir()
        root = parent / "ds"
        import shutil

        shutil.copytree(v21, root)
        code = (
            "from lerobot.datasets.v30.convert_dataset_v21_to_v30 import convert_dataset\n"
            f"convert_dataset(repo_id='ds', root={str(parent)!r}, push_to_hub=False, force_conversion=True)\n"
        )
        # The converter imports jsonlines, which the PI05 venv lacks: this venv's copy (pure
        # Python) on its path, alone, so lerobot 0.4.4 stays the one imported.
        import jsonlines

        extra = tmp_path / "pythonpath"
        if not extra.exists():
            extra.mkdir()
            (extra / "jsonlines").symlink_to(Path(jsonlines.__file__).parent)
        env = dict(os.environ, HF_HUB_OFFLINE="1", HF_DATASETS_CACHE=str(tmp_path / "cache"), PYTHONPATH=str(extra))
        r = subprocess.run([str(py), "-c", code], capture_output=True, text=True, env=env, timeout=900)
        assert r.returncode == 0, r.stderr[-3000:]
        back, ours = v30_table(root), v30_table(v30)
        assert back.column_names == ours.column_names
        for col in ours.column_names:
            assert back.column(col).to_pylist() == ours.column(col).to_pylist(), col
        eb = pq.read_table(next((root / "meta" / "episodes").rglob("*.parquet"))).to_pydict()
        eo = pq.read_table(next((v30 / "meta" / "episodes").rglob("*.parquet"))).to_pydict()
        for col in ("episode_index", "tasks", "length", "dataset_from_index", "dataset_to_index"):
            assert eb[col] == eo[col], col
        assert pq.read_table(root / "meta" / "tasks.parquet").to_pydict()["task_index"] == pq.read_table(v30 / "meta" / "tasks.parquet").to_pydict()["task_index"]
        # And quovla reads LeRobot's conversion back: its stats.json has no quantiles (v2.1 has
        # none; LeRobot's augment_dataset_quantile_stats adds them), which validate reports as
        # a warning, and `quovla stats` writes them.
        r = run("validate", root)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "has no q01/" in r.stdout, r.stdout
        r = run("stats", root)
        assert r.returncode == 0, r.stderr
        r = run("validate", root)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "has no q01/" not in r.stdout, r.stdout
