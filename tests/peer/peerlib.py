"""Peer logs for the quovla readers: written and read back by Python rosbags / mcap.

Nothing here uses quovla. The module

* defines a custom message type `peer_msgs/Everything` that exercises every
  primitive, strings, fixed / bounded / unbounded arrays, nested messages,
  arrays of nested messages, byte blobs and (ROS1) time / duration;
* builds a few messages per topic on five topics, with log times that are not
  in write order across topics;
* writes them as ROS1 bags (none / bz2 / lz4 chunks), ROS2 bags (sqlite3 and
  mcap storage; metadata v9 and v8; zstd per message, per file, per mcap chunk)
  with rosbags, and plain MCAP files with the mcap library
  (ros2 profile through mcap-ros2-support, ros1 profile through
  mcap-ros1-support's genpy);
* reads each file back with an independent peer (rosbags AnyReader, or the mcap
  reader with the mcap-ros2 / mcap-ros1 decoders) and turns what the peer
  decoded into the JSON form of the quovla CLI contract (DESIGN.md §2):
  nested messages as objects, arrays as lists, uint8/byte/char arrays as
  {"base64": ...}, ROS1 time/duration as {"sec", "nsec"};
* compares such a JSON tree with what `quovla cat --json` printed, field by
  field, float32 after rounding both sides to float32.
"""

from __future__ import annotations

import array as py_array
import base64
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.interfaces import Nodetype
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

BASE_NS = 1_700_000_000_000_000_000  # 2023-11-14T22:13:20Z
MS = 1_000_000

BLOB_TYPES = {"uint8", "byte", "char", "octet"}
TIME_TYPES = {"builtin_interfaces/msg/Time", "builtin_interfaces/msg/Duration"}

# --------------------------------------------------------------------------------------
# message definitions

LEAF_MSG = """\
# innermost message
uint8 id
bool ok
"""

INNER_MSG = """\
string name
float64 value
int16[] values   # a comment after a field
peer_msgs/Leaf leaf
"""

EVERYTHING_COMMON = """\
# Every primitive, strings, arrays, nesting. Constants are not fields:
int32 ANSWER=42
string GREETING=hello world
bool flag
byte by
char ch
int8 i8
uint8 u8
int16 i16
uint16 u16
int32 i32
uint32 u32
int64 i64
uint64 u64
float32 f32
float64 f64
string text
string empty_text
int32[3] fixed_ints
float64[] var_doubles
string[] strings
string[2] fixed_strings
uint8[] blob
uint8[4] fixed_blob
byte[] byte_blob
char[3] char_arr
int8[] i8_arr
bool[] bools
uint64[2] u64_arr
float32[] f32_arr
peer_msgs/Inner inner
peer_msgs/Inner[] inners
peer_msgs/Inner[2] fixed_inners
std_msgs/Header header
geometry_msgs/Point point
"""
EVERYTHING_ROS1 = EVERYTHING_COMMON + "time t\nduration d\ntime[2] times\n"
EVERYTHING_ROS2 = EVERYTHING_COMMON + (
    "float32[<=4] bounded_floats\n"
    "string<=8 bounded_string\n"
    "peer_msgs/Inner[<=3] bounded_inners\n"
    "builtin_interfaces/Time stamp\n"
    "builtin_interfaces/Duration dur\n"
)
EVERYTHING = "peer_msgs/msg/Everything"

TOPICS = {
    "/everything": EVERYTHING,
    "/joint_states": "sensor_msgs/msg/JointState",
    "/camera/image": "sensor_msgs/msg/Image",
    "/pose": "geometry_msgs/msg/PoseStamped",
    "/chatter": "std_msgs/msg/String",
}

# log times in ms after BASE_NS. Increasing within a topic; the file is written
# topic by topic, so across topics the file order is not the time order.
TIMES_MS = {
    "/everything": [100, 400, 700, 1000],
    "/joint_states": [50, 450, 800],
    "/camera/image": [150, 300, 1100],
    "/pose": [0, 600, 650],
    "/chatter": [200, 900, 1200],
}


def typestore(ros_version: int):
    ts = get_typestore(Stores.ROS1_NOETIC if ros_version == 1 else Stores.ROS2_HUMBLE)
    typs = {}
    typs.update(get_types_from_msg(LEAF_MSG, "peer_msgs/msg/Leaf"))
    typs.update(get_types_from_msg(INNER_MSG, "peer_msgs/msg/Inner"))
    typs.update(get_types_from_msg(EVERYTHING_ROS1 if ros_version == 1 else EVERYTHING_ROS2, EVERYTHING))
    ts.register(typs)
    return ts


def ros1_name(msgtype: str) -> str:
    return msgtype.replace("/msg/", "/")


