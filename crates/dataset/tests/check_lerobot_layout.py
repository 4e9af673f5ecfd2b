"""Checks a frame dataset the way LeRobot 0.4.4 (lerobot/datasets/utils.py,
lerobot_dataset.py) and `datasets` read it, with pyarrow alone.

usage: check_lerobot_layout.py [--exact-stats] DATASET_DIR [DATASET_DIR...]

--exact-stats also compares stats.json with numpy over the data (what quovla writes;
LeRobot's own stats are histogram estimates and would not match).
Exits 0 when every check passes, 1 with one line per failure otherwise.
"""

import glob
import json
import os
import sys

import pyarrow as pa
import pyarrow.parquet as pq

DEFAULTS = {
    "timestamp": "float32",
    "frame_index": "int64",
    "episode_index": "int64",
    "index": "int64",
    "task_index": "int64",
}
STATS = ["min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"]


def expected_field(key, ft):
    """The field `datasets.Features(get_hf_features_from_features(...)).arrow_schema` has."""
    if ft["dtype"] == "image":
        return pa.field(key, pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
    if tuple(ft["shape"]) == (1,):
        return pa.field(key, pa.type_for_alias(ft["dtype"]))
    (n,) = ft["shape"]
    return pa.field(key, pa.list_(pa.field("item", pa.type_for_alias(ft["dtype"])), n))


def expected_hf(ft):
    if ft["dtype"] == "image":
        return {"_type": "Image"}
    value = {"dtype": ft["dtype"], "_type": "Value"}
    if tuple(ft["shape"]) == (1,):
        return value
    return {"feature": value, "length": ft["shape"][0], "_type": "List"}


def shape_of(v):
    s = []
    while isinstance(v, list):
        s.append(len(v))
        v = v[0] if v else None
    return tuple(s)


def check(root, fail, exact_stats):
    info = json.load(open(os.path.join(root, "meta/info.json")))
    for k in ["codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks",
              "chunks_size", "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits",
              "data_path", "video_path", "features"]:
        if k not in info:
            fail(f"info.json: no {k}")
    if info["codebase_version"] != "v3.0":
        fail("info.json: codebase_version is not v3.0")
    if info["video_path"] is not None:
        fail("info.json: video_path should be null without videos")
    if info["splits"] != {"train": f"0:{info['total_episodes']}"}:
        fail(f"info.json: splits {info['splits']}")
    feats = info["features"]
    for k, dtype in DEFAULTS.items():
        ft = feats.get(k)
        if ft is None or ft["dtype"] != dtype or ft["shape"] != [1] or ft["names"] is not None:
            fail(f"info.json: default feature {k} is {ft}")
    for k, ft in feats.items():
        if "/" in k:
            fail(f"info.json: feature {k} has '/'")
        if ft["dtype"] in ("image", "video"):
            if len(ft["shape"]) != 3 or ft["names"][2] not in ("channel", "channels"):
                fail(f"info.json: camera {k} shape/names {ft['shape']} {ft['names']}")
        elif ft["names"] is not None and len(ft["names"]) != ft["shape"][0]:
            fail(f"info.json: {k} has {len(ft['names'])} names for shape {ft['shape']}")
    hf_keys = [k for k, ft in feats.items() if ft["dtype"] != "video"]

    # Episodes: load_nested_dataset(meta/episodes) = sorted glob, concatenated.
    ep_paths = sorted(glob.glob(os.path.join(root, "meta/episodes/*/*.parquet")))
    if not ep_paths:
        fail("meta/episodes: no parquet files")
        return
    eps = pa.concat_tables([pq.read_table(p) for p in ep_paths])
    for c in ["episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
              "dataset_from_index", "dataset_to_index", "meta/episodes/chunk_index",
              "meta/episodes/file_index"]:
        if c not in eps.column_names:
            fail(f"episodes: no column {c}")
    if eps.schema.field("tasks").type != pa.list_(pa.string()):
        fail(f"episodes: tasks is {eps.schema.field('tasks').type}")
    for c in ["episode_index", "length", "dataset_from_index", "dataset_to_index",
              "data/chunk_index", "data/file_index"]:
        if eps.schema.field(c).type != pa.int64():
            fail(f"episodes: {c} is {eps.schema.field(c).type}")
    rows = eps.to_pylist()
    if [r["episode_index"] for r in rows] != list(range(info["total_episodes"])):
        fail("episodes: episode_index is not 0..total_episodes in order")
    pos = 0
    for r in rows:
        if r["dataset_from_index"] != pos or r["dataset_to_index"] != pos + r["length"]:
            fail(f"episodes: episode {r['episode_index']} range "
                 f"{r['dataset_from_index']}..{r['dataset_to_index']} != {pos}..{pos + r['length']}")
        pos += r["length"]
        for k, ft in feats.items():
            if ft["dtype"] == "video":
                continue
            for s in STATS:
                col = f"stats/{k}/{s}"
                if col not in r:
                    fail(f"episodes: no column {col}")
                    continue
                shp = shape_of(r[col])
                if s == "count":
                    want = (1,)
                elif ft["dtype"] == "image":
                    want = (3, 1, 1)
                else:
                    want = tuple(ft["shape"])
                if shp != want:
                    fail(f"episodes: {col} has shape {shp}, LeRobot's is {want}")
    if pos != info["total_frames"]:
        fail(f"episodes: lengths sum to {pos}, total_frames is {info['total_frames']}")

    # Tasks: pd.read_parquet gives a frame indexed by task with column task_index.
    tasks = pq.read_table(os.path.join(root, "meta/tasks.parquet"))
    pmeta = tasks.schema.pandas_metadata
    if pmeta is None or len(pmeta["index_columns"]) != 1:
        fail("tasks.parquet: no pandas metadata with one index column")
        return
    index_col = pmeta["index_columns"][0]
    if not isinstance(index_col, str) or index_col not in tasks.column_names:
        fail(f"tasks.parquet: pandas index column {index_col} missing")
        return
    if tasks.schema.field(index_col).type not in (pa.string(), pa.large_string()):
        fail("tasks.parquet: the task index is not a string column")
    task_list = tasks.column(index_col).to_pylist()
    task_idx = tasks.column("task_index").to_pylist()
    if sorted(task_idx) != list(range(len(task_idx))) or len(task_idx) != info["total_tasks"]:
        fail(f"tasks.parquet: task_index {task_idx}, total_tasks {info['total_tasks']}")
    by_index = dict(zip(task_idx, task_list))
    for r in rows:
        for t in r["tasks"]:
            if t not in task_list:
                fail(f"episodes: task {t!r} not in tasks.parquet")
    try:
        import pandas as pd  # noqa: F401  (optional: only where pandas is installed)

        df = tasks.to_pandas()
        if list(df.index) != task_list or int(df.loc[task_list[0]].task_index) != task_idx[0]:
            fail("tasks.parquet: pandas does not index it by task")
    except ImportError:
        pass

    # Data: load_nested_dataset(data) = sorted glob; `index` must be the row position.
    data_paths = sorted(glob.glob(os.path.join(root, "data/*/*.parquet")))
    referenced = sorted({
        os.path.join(root, info["data_path"].format(chunk_index=r["data/chunk_index"],
                                                    file_index=r["data/file_index"]))
        for r in rows
    })
    if data_paths != referenced:
        fail(f"data: files {data_paths} != referenced {referenced}")
    first_schema = None
    offset = 0
    for path in data_paths:
        md = pq.read_metadata(path)
        schema = pq.read_schema(path)
        if first_schema is None:
            first_schema = schema
        elif not schema.equals(first_schema, check_metadata=True):
            fail(f"{path}: schema differs from the first data file")
        for k in hf_keys:
            if schema.get_field_index(k) < 0:
                fail(f"{path}: no column {k}")
                continue
            want = expected_field(k, feats[k])
            if schema.field(k) != want:
                fail(f"{path}: {k} is {schema.field(k).type}, datasets expects {want.type}")
        meta = schema.metadata or {}
        if b"huggingface" not in meta:
            fail(f"{path}: no huggingface schema metadata")
        else:
            hf = json.loads(meta[b"huggingface"])
            hf_feats = hf["info"]["features"]
            if list(hf_feats) != hf_keys:
                fail(f"{path}: huggingface features {list(hf_feats)} != {hf_keys}")
            for k in hf_keys:
                if hf_feats.get(k) != expected_hf(feats[k]):
                    fail(f"{path}: huggingface feature {k} is {hf_feats.get(k)}")
        table = pq.read_table(path)
        ep_col = table.column("episode_index").to_pylist()
        # One row group per episode.
        start = 0
        for g in range(md.num_row_groups):
            n = md.row_group(g).num_rows
            group_eps = set(ep_col[start:start + n])
            if len(group_eps) != 1:
                fail(f"{path}: row group {g} holds episodes {sorted(group_eps)}")
            start += n
        idx = table.column("index").to_pylist()
        if idx != list(range(offset, offset + len(idx))):
            fail(f"{path}: index is not the global row position")
        offset += len(idx)
        for t in table.column("task_index").to_pylist():
            if t not in by_index:
                fail(f"{path}: task_index {t} not in tasks.parquet")
                break
        for r in rows:
            sel = [i for i, e in enumerate(ep_col) if e == r["episode_index"]]
            if not sel:
                continue
            if (r["data/chunk_index"], r["data/file_index"]) != \
                    _chunk_file(info["data_path"], root, path):
                fail(f"{path}: holds episode {r['episode_index']} the episodes table puts elsewhere")
            ts = [table.column("timestamp")[i].as_py() for i in sel]
            fi = [table.column("frame_index")[i].as_py() for i in sel]
            if fi != list(range(len(sel))):
                fail(f"{path}: episode {r['episode_index']} frame_index {fi}")
            if abs(ts[0]) > 1e-6:
                fail(f"{path}: episode {r['episode_index']} starts at {ts[0]}")
            if [idx[i] for i in sel] != list(range(r["dataset_from_index"], r["dataset_to_index"])):
                fail(f"{path}: episode {r['episode_index']} index != dataset_from..to")
            if len(sel) != r["length"]:
                fail(f"{path}: episode {r['episode_index']} has {len(sel)} rows, length {r['length']}")
            if r["tasks"] and by_index.get(table.column("task_index")[sel[0]].as_py()) != r["tasks"][0]:
                fail(f"{path}: episode {r['episode_index']} task_index does not name its task")
        for k in hf_keys:
            if feats[k]["dtype"] != "image":
                continue
            h, w, _ = feats[k]["shape"]
            for cell in table.column(k).to_pylist()[:3]:
                b = cell["bytes"]
                if not (b.startswith(b"\x89PNG") or b.startswith(b"\xff\xd8")):
                    fail(f"{path}: {k} bytes are not PNG/JPEG")
                try:
                    import io

                    from PIL import Image

                    img = Image.open(io.BytesIO(b))
                    if img.size != (w, h):
                        fail(f"{path}: {k} frame is {img.size}, feature says {(w, h)}")
                except ImportError:
                    pass
    if offset != info["total_frames"]:
        fail(f"data: {offset} rows, total_frames {info['total_frames']}")

    # stats.json: what load_stats/aggregate_stats expect.
    stats = json.load(open(os.path.join(root, "meta/stats.json")))
    for k, ft in feats.items():
        if ft["dtype"] == "video":
            continue
        st = stats.get(k)
        if st is None:
            fail(f"stats.json: no {k}")
            continue
        for s in STATS:
            if s not in st:
                fail(f"stats.json: {k} has no {s}")
                continue
            shp = shape_of(st[s])
            want = (1,) if s == "count" else ((3, 1, 1) if ft["dtype"] == "image" else tuple(ft["shape"]))
            if shp != want:
                fail(f"stats.json: {k}/{s} has shape {shp}, want {want}")
        if ft["dtype"] != "image" and st.get("count") != [info["total_frames"]]:
            fail(f"stats.json: {k} count {st.get('count')} != [{info['total_frames']}]")
    if exact_stats:
        check_stats_values(root, info, rows, fail)


def check_stats_values(root, info, rows, fail):
    """stats.json against numpy over the data (exact stats: numpy's default quantiles)."""
    try:
        import numpy as np
    except ImportError:
        return
    stats = json.load(open(os.path.join(root, "meta/stats.json")))
    tables = [pq.read_table(p) for p in sorted(glob.glob(os.path.join(root, "data/*/*.parquet")))]
    table = pa.concat_tables(tables)
    small = all(r["length"] < 100 for r in rows)  # then LeRobot's image sampling takes every frame
    for k, ft in info["features"].items():
        if ft["dtype"] == "image":
            if not small:
                continue
            try:
                import io

                from PIL import Image
            except ImportError:
                continue
            px = np.concatenate([
                np.asarray(Image.open(io.BytesIO(c["bytes"])).convert("RGB")).reshape(-1, 3)
                for c in table.column(k).to_pylist()
            ]).astype(np.float64) / 255.0
            vals = px
        elif ft["dtype"] in ("float32", "int64"):
            v = np.array(table.column(k).to_pylist(), dtype=np.float64)
            vals = v.reshape(len(v), -1)
        else:
            continue
        want = {
            "min": vals.min(axis=0), "max": vals.max(axis=0), "mean": vals.mean(axis=0),
            "std": vals.std(axis=0),
        }
        for q, name in zip([0.01, 0.10, 0.50, 0.90, 0.99], ["q01", "q10", "q50", "q90", "q99"]):
            want[name] = np.quantile(vals, q, axis=0)
        for name, w in want.items():
            got = np.array(stats[k][name], dtype=np.float64).reshape(-1)
            if got.shape != w.shape or not np.allclose(got, w, rtol=1e-9, atol=1e-9):
                fail(f"stats.json: {k}/{name} {got.tolist()} != numpy {w.tolist()}")


def _chunk_file(template, root, path):
    rel = os.path.relpath(path, root).replace(os.sep, "/")
    # data/chunk-XXX/file-YYY.parquet
    parts = rel.split("/")
    return int(parts[-2].split("-")[1]), int(parts[-1].split("-")[1].split(".")[0])


def main():
    args = sys.argv[1:]
    exact = "--exact-stats" in args
    roots = [a for a in args if a != "--exact-stats"]
    failures = []
    for root in roots:
        check(root, lambda m, root=root: failures.append(f"{root}: {m}"), exact)
    for f in failures:
        print(f)
    if failures:
        sys.exit(1)
    print(f"ok: {len(roots)} dataset(s) match the LeRobot v3.0 layout (pyarrow {pa.__version__})")


if __name__ == "__main__":
    main()
