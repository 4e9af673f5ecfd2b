"""quovla's video cameras against LeRobot 0.4.4 (tests/video/README.md).

1. quovla -> LeRobot: the bundled fixtures converted with both cameras `format = "video"` (AV1 and
   H.264) load in `LeRobotDataset` offline; every item decodes to float32 CxHxW in [0,1] and matches
   the same conversion with `format = "png"` (lossless, same resize) within a stated PSNR; info.json's
   video block and the episodes table's timestamps are what LeRobot writes; PyAV finds frame i of
   an episode at from_timestamp + i/fps.
2. LeRobot -> quovla: a dataset LeRobot itself wrote (libsvtav1 and libx264) passes
   `quovla validate --deep`, and the frame units `quovla chunk` writes (decoded by FFmpeg) match PyAV's decode of the same
   mp4 frame and the source frame LeRobot was given.
3. Damage: a truncated or missing mp4 is an error naming the file, never a panic.
"""

from __future__ import annotations

import json
import re
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest

from videolib import (CAM, FIXTURES, FPS, H, LENGTHS, W, assert_no_panic, assert_validates, decode_mp4,
                      error_findings, measured, nearest, png_rgb, psnr, read_data, read_episodes, source_frame,
                      tensor_rgb, unit_rgb, video_file)

CODECS = ["av1", "h264"]
VIDEO_INFO_KEYS = {"video.height", "video.width", "video.codec", "video.pix_fmt", "video.is_depth_map",
                   "video.fps", "video.channels", "has_audio"}
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
QUOVLA_CAMS = ["observation.images.main", "observation.images.wrist"]

# Thresholds (dB). quovla's lossy output against its lossless PNG conversion of the same frames:
MEAN_PSNR_VS_PNG = 30.0
MIN_PSNR_VS_PNG = 25.0
# quovla's decode of LeRobot's mp4 against PyAV's: both are exact decoders, only YUV->RGB rounding differs.
PSNR_VS_PYAV = 40.0
# quovla's decode of LeRobot's mp4 against the frame LeRobot was given (LeRobot's lossy encode, crf 30).
PSNR_VS_SOURCE = 28.0
# Frame i of an episode is presented at from_timestamp + i/fps exactly (LeRobot's own tolerance is 1e-4).
TIME_TOL = 1e-6


# ================================================================ 1. quovla -> LeRobot


def fixture_config(fmt: str, codec: str | None = None) -> str:
    """fixtures/convert.toml with both cameras in `fmt` (png, or video with `codec`)."""
    text = (FIXTURES / "convert.toml").read_text()
    text, n_quality = re.subn(r"^quality\s*=.*\n", "", text, flags=re.M)
    new = 'format = "png"' if fmt == "png" else f'format = "video"\ncodec = "{codec}"'
    text, n = re.subn(r'^format\s*=\s*"(png|jpeg)".*$', new, text, flags=re.M)
    assert n == 2 and n_quality <= 1, "fixtures/convert.toml no longer has the two cameras this test edits"
    cams = tomllib.loads(text)["cameras"]
    assert [c["format"] for c in cams] == [fmt, fmt] and all(c["resize"]["width"] % 2 == 0 for c in cams)
    return text


@pytest.fixture(scope="session")
def converted(quovla, tmp_path_factory):
    """converted("png" | "av1" | "h264") -> the fixtures converted by quovla (once per session)."""
    _CONVERTED: dict[str, Path] = {}

    def get(kind: str) -> Path:
        if kind not in _CONVERTED:
            work = tmp_path_factory.mktemp(f"convert_{kind}")
            cfg = work / "convert.toml"
            cfg.write_text(fixture_config("png") if kind == "png" else fixture_config("video", kind))
            out = work / "dataset"
            quovla.run("convert", "--config", cfg, "--output", out, "--overwrite", FIXTURES)
            _CONVERTED[kind] = out
        return _CONVERTED[kind]

    return get


def _info(root: Path) -> dict:
    return json.loads((root / "meta" / "info.json").read_text())