def ros1_msgdef(ts, msgtype: str) -> tuple[str, str]:
    """ROS1 definition text as ROS1 tools write it: relative names in the sections."""
    text, md5 = ts.generate_msgdef(msgtype)
    if msgtype == EVERYTHING:
        sep = "=" * 80 + "\n"
        parts = text.split(sep)
        top = parts[0]
        top = top.replace("peer_msgs/Inner ", "Inner ").replace("peer_msgs/Inner[", "Inner[")
        top = top.replace("std_msgs/Header header", "Header header")
        # keep the original comments and constants, like gendeps --cat does
        top = "# Every primitive, strings, arrays, nesting. Constants are not fields:\n" + top
        rest = [p.replace("peer_msgs/Leaf leaf", "Leaf leaf") for p in parts[1:]]
        text = sep.join([top, *rest])
    return text, md5


def ros2_msgdef(ts, msgtype: str) -> tuple[str, str]:
    text, _ = ts.generate_msgdef(msgtype, ros_version=2)
    return text, ts.hash_rihs01(msgtype)


# --------------------------------------------------------------------------------------
# values (plain trees: dicts, lists, bytes; time as {"sec", "nanosec"})

F32_MAX = float(np.finfo(np.float32).max)
F32_TINY = float(np.float32(1.401298464324817e-45))  # smallest subnormal
F32_MIN_NORMAL = float(np.finfo(np.float32).tiny)


def f32(x: float) -> float:
    return float(np.float32(x))


def time_tree(sec: int, nsec: int) -> dict:
    return {"sec": sec, "nanosec": nsec}