@pytest.mark.parametrize("codec", CODECS)
def test_quovla_video_info_and_episodes_table(converted, codec):
    root = converted(codec)
    png = converted("png")
    info, png_info = _info(root), _info(png)
    assert info["codebase_version"] == "v3.0"
    assert info["video_path"] == VIDEO_PATH
    assert (info["total_frames"], info["total_episodes"]) == (png_info["total_frames"], png_info["total_episodes"])
    video_keys = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    assert sorted(video_keys) == QUOVLA_CAMS, info["features"]
    for key in video_keys:
        feat = info["features"][key]
        assert feat["shape"] == [64, 64, 3] and feat["names"] == ["height", "width", "channels"], feat
        block = feat.get("info")
        assert isinstance(block, dict), f"{key}: no info block"
        assert VIDEO_INFO_KEYS <= set(block), f"{key}: info block lacks {VIDEO_INFO_KEYS - set(block)}"
        assert block["video.codec"] == codec
        assert block["video.pix_fmt"] == "yuv420p"
        assert block["video.fps"] == info["fps"] == FPS
        assert (block["video.height"], block["video.width"], block["video.channels"]) == (64, 64, 3)
        assert block["video.is_depth_map"] is False and block["has_audio"] is False

    # The data parquet holds no video column (LeRobot's get_hf_features_from_features skips them).
    data = read_data(root)
    assert not set(video_keys) & set(data.columns), data.columns

    eps = read_episodes(root)
    png_eps = read_episodes(png)
    assert list(eps["length"]) == list(png_eps["length"]), "the same frames as the PNG conversion"
    for key in video_keys:
        cols = [f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
        missing = [c for c in cols if c not in eps.columns]
        assert not missing, f"episodes table lacks {missing}"
        ci, fi, fr, to = (eps[c] for c in cols)
        prev: dict[tuple[int, int], float] = {}
        for e in range(len(eps)):
            where = (int(ci[e]), int(fi[e]))
            assert video_file(root, info, key, *where).is_file(), f"{key} episode {e}: no {where}"
            # Within one file an episode starts where the one before it ends; a file starts at 0.
            assert abs(fr[e] - prev.get(where, 0.0)) <= 1e-9, (
                f"{key} episode {e}: from_timestamp {fr[e]} but the previous episode in {where} ends at "
                f"{prev.get(where, 0.0)}")
            assert abs((to[e] - fr[e]) - eps["length"][e] / FPS) <= 1e-9, (
                f"{key} episode {e}: to - from = {to[e] - fr[e]}, length/fps = {eps['length'][e] / FPS}")
            prev[where] = float(to[e])
    measured(f"quovla {codec}: {info['total_episodes']} episodes, {info['total_frames']} frames, "
             f"{len(set(zip(eps[f'videos/{video_keys[0]}/chunk_index'], eps[f'videos/{video_keys[0]}/file_index'])))}"
             f" mp4 file(s) per camera")


@pytest.mark.parametrize("codec", CODECS)
def test_quovla_mp4_frame_times_with_pyav(converted, codec):
    """PyAV (FFmpeg's demuxer, libdav1d / FFmpeg's h264) decodes every frame, at from + i/fps."""
    root = converted(codec)
    info = _info(root)
    eps = read_episodes(root)
    for key in QUOVLA_CAMS:
        files: dict[tuple[int, int], list[int]] = {}
        for e in range(len(eps)):
            files.setdefault((int(eps[f"videos/{key}/chunk_index"][e]), int(eps[f"videos/{key}/file_index"][e])),
                             []).append(e)
        for where, episodes in files.items():
            path = video_file(root, info, key, *where)
            times, frames, name = decode_mp4(path)
            assert name == codec, f"{path}: PyAV sees codec {name}"
            expected = sum(int(eps["length"][e]) for e in episodes)
            assert len(times) == expected, f"{path}: PyAV decodes {len(times)} frames, the episodes hold {expected}"
            assert frames[0].shape == (64, 64, 3)
            for e in episodes:
                start = float(eps[f"videos/{key}/from_timestamp"][e])
                for i in range(int(eps["length"][e])):
                    k, dist = nearest(times, start + i / FPS)
                    assert dist <= TIME_TOL, f"{path}: episode {e} frame {i} at {start + i / FPS}, nearest {times[k]}"


def _png_frames(png_root: Path) -> dict[str, dict[int, bytes]]:
    data = read_data(png_root, columns=["index", *QUOVLA_CAMS])
    return {key: {int(i): v["bytes"] for i, v in zip(data["index"], data[key])} for key in QUOVLA_CAMS}


@pytest.mark.parametrize("codec", CODECS)
def test_lerobot_reads_every_quovla_video_item(converted, codec):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = converted(codec)
    source = _png_frames(converted("png"))
    info = _info(root)
    ds = LeRobotDataset("local/x", root=root)
    assert len(ds) == info["total_frames"]
    assert ds.num_episodes == info["total_episodes"]
    assert sorted(ds.meta.video_keys) == QUOVLA_CAMS
    scores: dict[str, list[float]] = {k: [] for k in QUOVLA_CAMS}
    for idx in range(len(ds)):
        item = ds[idx]
        assert int(item["index"]) == idx
        for key in QUOVLA_CAMS:
            t = item[key]
            assert str(t.dtype) == "torch.float32" and tuple(t.shape) == (3, 64, 64), (idx, key, t.dtype, t.shape)
            lo, hi = float(t.min()), float(t.max())
            assert 0.0 <= lo and hi <= 1.0, (idx, key, lo, hi)
            scores[key].append(psnr(tensor_rgb(t), png_rgb(source[key][idx])))
    for key, s in scores.items():
        s = np.asarray(s)
        worst = int(np.argmin(s))
        measured(f"quovla {codec} -> LeRobot ({ds.video_backend}), {key} vs quovla's PNG conversion: "
                 f"PSNR mean {s.mean():.2f} dB, min {s.min():.2f} dB (index {worst}), over {len(s)} frames")
        assert s.mean() >= MEAN_PSNR_VS_PNG, f"{key}: mean PSNR {s.mean():.2f} dB < {MEAN_PSNR_VS_PNG}"
        assert s.min() >= MIN_PSNR_VS_PNG, f"{key}: min PSNR {s.min():.2f} dB (index {worst}) < {MIN_PSNR_VS_PNG}"


@pytest.mark.parametrize("codec", CODECS)
def test_quovla_validates_its_own_video(quovla, converted, codec):
    assert_validates(quovla, converted(codec), QUOVLA_CAMS)


# ================================================================ 2. LeRobot -> quovla


@pytest.mark.parametrize("codec", CODECS)
def test_lerobot_video_dataset_round_trip(lerobot_video_dataset, codec):
    """The Python half: what LeRobot wrote, LeRobot and PyAV read back close to the source frames."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = lerobot_video_dataset(codec)
    info = _info(root)
    assert info["features"][CAM]["info"]["video.codec"] == codec
    assert (info["total_episodes"], info["total_frames"]) == (len(LENGTHS), sum(LENGTHS))
    ds = LeRobotDataset("local/vid", root=root)
    scores = []
    for idx in range(len(ds)):
        item = ds[idx]
        ep, fi = int(item["episode_index"]), int(item["frame_index"])
        scores.append(psnr(tensor_rgb(item[CAM]), source_frame(ep, fi)))
    eps = read_episodes(root)
    times, _, name = decode_mp4(video_file(root, info, CAM, 0, 0))
    assert name == codec and len(times) == sum(LENGTHS)
    assert list(eps[f"videos/{CAM}/from_timestamp"]) == pytest.approx(list(np.cumsum((0,) + LENGTHS[:-1]) / FPS))
    s = np.asarray(scores)
    measured(f"LeRobot {codec} round trip (LeRobot's own decode vs source): PSNR mean {s.mean():.2f} dB, "
             f"min {s.min():.2f} dB over {len(s)} frames")
    assert s.min() >= PSNR_VS_SOURCE


@pytest.mark.parametrize("codec", CODECS)
def test_quovla_validates_lerobot_video(quovla, lerobot_video_dataset, codec):
    assert_validates(quovla, lerobot_video_dataset(codec), [CAM])


def _chunk_frames(chunk: Path) -> dict[tuple[int, int], np.ndarray]:
    meta = json.loads((chunk / "meta" / "chunk_info.json").read_text())
    assert CAM in meta.get("cameras", []), f"chunk dataset has cameras {meta.get('cameras')}, not {CAM}"
    data = read_data(chunk, columns=["episode_index", "frame_index", CAM])
    out = {}
    for ep, fi, cell in zip(data["episode_index"], data["frame_index"], data[CAM]):
        assert isinstance(cell, dict) and cell.get("bytes"), f"episode {ep} frame {fi}: {CAM} is {type(cell)}"
        # A video feature's rows are frame units (compressed; decoded here by FFmpeg, not quovla).
        assert cell["bytes"][:4] == b"QVF1", f"episode {ep} frame {fi}: not a frame unit"
        out[(int(ep), int(fi))] = unit_rgb(cell["bytes"])
    return out


@pytest.mark.parametrize("codec", CODECS)
def test_quovla_chunk_decodes_lerobot_video(quovla, lerobot_video_dataset, tmp_path, codec):
    root = lerobot_video_dataset(codec)
    info = _info(root)
    eps = read_episodes(root)
    data = read_data(root, columns=["episode_index", "frame_index", "timestamp"])
    times, pyav_frames, _ = decode_mp4(video_file(root, info, CAM, 0, 0))

    chunk = tmp_path / "chunks"
    quovla.run("chunk", root, "--output", chunk, "--horizon", "4", "--json")
    frames = _chunk_frames(chunk)
    assert len(frames) == len(data) == sum(LENGTHS), f"chunk rows {len(frames)}, frames {len(data)}"

    vs_pyav, vs_source = [], []
    for ep, fi, ts in zip(data["episode_index"], data["frame_index"], data["timestamp"]):
        ep, fi = int(ep), int(fi)
        assert (int(eps[f"videos/{CAM}/chunk_index"][ep]), int(eps[f"videos/{CAM}/file_index"][ep])) == (0, 0)
        # The frame LeRobot's reader would pick: from_timestamp + the row's (float32) timestamp.
        k, dist = nearest(times, float(eps[f"videos/{CAM}/from_timestamp"][ep]) + float(ts))
        assert dist < 1e-4, f"episode {ep} frame {fi}: no mp4 frame within LeRobot's tolerance"
        got = frames[(ep, fi)]
        assert got.shape == (H, W, 3), f"episode {ep} frame {fi}: chunk image {got.shape}"
        vs_pyav.append(psnr(got, pyav_frames[k]))
        vs_source.append(psnr(got, source_frame(ep, fi)))
    a, b = np.asarray(vs_pyav), np.asarray(vs_source)
    measured(f"LeRobot {codec} -> quovla chunk: vs PyAV decode PSNR mean {a.mean():.2f} min {a.min():.2f} dB; "
             f"vs source PSNR mean {b.mean():.2f} min {b.min():.2f} dB ({len(a)} frames)")
    assert a.min() >= PSNR_VS_PYAV, f"quovla's decode vs PyAV's: min PSNR {a.min():.2f} dB < {PSNR_VS_PYAV}"
    assert b.min() >= PSNR_VS_SOURCE, f"quovla's decode vs source: min PSNR {b.min():.2f} dB < {PSNR_VS_SOURCE}"


# ================================================================ 3. damage


def _damaged_copy(src: Path, dst: Path, damage: str) -> Path:
    shutil.copytree(src, dst)
    mp4 = dst / "videos" / CAM / "chunk-000" / "file-000.mp4"
    if damage == "truncate":
        size = mp4.stat().st_size
        with open(mp4, "r+b") as f:
            f.truncate(size // 2)
        # The Python half: the damage is real, FFmpeg cannot give every frame back.
        try:
            times, _, _ = decode_mp4(mp4)
            assert len(times) < sum(LENGTHS), "truncating to half left every frame decodable"
        except Exception:  # noqa: BLE001 -- PyAV raising is the damage showing too
            pass
    else:
        mp4.unlink()
    return mp4


@pytest.mark.parametrize("damage", ["truncate", "delete"])
@pytest.mark.parametrize("codec", CODECS)
def test_quovla_validate_reports_damaged_video(quovla, lerobot_video_dataset, tmp_path, codec, damage):
    mp4 = _damaged_copy(lerobot_video_dataset(codec), tmp_path / "ds", damage)
    proc, report = quovla.validate(mp4.parents[3])
    assert_no_panic(proc, f"validate --deep of a dataset with a {damage}d mp4")
    errs = error_findings(report) if report else []
    stderr = proc.stderr.decode(errors="replace")
    assert proc.returncode != 0 or errs, f"{damage}d mp4: validate exited 0 with no error finding: {report}"
    named = [f for f in errs if mp4.name in f.get("message", "")]
    assert named or mp4.name in stderr, (
        f"{damage}d mp4: no error names {mp4.name}: findings {json.dumps(errs)[:3000]}; stderr {stderr[-2000:]}")
    measured(f"damage {codec}/{damage}: exit {proc.returncode}, "
             f"{(named[0]['message'] if named else stderr.strip().splitlines()[-1])[:200]}")


@pytest.mark.parametrize("codec", CODECS)
def test_quovla_validate_reports_an_episode_past_the_files_end(quovla, lerobot_video_dataset, tmp_path, codec):
    """The episodes table says the last episode runs 10 s past the end of its mp4: a finding
    naming the episode's range and the file, no panic."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = tmp_path / "ds"
    shutil.copytree(lerobot_video_dataset(codec), root)
    path = next((root / "meta" / "episodes").glob("*/*.parquet"))
    table = pq.read_table(path)
    for name in (f"videos/{CAM}/from_timestamp", f"videos/{CAM}/to_timestamp"):
        col = table.column(name).to_pylist()
        col[-1] += 10.0
        table = table.set_column(table.schema.get_field_index(name), name, pa.array(col, pa.float64()))
    pq.write_table(table, path)
    proc, report = quovla.validate(root)
    assert_no_panic(proc, "validate --deep of an episode past its file's end")
    errs = [f for f in error_findings(report) if "file-000.mp4" in f.get("message", "")]
    assert errs and proc.returncode != 0, f"no error naming the mp4: {report}"
    assert any(f.get("episode") == len(LENGTHS) - 1 for f in errs), errs
    measured(f"range past the end {codec}: {errs[0]['message'][:200]}")