def header_tree(ros_version: int, seq: int, stamp_ns: int, frame_id: str) -> dict:
    h = {"stamp": time_tree(stamp_ns // 10**9, stamp_ns % 10**9), "frame_id": frame_id}
    if ros_version == 1:
        h = {"seq": seq, **h}
    return h


def inner_tree(i: int, j: int) -> dict:
    return {
        "name": f"inner-{i}-{j}" if j % 2 == 0 else "",
        "value": [0.0, -1.5, 1e-300, -2.5e300][(i + j) % 4],
        "values": [[-32768, 32767, 0], [], [1], [7, -7]][(i + j) % 4],
        "leaf": {"id": (i * 10 + j) % 256, "ok": (i + j) % 2 == 0},
    }


def everything_tree(ros_version: int, i: int, stamp_ns: int) -> dict:
    t = {
        "flag": i % 2 == 0,
        "by": [0, 127, 1, 42][i],  # byte: int8 in ROS1, octet in ROS2 -> keep in 0..127
        "ch": [ord("A"), 0, 127, ord("z")][i],  # char: uint8 in ROS1 / rosbags, int8 in mcap-ros2
        "i8": [-128, 127, 0, -1][i],
        "u8": [255, 0, 1, 128][i],
        "i16": [-32768, 32767, 0, -2][i],
        "u16": [65535, 0, 1, 32768][i],
        "i32": [-(2**31), 2**31 - 1, 0, -3][i],
        "u32": [2**32 - 1, 0, 1, 2**31][i],
        "i64": [-(2**63), 2**63 - 1, 0, -(2**53) - 1][i],
        "u64": [2**64 - 1, 0, 2**63, 12345678901234567890][i],
        "f32": [f32(0.1), -0.0, F32_TINY, F32_MAX][i],
        "f64": [0.1, -0.0, 5e-324, 1.7976931348623157e308][i],
        "text": ["héllo wörld ✓ 日本語 🤖", 'tab\tnl\n"quote" back\\slash', "", "x" * 300][i],
        "empty_text": "",
        "fixed_ints": [i, -i - 1, 2**31 - 1],
        "var_doubles": [[1.5, -2.25, 1e300], [], [-0.0], [math.pi, -math.e, 2.0**-1074, 1e-310]][i],
        "strings": [["a", "", "ü"], [], [""], ["🤖" * 3, "end"]][i],
        "fixed_strings": [["", "two"], ["x", "y"], ["ü", ""], ["", ""]][i],
        "blob": [bytes(range(256)), b"", b"\x00", b"\xff\x00\xfe"][i],
        "fixed_blob": [bytes([0, 255, 7, 128]), bytes(4), bytes([1, 2, 3, 4]), bytes([255] * 4)][i],
        "byte_blob": [bytes([0, 127, 128, 255]), b"", b"\x80", b"abc"][i],
        "char_arr": [b"abc", b"\x00\x01\x7f", b"xyz", b"   "][i],
        "i8_arr": [[-128, 127, 0], [], [-1], [1, 2]][i],
        "bools": [[True, False, True], [], [False], [True]][i],
        "u64_arr": [[2**64 - 1, 0], [1, 2], [2**63, 2**63 - 1], [0, 0]][i],
        "f32_arr": [[f32(0.1), -0.0, F32_MAX, -F32_MIN_NORMAL], [], [f32(-1e-40)], [f32(3.25)]][i],
        "inner": inner_tree(i, 0),
        "inners": [inner_tree(i, j) for j in range(i)],
        "fixed_inners": [inner_tree(i, 5), inner_tree(i, 6)],
        "header": header_tree(ros_version, i, stamp_ns - 3 * MS, ["base_link", "", "frame_ü", "f"][i]),
        "point": {"x": 1.0 * i, "y": -0.5, "z": 1e-20},
    }
    if ros_version == 1:
        t["t"] = time_tree([0, 2**31 - 1, 1_700_000_000, 1][i], [0, 999_999_999, 123_456_789, 1][i])
        t["d"] = time_tree([-3, 0, 2**31 - 1, -(2**31)][i], [500_000_000, 0, 999_999_999, 0][i])
        t["times"] = [time_tree(i, 0), time_tree(2**31 - 1, 999_999_999)]
    else:
        t["bounded_floats"] = [[], [f32(1.0)], [f32(0.5), -0.0, F32_MAX], [f32(1.0), f32(2.0), f32(3.0), f32(4.0)]][i]
        t["bounded_string"] = ["", "bounded!", "ü", "12345678"][i]
        t["bounded_inners"] = [inner_tree(i, j) for j in range(3 - i if i < 3 else 3)]
        t["stamp"] = time_tree([-(2**31), 2**31 - 1, 0, 1_700_000_000][i], [0, 999_999_999, 1, 5][i])
        t["dur"] = time_tree([-1, 0, 2**31 - 1, 7][i], [999_999_999, 0, 1, 0][i])
    return t


def standard_tree(ros_version: int, topic: str, i: int, stamp_ns: int) -> dict:
    hdr = header_tree(ros_version, i, stamp_ns - 1 * MS, "frame")
    if topic == "/joint_states":
        return {
            "header": hdr,
            "name": ["joint_a", "joint_b", "gripper"][: 3 - (i == 2)],
            "position": [0.1 * i, -1.0, 0.04][: 3 - (i == 2)],
            "velocity": [0.0, 1e-9, -0.0][: 3 - (i == 2)] if i != 1 else [],
            "effort": [] if i == 0 else [1.0, 2.0, 3.0][: 3 - (i == 2)],
        }
    if topic == "/camera/image":
        w, h = 4, 3
        data = bytes((7 * k + 31 * i) % 256 for k in range(w * h * 3))
        return {"header": hdr, "height": h, "width": w, "encoding": "rgb8", "is_bigendian": 0, "step": w * 3,
                "data": data}
    if topic == "/pose":
        return {
            "header": hdr,
            "pose": {
                "position": {"x": 1.0 + i, "y": -2.0, "z": 0.25},
                "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(i / 2), "w": math.cos(i / 2)},
            },
        }
    if topic == "/chatter":
        return {"data": ["hello", "", "grüße 🤖 \u0000 nul"][i]}
    raise KeyError(topic)


@dataclass
class Planned:
    topic: str
    msgtype: str
    log_ns: int
    tree: dict


def plan(ros_version: int) -> list[Planned]:
    """The messages of a peer log, in write order (topic by topic)."""
    out = []
    for topic, msgtype in TOPICS.items():
        for i, ms in enumerate(TIMES_MS[topic]):
            log_ns = BASE_NS + ms * MS + 17 * i  # odd ns so nothing rounds to ms
            if topic == "/everything":
                tree = everything_tree(ros_version, i, log_ns)
            else:
                tree = standard_tree(ros_version, topic, i, log_ns)
            out.append(Planned(topic, msgtype, log_ns, tree))
    return out


# --------------------------------------------------------------------------------------
# trees -> peer objects


def _fields(ts, msgtype: str):
    return ts.fielddefs[msgtype][1]


def to_rosbags(ts, msgtype: str, tree: dict):
    cls = ts.types[msgtype]
    kwargs = {}
    for name, desc in _fields(ts, msgtype):
        kwargs[name] = _to_rosbags_value(ts, desc, tree[name])
    return cls(**kwargs)


def _np_dtype(base: str):
    return {"bool": np.bool_, "byte": np.uint8, "char": np.uint8, "octet": np.uint8}.get(base, np.dtype(base))


def _to_rosbags_value(ts, desc, value):
    kind, sub = desc
    if kind == Nodetype.BASE:
        return value
    if kind == Nodetype.NAME:
        return to_rosbags(ts, sub, value)
    elem, _n = sub
    if elem[0] == Nodetype.BASE:
        base = elem[1][0]
        if base == "string":
            return list(value)
        if base in BLOB_TYPES:
            return np.frombuffer(bytes(value), dtype=np.uint8).copy()
        return np.array(value, dtype=_np_dtype(base))
    return [to_rosbags(ts, elem[1], v) for v in value]


def to_mcap_ros2(ts, msgtype: str, tree: dict) -> dict:
    """Dict tree for mcap-ros2-support's encoder (bytes for uint8/byte arrays, ints for char)."""
    out = {}
    for name, desc in _fields(ts, msgtype):
        kind, sub = desc
        v = tree[name]
        if kind == Nodetype.NAME:
            out[name] = to_mcap_ros2(ts, sub, v)
        elif kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
            elem = sub[0]
            if elem[0] == Nodetype.NAME:
                out[name] = [to_mcap_ros2(ts, elem[1], x) for x in v]
            elif elem[1][0] in ("uint8", "byte"):
                out[name] = bytes(v)
            elif elem[1][0] == "char":
                out[name] = [b if b < 128 else b - 256 for b in bytes(v)]
            else:
                out[name] = list(v)
        else:
            out[name] = v
    return out


def to_genpy(classes: dict, ts, msgtype: str, tree: dict):
    """genpy object (mcap-ros1-support's vendored genpy) from a tree."""
    from mcap_ros1._vendor import genpy  # noqa: PLC0415

    cls = classes[ros1_name(msgtype)]
    obj = cls()
    for name, desc in _fields(ts, msgtype):
        kind, sub = desc
        v = tree[name]
        if kind == Nodetype.NAME:
            if sub in TIME_TYPES:
                mk = genpy.Time if sub.endswith("Time") else genpy.Duration
                val = mk(v["sec"], v["nanosec"])
            else:
                val = to_genpy(classes, ts, sub, v)
        elif kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
            elem = sub[0]
            if elem[0] == Nodetype.NAME:
                if elem[1] in TIME_TYPES:
                    val = [genpy.Time(x["sec"], x["nanosec"]) for x in v]
                else:
                    val = [to_genpy(classes, ts, elem[1], x) for x in v]
            elif elem[1][0] in ("uint8", "char"):
                val = bytes(v)
            elif elem[1][0] == "byte":
                val = [b if b < 128 else b - 256 for b in bytes(v)]  # ROS1 byte is int8
            else:
                val = list(v)
        else:
            val = v
        setattr(obj, name, val)
    return obj


# --------------------------------------------------------------------------------------
# writers


@dataclass
class PeerLog:
    """A written peer log and what it should contain."""

    path: Path  # what quovla is given
    format: str  # expected `format` in inspect
    ros_version: int
    planned: list[Planned]
    type_names: dict[str, str]  # topic -> type as the log names it
    encoding: str  # message encoding as the log names it
    alt_paths: list[Path] = field(default_factory=list)  # other paths that name the same log
    alt_formats: set[str] = field(default_factory=set)


VARIANTS = [
    "ros1-none",
    "ros1-bz2",
    "ros1-lz4",
    "ros2-sqlite3",
    "ros2-sqlite3-v8",
    "ros2-sqlite3-zstd-message",
    "ros2-sqlite3-zstd-file",
    "ros2-mcap",
    "ros2-mcap-zstd",
    "mcap-ros2",
    "mcap-ros1",
]


def write_variant(variant: str, out_dir: Path) -> PeerLog:
    out_dir.mkdir(parents=True, exist_ok=True)
    if variant.startswith("ros1-"):
        return write_ros1(out_dir / f"peer_{variant}.bag", variant.split("-", 1)[1])
    if variant == "ros2-sqlite3":
        return write_ros2(out_dir / "peer_ros2_sqlite3", "sqlite3")
    if variant == "ros2-sqlite3-v8":
        return write_ros2(out_dir / "peer_ros2_sqlite3_v8", "sqlite3", version=8)
    if variant == "ros2-sqlite3-zstd-message":
        return write_ros2(out_dir / "peer_ros2_zstd_message", "sqlite3", compression="message")
    if variant == "ros2-sqlite3-zstd-file":
        return write_ros2(out_dir / "peer_ros2_zstd_file", "sqlite3", compression="file")
    if variant == "ros2-mcap-zstd":
        return write_ros2(out_dir / "peer_ros2_mcap_zstd", "mcap", compression="storage")
    if variant == "ros2-mcap":
        return write_ros2(out_dir / "peer_ros2_mcap", "mcap")
    if variant == "mcap-ros2":
        return write_mcap_ros2(out_dir / "peer_ros2.mcap")
    if variant == "mcap-ros1":
        return write_mcap_ros1(out_dir / "peer_ros1.mcap")
    raise ValueError(variant)


def write_ros1(path: Path, compression: str) -> PeerLog:
    from rosbags.rosbag1 import Writer  # noqa: PLC0415

    ts = typestore(1)
    planned = plan(1)
    w = Writer(path)
    if compression != "none":
        w.set_compression({"bz2": Writer.CompressionFormat.BZ2, "lz4": Writer.CompressionFormat.LZ4}[compression])
    # small chunks: messages spread over several chunks whose time ranges overlap; connections
    # are added when their topic first publishes (as `rosbag record` does), so most connection
    # records sit in later chunks
    w.chunk_threshold = 2048
    conns = {}
    with w:
        for p in planned:
            if p.topic not in conns:
                text, md5 = ros1_msgdef(ts, p.msgtype)
                conns[p.topic] = w.add_connection(p.topic, p.msgtype, msgdef=text, md5sum=md5, callerid="/peer",
                                                  latching=1 if p.topic == "/chatter" else None)
            w.write(conns[p.topic], p.log_ns, ts.serialize_ros1(to_rosbags(ts, p.msgtype, p.tree), p.msgtype))
    return PeerLog(path, "ros1", 1, planned, {t: ros1_name(m) for t, m in TOPICS.items()}, "ros1")


def write_ros2(path: Path, storage: str, version: int = 9, compression: str = "none") -> PeerLog:
    """rosbags ROS2 bag; compression: none, message / file (zstd, sqlite3), storage (zstd chunks, mcap)."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer  # noqa: PLC0415

    ts = typestore(2)
    planned = plan(2)
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    conns = {}
    w = Writer(path, version=version, storage_plugin=plugin)
    if compression != "none":
        w.set_compression(CompressionMode[compression.upper()], CompressionFormat.ZSTD)
    with w:
        for p in planned:
            if p.topic not in conns:
                text, digest = ros2_msgdef(ts, p.msgtype)
                conns[p.topic] = w.add_connection(p.topic, p.msgtype, msgdef=text, rihs01=digest)
            w.write(conns[p.topic], p.log_ns, ts.serialize_cdr(to_rosbags(ts, p.msgtype, p.tree), p.msgtype))
    inner = path / f"{path.name}.{'db3' if storage == 'sqlite3' else 'mcap'}"
    fmt = f"ros2-{storage}"
    alt_formats = {"mcap"} if storage == "mcap" else set()
    alt_paths = [inner] if compression != "file" else []
    return PeerLog(path, fmt, 2, planned, dict(TOPICS), "cdr", alt_paths=alt_paths, alt_formats=alt_formats)


def write_mcap_ros2(path: Path) -> PeerLog:
    from mcap.writer import CompressionType  # noqa: PLC0415
    from mcap_ros2.writer import Writer  # noqa: PLC0415

    ts = typestore(2)
    planned = plan(2)
    with path.open("wb") as f:
        w = Writer(f, chunk_size=1024, compression=CompressionType.ZSTD)
        schemas = {m: w.register_msgdef(m, ros2_msgdef(ts, m)[0]) for m in set(TOPICS.values())}
        for seq, p in enumerate(planned):
            w.write_message(p.topic, schemas[p.msgtype], to_mcap_ros2(ts, p.msgtype, p.tree),
                            log_time=p.log_ns, publish_time=p.log_ns - 5 * MS, sequence=seq)
        w.finish()
    return PeerLog(path, "mcap", 2, planned, dict(TOPICS), "cdr")


def write_mcap_ros1(path: Path) -> PeerLog:
    from mcap.writer import CompressionType  # noqa: PLC0415
    from mcap_ros1._vendor.genpy import dynamic  # noqa: PLC0415
    from mcap_ros1.writer import Writer  # noqa: PLC0415

    ts = typestore(1)
    planned = plan(1)
    classes = {}
    for m in set(TOPICS.values()):
        text, _ = ts.generate_msgdef(m)
        classes.update(dynamic.generate_dynamic(ros1_name(m), text))
    with path.open("wb") as f:
        w = Writer(f, chunk_size=1024, compression=CompressionType.LZ4)
        for seq, p in enumerate(planned):
            w.write_message(p.topic, to_genpy(classes, ts, p.msgtype, p.tree), log_time=p.log_ns,
                            publish_time=p.log_ns, sequence=seq)
        w.finish()
    return PeerLog(path, "mcap", 1, planned, {t: ros1_name(m) for t, m in TOPICS.items()}, "ros1")


# --------------------------------------------------------------------------------------
# peers read the files back


@dataclass
class PeerMessage:
    topic: str
    type: str  # as the log names it
    log_ns: int
    msgtype: str  # normalized (pkg/msg/Type), key into the typestore
    obj: Any  # what the peer decoded


@dataclass
class PeerView:
    messages: list[PeerMessage]  # in log-time order
    ts: Any  # typestore with the log's own definitions (for field types)
    ros_version: int


def normalize_type(name: str) -> str:
    parts = name.split("/")
    return name if len(parts) == 3 else f"{parts[0]}/msg/{parts[1]}"


def read_anyreader(path: Path, ros_version: int) -> PeerView:
    msgs = []
    with AnyReader([path]) as r:
        for conn, t, raw in r.messages():
            obj = r.deserialize(raw, conn.msgtype)
            name = ros1_name(conn.msgtype) if ros_version == 1 else conn.msgtype
            msgs.append(PeerMessage(conn.topic, name, t, conn.msgtype, obj))
        ts = r.typestore
    msgs.sort(key=lambda m: m.log_ns)
    return PeerView(msgs, ts, ros_version)


def read_mcap(path: Path) -> PeerView:
    from mcap.reader import make_reader  # noqa: PLC0415
    from mcap_ros1.decoder import DecoderFactory as Ros1Decoder  # noqa: PLC0415
    from mcap_ros2.decoder import DecoderFactory as Ros2Decoder  # noqa: PLC0415

    msgs = []
    typs = {}
    ros_version = None
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[Ros2Decoder(), Ros1Decoder()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            ros_version = 1 if channel.message_encoding == "ros1" else 2
            msgtype = normalize_type(schema.name)
            if msgtype not in typs:
                typs.update(get_types_from_msg(schema.data.decode(), msgtype))
            msgs.append(PeerMessage(channel.topic, schema.name, message.log_time, msgtype, decoded))
    ts = get_typestore(Stores.EMPTY)
    ts.register(typs)
    msgs.sort(key=lambda m: m.log_ns)
    return PeerView(msgs, ts, ros_version or 2)


def read_peer(log: PeerLog) -> PeerView:
    if log.format == "mcap":
        return read_mcap(log.path)
    return read_anyreader(log.path, log.ros_version)


# --------------------------------------------------------------------------------------
# the contract's JSON form of a message, from any peer's objects


def _get(obj, name):
    if isinstance(obj, dict):
        return obj[name]
    return getattr(obj, name)


def _blob_bytes(v) -> bytes:
    if isinstance(v, (bytes, bytearray, memoryview)):
        return bytes(v)
    if isinstance(v, np.ndarray):
        return v.astype(np.uint8, copy=False).tobytes() if v.dtype != np.int8 else v.tobytes()
    if isinstance(v, py_array.array):
        return v.tobytes()
    if isinstance(v, str):  # genpy may hand back str for char[]
        return v.encode("latin-1")
    return bytes(int(x) & 0xFF for x in v)


def _time_parts(v) -> tuple[int, int]:
    if isinstance(v, dict):
        return int(v.get("sec", v.get("secs"))), int(v.get("nanosec", v.get("nsecs")))
    if hasattr(v, "nanosec"):
        return int(v.sec), int(v.nanosec)
    return int(v.secs), int(v.nsecs)  # genpy Time / Duration


def _scalar(base: str, v):
    if base == "bool":
        return bool(v)
    if base in ("float32", "float64"):
        return float(v)
    if base in ("string", "wstring"):
        return v.decode() if isinstance(v, bytes) else str(v)
    if base in ("char", "byte", "octet"):
        if isinstance(v, (bytes, str)):
            v = ord(v)
        return int(v) & 0xFF if int(v) < 0 else int(v)
    return int(v)


def to_contract(ts, msgtype: str, obj, ros_version: int) -> dict:
    """The JSON tree `quovla cat --json` should print as "message"."""
    out = {}
    for name, desc in _fields(ts, msgtype):
        out[name] = _value_to_contract(ts, desc, _get(obj, name), ros_version)
    return out


def _value_to_contract(ts, desc, v, ros_version):
    kind, sub = desc
    if kind == Nodetype.BASE:
        return _scalar(sub[0], v)
    if kind == Nodetype.NAME:
        if ros_version == 1 and sub in TIME_TYPES:
            sec, nsec = _time_parts(v)
            return {"sec": sec, "nsec": nsec}
        return to_contract(ts, sub, v, ros_version)
    elem = sub[0]
    if elem[0] == Nodetype.BASE:
        base = elem[1][0]
        if base in BLOB_TYPES:
            return {"base64": base64.b64encode(_blob_bytes(v)).decode()}
        return [_scalar(base, x) for x in list(v)]
    return [_value_to_contract(ts, elem, x, ros_version) for x in v]


# --------------------------------------------------------------------------------------
# comparison


def _fmt(v) -> str:
    s = repr(v)
    return s if len(s) < 120 else s[:117] + "..."


def _float_eq(a, b, base: str) -> bool:
    if isinstance(a, bool) or not isinstance(a, (int, float)):
        return False
    if base == "float32":
        fa, fb = np.float32(a), np.float32(b)
        if np.isnan(fb):
            return bool(np.isnan(fa))
        return bool(fa == fb) and bool(np.signbit(fa) == np.signbit(fb))
    fa, fb = float(a), float(b)
    if math.isnan(fb):
        return math.isnan(fa)
    return fa == fb and math.copysign(1, fa) == math.copysign(1, fb)


def compare_message(ts, msgtype: str, actual, expected: dict, ros_version: int, path: str = "message") -> list[str]:
    """Differences between a JSON message (actual) and the contract tree (expected)."""
    errs: list[str] = []
    if not isinstance(actual, dict):
        return [f"{path}: expected an object, got {_fmt(actual)}"]
    names = [n for n, _ in _fields(ts, msgtype)]
    if set(actual) != set(names):
        missing = [n for n in names if n not in actual]
        extra = [n for n in actual if n not in names]
        errs.append(f"{path} ({msgtype}): fields differ; missing {missing}, unexpected {extra}")
    for name, desc in _fields(ts, msgtype):
        if name in actual:
            errs += _compare_value(ts, desc, actual[name], expected[name], ros_version, f"{path}.{name}")
    return errs


def _compare_value(ts, desc, a, e, ros_version, path) -> list[str]:
    kind, sub = desc
    if kind == Nodetype.BASE:
        return _compare_scalar(sub[0], a, e, path)
    if kind == Nodetype.NAME:
        if ros_version == 1 and sub in TIME_TYPES:
            if a != e or not all(type(a.get(k)) is int for k in ("sec", "nsec")):
                return [f"{path}: ROS1 {sub.rsplit('/', 1)[1].lower()} expected {e}, got {_fmt(a)}"]
            return []
        return compare_message(ts, sub, a, e, ros_version, path)
    elem = sub[0]
    if elem[0] == Nodetype.BASE and elem[1][0] in BLOB_TYPES:
        if not (isinstance(a, dict) and set(a) == {"base64"} and isinstance(a["base64"], str)):
            return [f"{path}: {elem[1][0]} array expected as {{\"base64\": ...}}, got {_fmt(a)}"]
        try:
            got = base64.b64decode(a["base64"], validate=True)
        except ValueError as err:
            return [f"{path}: invalid base64 {_fmt(a['base64'])}: {err}"]
        want = base64.b64decode(e["base64"])
        return [] if got == want else [f"{path}: bytes expected {_fmt(want)}, got {_fmt(got)}"]
    if not isinstance(a, list):
        return [f"{path}: expected an array, got {_fmt(a)}"]
    if len(a) != len(e):
        return [f"{path}: array length expected {len(e)}, got {len(a)} ({_fmt(a)})"]
    errs = []
    for k, (x, y) in enumerate(zip(a, e)):
        errs += _compare_value(ts, elem, x, y, ros_version, f"{path}[{k}]")
    return errs


def _compare_scalar(base: str, a, e, path) -> list[str]:
    if base == "bool":
        ok = isinstance(a, bool) and a == e
    elif base in ("float32", "float64"):
        ok = _float_eq(a, e, base)
    elif base in ("string", "wstring"):
        ok = isinstance(a, str) and a == e
    else:
        ok = type(a) is int and a == e
    return [] if ok else [f"{path}: {base} expected {_fmt(e)}, got {_fmt(a)}"]


def expected_lines(view: PeerView, topics: list[str] | None = None) -> list[dict]:
    """What `quovla cat --json` should print, from what the peer decoded."""
    out = []
    for m in view.messages:
        if topics and m.topic not in topics:
            continue
        out.append({"topic": m.topic, "type": m.type, "log_time_ns": m.log_ns, "msgtype": m.msgtype,
                    "message": to_contract(view.ts, m.msgtype, m.obj, view.ros_version)})
    return out


def compare_cat(view: PeerView, lines: list[dict], expected: list[dict], limit: int = 30) -> list[str]:
    errs = []
    if len(lines) != len(expected):
        errs.append(f"cat printed {len(lines)} messages, expected {len(expected)}")
    for k, (a, e) in enumerate(zip(lines, expected)):
        where = f"line {k + 1} ({e['topic']} @ {e['log_time_ns']})"
        for key in ("topic", "type", "log_time_ns"):
            if a.get(key) != e[key]:
                errs.append(f"{where}: {key} expected {e[key]!r}, got {a.get(key)!r}")
        if type(a.get("log_time_ns")) is not int:
            errs.append(f"{where}: log_time_ns must be an integer, got {a.get('log_time_ns')!r}")
        if a.get("topic") == e["topic"]:
            errs += [f"{where}: {x}" for x in compare_message(view.ts, e["msgtype"], a.get("message"), e["message"],
                                                              view.ros_version)]
        if len(errs) > limit:
            errs.append("... (more differences left out)")
            break
    return errs


def expected_inspect(log: PeerLog) -> dict:
    topics = {}
    for p in log.planned:
        t = topics.setdefault(p.topic, {"name": p.topic, "type": log.type_names[p.topic], "encoding": log.encoding,
                                        "count": 0, "first_ns": p.log_ns, "last_ns": p.log_ns})
        t["count"] += 1
        t["first_ns"] = min(t["first_ns"], p.log_ns)
        t["last_ns"] = max(t["last_ns"], p.log_ns)
    return {
        "format": log.format,
        "start_ns": min(p.log_ns for p in log.planned),
        "end_ns": max(p.log_ns for p in log.planned),
        "message_count": len(log.planned),
        "topics": topics,
    }


def self_check(log: PeerLog, view: PeerView) -> list[str]:
    """The Python half: the peer decodes what was written (contract form, value by value)."""
    errs = []
    want = sorted(log.planned, key=lambda p: p.log_ns)
    if [m.log_ns for m in view.messages] != [p.log_ns for p in want]:
        errs.append("peer returned other log times than were written")
    wts = typestore(log.ros_version)
    for m, p in zip(view.messages, want):
        if m.topic != p.topic or m.type != log.type_names[p.topic]:
            errs.append(f"peer: {m.topic} {m.type} != {p.topic} {log.type_names[p.topic]}")
            continue
        written = to_contract(wts, p.msgtype, p.tree, log.ros_version)
        decoded = to_contract(view.ts, m.msgtype, m.obj, log.ros_version)
        errs += [f"peer {p.topic} @ {p.log_ns}: {x}" for x in
                 compare_message(wts, p.msgtype, decoded, written, log.ros_version)]
    return errs


def env_flag(name: str) -> bool:
    return os.environ.get(name, "") not in ("", "0", "false", "no")


def check_inspect(j: dict, exp: dict, ok_paths: list[Path], formats: set[str], hz_rel: float | None = None) -> list[str]:
    """Differences between `quovla inspect --json` output and the expected summary.

    start_ns / end_ns are the log times of the first and the last message (end
    inclusive). frequency_hz must be a positive number for topics with two or
    more messages (0 or null for one); with hz_rel it must also lie within that
    relative tolerance of (count - 1) / (last - first) for topics of 20+ messages.
    """
    errs = []
    for key in ("path", "format", "start_ns", "end_ns", "message_count", "topics"):
        if key not in j:
            errs.append(f"missing key {key!r}")
    if errs:
        return errs
    if not isinstance(j["path"], str) or os.path.realpath(j["path"]) not in {os.path.realpath(p) for p in ok_paths}:
        errs.append(f"path: expected {str(ok_paths[0])!r}, got {j['path']!r}")
    if j["format"] not in formats:
        errs.append(f"format: expected {' or '.join(sorted(formats))}, got {j['format']!r}")
    for key in ("start_ns", "end_ns", "message_count"):
        if j[key] != exp[key] or type(j[key]) is not int:
            errs.append(f"{key}: expected {exp[key]}, got {j[key]!r}")
    got = {t.get("name"): t for t in j["topics"] if isinstance(t, dict)} if isinstance(j["topics"], list) else {}
    if set(got) != set(exp["topics"]):
        errs.append(f"topics: expected {sorted(exp['topics'])}, got {sorted(map(str, got))}")
    for name, want in exp["topics"].items():
        t = got.get(name)
        if t is None:
            continue
        for key in ("type", "encoding", "count", "first_ns", "last_ns"):
            if t.get(key) != want[key]:
                errs.append(f"topic {name}: {key} expected {want[key]!r}, got {t.get(key)!r}")
        if "frequency_hz" not in t:
            errs.append(f"topic {name}: frequency_hz missing")
            continue
        hz = t["frequency_hz"]
        number = isinstance(hz, (int, float)) and not isinstance(hz, bool) and math.isfinite(hz)
        if want["count"] >= 2 and not (number and hz > 0):
            errs.append(f"topic {name}: frequency_hz should be a positive number, got {hz!r}")
        if want["count"] < 2 and not (hz is None or (number and hz >= 0)):
            errs.append(f"topic {name}: frequency_hz of a single message should be 0 or null, got {hz!r}")
        if hz_rel is not None and number and want["count"] >= 20 and want["last_ns"] > want["first_ns"]:
            rate = (want["count"] - 1) / ((want["last_ns"] - want["first_ns"]) / 1e9)
            if abs(hz - rate) > hz_rel * rate:
                errs.append(f"topic {name}: frequency_hz expected about {rate:.3f}, got {hz!r}")
    return errs


def expected_inspect_anyreader(path: Path, fmt: str) -> dict:
    """inspect's expected summary of a log (format fmt), from rosbags' AnyReader."""
    topics: dict[str, dict] = {}
    ros1 = fmt == "ros1"
    with AnyReader([path]) as r:
        conns = {c.id: c for c in r.connections}
        for c, t, _raw in r.messages():
            name = ros1_name(c.msgtype) if ros1 else c.msgtype
            enc = "ros1" if ros1 else c.ext.serialization_format
            d = topics.setdefault(c.topic, {"name": c.topic, "type": name, "encoding": enc, "count": 0,
                                            "first_ns": t, "last_ns": t})
            d["count"] += 1
            d["first_ns"] = min(d["first_ns"], t)
            d["last_ns"] = max(d["last_ns"], t)
        count = r.message_count
        assert count == sum(d["count"] for d in topics.values()), "AnyReader's count disagrees with its messages"
        assert len(conns) >= len(topics)
    return {
        "format": fmt,
        "start_ns": min(d["first_ns"] for d in topics.values()),
        "end_ns": max(d["last_ns"] for d in topics.values()),
        "message_count": count,
        "topics": topics,
    }
